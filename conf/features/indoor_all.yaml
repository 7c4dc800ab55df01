# All 16 sonars (the paper's HMM2 observation), normalised.
_target_: hmm2torch.features.FeaturePipeline
steps:
  - _target_: hmm2torch.features.Normalize
