# First derivatives of the six wheel currents only.
_target_: hmm2torch.features.FeaturePipeline
resample_step: null
steps:
  - _target_: hmm2torch.features.SelectSensors
    columns: [current_lf, current_lm, current_lr, current_rf, current_rm, current_rr]
  - _target_: hmm2torch.features.Derivative
  - _target_: hmm2torch.features.Normalize
