# Parallel local sweeps with Hydra's joblib launcher (hydra-joblib-launcher).
defaults:
  - joblib
n_jobs: 2
prefer: processes
