# Gaussian-mixture emissions per state, two components with full covariances.
defaults:
  - /schema/emission/gmm@_here_
  - _self_
n_components: 2
covariance_type: full
