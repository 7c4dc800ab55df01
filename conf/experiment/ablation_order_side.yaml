# @package _global_
# Ablation: HMM2 vs HMM1 normalisation with the per-side features (3 sonars per side), where
# the emissions separate doors from T-intersections less well than with all 16 sonars.
#   python scripts/recognize.py -m experiment=ablation_order_side
defaults:
  - override /corpus: indoor
  - override /recognition: indoor
name: ablation_order_side
recognition:
  penalty_sweep: []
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
hydra:
  sweeper:
    params:
      em.normalization: second_order,first_order
