# @package _global_
# Ablation: number of states per model.   python scripts/recognize.py -m experiment=ablation_states
defaults:
  - override /corpus: indoor
  - override /features: indoor_all
  - override /recognition: indoor
name: ablation_states
recognition:
  penalty_sweep: []
hydra:
  sweeper:
    params:
      hmm.n_states: 3,5,7
