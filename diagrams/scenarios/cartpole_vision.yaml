# Named configs of the camera cart-pole job (safe-mpc-cartpole-vision --config_name NAME).
# Each entry overrides the job's defaults (diagrams.experiments.vision.config.CartPoleVisionConfig); the
# learner is a typed variant, tagged with its config's name.

# The paper's camera experiment, as `make vision` runs it (the perception learner).
default: {}

# The full-size training and studies (about three hours on two cores): 5 ensemble members,
# 6 + 3 x 3 epochs on every other tick, each refit on every frame so far, 40 DAgger episodes
# per round, CEM over 8 shared environments for 8 episodes, 100 fresh trials per arm, the
# deployable study on its own trial seeds with 50 trials per family and arm and 200 + 200
# calibration trials at a 0.02 tolerance.
full:
  output_dir: results/cartpole_vision_full
  training_subsample: 2
  learner: !PerceptionLearnerConfig
    ensemble_size: 5
    dagger_replay: null
    dagger_rounds: 3
    training: {max_epochs: 6}
    dagger_training: {max_epochs: 3}
  dagger: {episodes: 40}
  cem: {environments_per_episode: 8, episodes: 8}
  evaluation: {trials: 100, sweep_points: 8, sweep_trials: 16}
  checks: {learner_alone_trials: 100, auroc_runs: 24, compare_sampling: true}
  deployable:
    objective: {tolerance: 0.02}
    trials: 50
    safety_trials: 50
    seed: 8675309
    environments_per_episode: 8
    certification: {trials: 200, confirmation_trials: 200, ladder_factors: [0.25, 0.5, 1.0, 2.0]}
    detection_trials: 20
    rules: {conformal_episodes: 50}

# The paper's own camera learner: a DropoutVGG clones the expert's force straight from the
# stacked grayscale frames (heteroscedastic head, the faithful loss, one-cycle rate, no input
# dropout), its weights picked in the closed loop, then five expert-relabelled DAgger rounds
# (each refit on every frame so far, its candidates its last epoch and the network it started
# from). It is fitted on the simulator's state beside the force
# (auxiliary targets) and driven by its force alone: the switch reads the force's total
# variance (N^2), with the state job's grid.
end_to_end:
  output_dir: results/cartpole_vision_end_to_end
  policy: {num_samples: 32, sampling: head, uncertainty_of: control}
  switch: {uncertainty: total}
  evaluation: {grid: [0.3, 3.0, 30.0], trials: 25, sweep_points: 4, sweep_trials: 8}
  learner: !EndToEndLearnerConfig
    auxiliary_state: true
    network: {convs_per_block: 1, input_dropout: false, faithful_variance: true}
    training: {max_epochs: 10, patience: 10, batch_size: 64, learning_rate: 3.0e-3,
               learning_rate_schedule: one_cycle, loss: faithful, snapshot_interval: 2,
               observation_normalization: global, memory_format: channels_last}
    selection: {first_epoch: 4}
    dagger_rounds: 5
    dagger_training: {max_epochs: 3, patience: 3, batch_size: 64, learning_rate: 1.5e-3,
                      learning_rate_schedule: one_cycle, loss: faithful, snapshot_interval: 3,
                      observation_normalization: global, memory_format: channels_last}

# The perception learner in a few seconds: 2-member ensemble, one perception DAgger round.
tiny: &tiny
  demonstrations: {episodes: 3, duration: 2.0}
  heldout: {episodes: 1, duration: 2.0, seed: 1}
  policy: {num_samples: 8, sampling: mean}
  cem: {episodes: 2, rollouts_per_episode: 3, environments_per_episode: 1, elite_count: 2,
        min_successes: 0, duration: 1.0, disturbance_time_range: [0.3, 0.6]}
  evaluation: {trials: 2, grid: [1.0], sweep_points: 2, sweep_trials: 1}
  checks: {learner_alone_trials: 2, learner_alone_duration: 1.0, auroc_runs: 2}
  dagger: {episodes: 2, duration: 0.5}
  workers: 1
  deployable:
    families:
      - {label: novel object, novel_object: true, weight: 1.0}
      - {label: cart_mass=0.1, values: {cart_mass: 0.1}, disturbance_time_range: [0.3, 0.6]}
    environments_per_episode: 1
    certification: {trials: 2, confirmation_trials: 2, ladder_factors: [0.5, 1.0]}
    rules: {conformal_episodes: 2}
    detection_trials: 2
    trials: 2
    safety_trials: 2
  learner: !PerceptionLearnerConfig
    training: {max_epochs: 1, patience: 1, batch_size: 64, observation_normalization: global}
    controller_hidden_sizes: [16]
    controller_training: {max_epochs: 2, patience: 2, batch_size: 64}
    dagger_rounds: 1
    ensemble_size: 2
    dagger_training: {max_epochs: 1, patience: 1, batch_size: 64,
                      observation_normalization: global}
    novelty_dims: 8

# The end-to-end learner in a few seconds: it has no state estimate, so its switch reads the
# force's total variance (and its AUROC under both sampling schemes).
tiny_end_to_end:
  <<: *tiny
  policy: {num_samples: 8, sampling: head, uncertainty_of: control}
  switch: {uncertainty: total}
  checks: {learner_alone_trials: 2, learner_alone_duration: 1.0, auroc_runs: 2,
           compare_sampling: true}
  learner: !EndToEndLearnerConfig
    auxiliary_state: true
    network: {channels: [4, 8, 8], hidden: 16}
    training: {max_epochs: 2, patience: 2, batch_size: 64, observation_normalization: global}
    selection: {trials: 2, duration: 0.5, first_epoch: 1}
    dagger_rounds: 1
    dagger_training: {max_epochs: 1, patience: 1, batch_size: 64,
                      observation_normalization: global}
