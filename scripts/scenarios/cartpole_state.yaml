# Named configs of the fully observable cart-pole job (safe-mpc-cartpole-state --config_name NAME).
# Each entry overrides the job's defaults (diagrams.experiments.cartpole_state.CartPoleStateConfig).

# The paper's reproduction, as `make run` runs it.
default: {}

# The deployable switch measured in full: three training seeds, 200 fresh trials per family and
# arm (about three times `make run`'s time, and more).
deployable_full:
  training_seeds: 3
  deployable: {trials: 200}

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
    rules: {conformal_episodes: 2}
    detection_trials: 2
    trials: 2
