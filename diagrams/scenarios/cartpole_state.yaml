# Named configs of the fully observable cart-pole job (safe-mpc-cartpole-state --config_name NAME).
# Each entry overrides the job's defaults (diagrams.experiments.cartpole_state.CartPoleStateConfig).

# The paper's reproduction, as `make run` runs it (about 15 minutes on two cores).
default: {}

# The full-size studies (about 40 minutes on two cores): 250 training epochs, CEM over 4 shared
# environments per threshold, 100 fresh trials per arm, the deployable study on its own trial
# seeds with 200 + 200 calibration trials.
full:
  output_dir: results/cartpole_state_full
  imitation: {training: {max_epochs: 250}}
  cem: {environments_per_episode: 4}
  evaluation: {trials: 100, sweep_points: 8, sweep_trials: 16}
  deployable:
    trials: 100
    seed: 8675309
    environments_per_episode: 8
    certification: {trials: 200, confirmation_trials: 200, ladder_factors: [0.25, 0.5, 1.0, 2.0]}
    detection_trials: 50
    rules: {conformal_episodes: 50}

# The deployable switch measured in full: the main job's pipeline for three training seeds, the
# expert alone and the deployable switch on 200 fresh trials per family (the other arms on the
# first 20 of them).
deployable_full:
  output_dir: results/cartpole_state_deployable_full
  training_seeds: 3
  deployable: {safety_trials: 200}

# A few seconds of everything (the test suite's smoke run).
tiny:
  imitation:
    demonstrations: {episodes: 3, duration: 3.0}
    heldout: {episodes: 1, duration: 3.0, seed: 1}
    network: {hidden_sizes: [16, 16]}
    training: {max_epochs: 4, patience: 4}
  cart_masses: [0.1, 0.2, 0.3]
  cem: {episodes: 2, rollouts_per_episode: 3, elite_count: 2, min_successes: 0, duration: 1.5,
        disturbance_time_range: [0.2, 0.6]}
  evaluation: {trials: 2, grid: [1.0, 10.0], sweep_points: 2, sweep_trials: 1}
  workers: 1
  deployable:
    families:
      - {label: cart_mass=0.1, values: {cart_mass: 0.1}, weight: 1.0}
      - {label: gravity=12.25, values: {gravity: 12.25}, disturbance_time_range: [0.5, 1.0]}
    environments_per_episode: 1
    certification: {trials: 2, confirmation_trials: 2, ladder_factors: [0.5, 1.0]}
    rules: {conformal_episodes: 2, risk_episodes: 3}
    detection_trials: 2
    trials: 2
    safety_trials: 3
