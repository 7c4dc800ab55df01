# All 16 sonars (the paper's HMM2 observation) after a causal 3-frame running minimum (removes
# single-frame missed echoes, which read the maximum range), normalised.
_target_: hmm2torch.features.FeaturePipeline
steps:
  - _target_: hmm2torch.features.RollingMin
    window: 3
  - _target_: hmm2torch.features.Normalize
