# @package _global_
# Hybrid HMM2 / network recognition of the paper's indoor places (the corpus, features and
# Gaussian recogniser of experiment=indoor), printed beside the Gaussian run, a per-frame random
# forest and the frozen forest as HMM2 emissions, all measured in this run.
#   python scripts/recognize.py experiment=indoor_hybrid
defaults:
  - /emission@hybrid.emission: mlp
  - override /corpus: indoor
  - override /features: indoor_all
  - override /recognition: indoor
name: indoor_hybrid
hmm:
  n_states: 5
em:
  n_iter: 8
  embedded_iter: 0           # the Gaussian row is the segment-trained recogniser
hybrid:
  n_states: 5                # as the Gaussian models: first alignment and transitions from them
  initial: gaussian
  n_rounds: 2
  transition_iter: 3
  val_fraction: 0.2          # the last 20 % of the training runs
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
