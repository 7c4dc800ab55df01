# @package _global_
# Ablation: per-side features (the sonar perpendicular to each wall and its two neighbours,
# 3 dimensions) instead of all 16 sonars for each side's models.
#   python scripts/recognize.py experiment=ablation_features
defaults:
  - override /corpus: indoor
  - override /recognition: indoor
name: indoor_side_features
recognition:
  track_features:
    left:
      _target_: hmm2torch.features.FeaturePipeline
      steps:
        - {_target_: hmm2torch.features.SideSelect, side: left, neighbours: 1}
        - {_target_: hmm2torch.features.Normalize}
    right:
      _target_: hmm2torch.features.FeaturePipeline
      steps:
        - {_target_: hmm2torch.features.SideSelect, side: right, neighbours: 1}
        - {_target_: hmm2torch.features.Normalize}
