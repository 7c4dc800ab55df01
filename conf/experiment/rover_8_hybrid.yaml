# @package _global_
# Hybrid HMM2 / network recognition of the rover situations (corpus, features and Gaussian
# recogniser of experiment=rover_8), beside the Gaussian run, a per-frame random forest and the
# frozen forest as HMM2 emissions, all measured in this run.
#   python scripts/recognize.py experiment=rover_8_hybrid
defaults:
  - /emission@hybrid.emission: mlp
  - override /corpus: rover
  - override /features: rover_all
  - override /recognition: rover
name: rover_8_hybrid
hmm:
  n_states: 5
features:                  # the paper's features, first derivatives only (the table in docs/hybrid.md was
  steps:                   # measured with them; experiment=rover_8 adds the values and takes 12-frame slopes, chosen on validation)
    - _target_: hmm2torch.features.SelectSensors
      columns: [roll, pitch, current_lf, current_lm, current_lr, current_rf, current_rm, current_rr]
    - _target_: hmm2torch.features.Derivative
      keep: false
    - _target_: hmm2torch.features.Normalize
recognition:
  paper: rover_8
hybrid:
  n_states: 5
  initial: gaussian
  n_rounds: 2
  transition_iter: 3
  val_fraction: 0.2
  refit: true
  penalty_grid: [0.0, -5.0, -10.0, -20.0]
  alpha_grid: [0.5, 1.0]
  forest_trees: 300
  forest_jobs: 1
  train:
    max_epochs: 60
    patience: 8
    batch_size: 16
    chunk: 64
    lr: 0.003
    weight_decay: 0.0001
  sequence: null
  emission:
    encoding: standard
    hidden: 128
    layers: 2
    dropout: 0.1
    context: [2, 2]
