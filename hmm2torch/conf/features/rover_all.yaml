# The rover experiment's features: first derivatives of roll, pitch and the six wheel currents.
_target_: hmm2torch.features.FeaturePipeline
resample_step: null      # e.g. 0.03 (m) to resample to constant travelled distance
steps:
  - _target_: hmm2torch.features.SelectSensors
    columns: [roll, pitch, current_lf, current_lm, current_lr, current_rf, current_rm, current_rr]
  - _target_: hmm2torch.features.Derivative
  - _target_: hmm2torch.features.Normalize
