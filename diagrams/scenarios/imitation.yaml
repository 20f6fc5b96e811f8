# Named configs of the imitation checks (safe-mpc-imitation --config_name NAME).

# 150 demonstration episodes, 100 learner-alone trials.
default: {}

# A few seconds of every check.
tiny:
  demonstrations: {episodes: 3, duration: 3.0}
  heldout: {episodes: 1, duration: 3.0, seed: 1}
  network: {hidden_sizes: [16, 16]}
  training: {max_epochs: 4, patience: 4}
  evaluation: {trials: 2, duration: 2.0, auroc_runs: 2, compute_runs: 1, handover_time: 1.0}
  workers: 1
