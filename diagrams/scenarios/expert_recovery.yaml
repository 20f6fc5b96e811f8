# Named configs of the expert recovery study (safe-mpc-expert-recovery --config_name NAME).
# Each entry overrides the job's defaults
# (diagrams.experiments.expert_recovery.ExpertRecoveryConfig).

# Every case, 200 trials each, the told, adaptive and not-told experts: the figures of
# docs/results.md.
default: {}

# Seconds: the paper's three masses, a few trials (the test suite's smoke run).
tiny:
  cases: [{cart_mass: 0.1}, {cart_mass: 0.2}, {cart_mass: 0.3}]
  trials: 3
  duration: 3.0
  disturbance_time_range: [0.2, 1.0]
  required_successes: 0
  workers: 1
  handover:
    cases: [{cart_mass: 0.1}]
    time_range: [0.3, 0.8]
    learner:
      demonstrations: {episodes: 3, duration: 3.0}
      network: {hidden_sizes: [16, 16]}
      training: {max_epochs: 4, patience: 4}
    policy: {num_samples: 4}

# Every case with the paper's real-time expert beside the default three: one DDP iteration a
# tick, never a restart, told of each change (fixed_one_iteration_expert).
paper_real_time:
  experts:
    fixed_one_iteration:
      mpc: {max_iterations_per_tick: 1, restart_on_model_change: false, restart_on_stall: false}
