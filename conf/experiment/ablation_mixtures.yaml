# @package _global_
# Ablation: Gaussian mixture components per state.   python scripts/recognize.py -m experiment=ablation_mixtures
defaults:
  - override /corpus: indoor
  - override /features: indoor_all
  - override /recognition: indoor
name: ablation_mixtures
recognition:
  penalty_sweep: []
hydra:
  sweeper:
    params:
      hmm.n_components: 1,2,4
