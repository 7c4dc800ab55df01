# First derivatives of roll and pitch only.
_target_: hmm2torch.features.FeaturePipeline
resample_step: null
steps:
  - _target_: hmm2torch.features.SelectSensors
    columns: [roll, pitch]
  - _target_: hmm2torch.features.Derivative
  - _target_: hmm2torch.features.Normalize
