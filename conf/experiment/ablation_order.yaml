# @package _global_
# Ablation: HMM2 (second-order normalisation) vs HMM1 (first-order normalisation) on the same data.
#   python scripts/recognize.py -m experiment=ablation_order
defaults:
  - override /corpus: indoor
  - override /features: indoor_all
  - override /recognition: indoor
name: ablation_order
recognition:
  penalty_sweep: []
hydra:
  sweeper:
    params:
      em.normalization: second_order,first_order
