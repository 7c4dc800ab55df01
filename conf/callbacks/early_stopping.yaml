# The default callbacks plus early stopping: stop once the per-frame training log-likelihood
# gains less than min_delta over `patience` consecutive EM iterations.
defaults:
  - default
  - _self_
early_stopping:
  min_delta: 1.0e-3
  patience: 2
