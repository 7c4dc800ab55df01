# Gaussian-mixture emissions per state, spherical covariances.
defaults:
  - /schema/emission/gmm@_here_
  - _self_
covariance_type: spherical
