# Gaussian-mixture emissions per state.
_target_: hmm2torch.training.build.build_emission
_partial_: true
n_components: 1
covariance_type: diag
