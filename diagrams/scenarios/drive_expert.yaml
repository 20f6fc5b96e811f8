# Named configs of the driving expert job (safe-mpc-drive-expert --config_name NAME).
# Each entry overrides the job's defaults (diagrams.experiments.drive_expert.DriveExpertConfig).

# The job as `make drive-expert` runs it: 100 seeded starts per model and condition, 3 laps.
default: {}

# Seconds of everything (the test suite's smoke run): short identification runs, a small SSGP,
# one trial per model and condition (and per arm of the online study) over a fifth of a lap.
tiny:
  data: {runs: 1, duration: 6.0}
  heldout: {runs: 1, duration: 3.0, seed: 1}
  ssgp: {frequencies: 10, fit_iterations: 5}
  horizon: 25
  trials: 1
  laps: 0.2
  workers: 1
  online: {trials: 1}
