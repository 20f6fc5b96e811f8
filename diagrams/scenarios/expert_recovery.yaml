# Named configs of the expert recovery study (safe-mpc-expert-recovery --config_name NAME).
# Each entry overrides the job's defaults
# (diagrams.experiments.expert_recovery.ExpertRecoveryConfig).

# Every case, 200 trials each, both experts: the figures of docs/results.md.
default: {}

# Seconds: the paper's three masses, a few trials (the test suite's smoke run).
tiny:
  cases: [{cart_mass: 0.1}, {cart_mass: 0.2}, {cart_mass: 0.3}]
  trials: 3
  duration: 3.0
  disturbance_time_range: [0.2, 1.0]
  required_successes: 0
  workers: 1
