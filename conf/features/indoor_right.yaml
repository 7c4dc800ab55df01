# The paper's per-side features: the sonar perpendicular to the right wall and its two neighbours
# (front to back), normalised on training data.
_target_: hmm2torch.features.FeaturePipeline
steps:
  - _target_: hmm2torch.features.SideSelect
    side: right
    neighbours: 1
  - _target_: hmm2torch.features.Normalize
