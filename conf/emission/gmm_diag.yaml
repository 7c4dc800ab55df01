# Gaussian-mixture emissions per state, diagonal covariances.
defaults:
  - /schema/emission/gmm@_here_
  - _self_
