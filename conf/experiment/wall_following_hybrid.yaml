# @package _global_
# Hybrid HMM2 / network recognition of the real SCITOS G5 sonar stream (split of
# experiment=wall_following: first 60 % of the frames in time for training, the rest for test).
# Prints the hybrid beside the Gaussian recogniser, a per-frame random forest and the frozen
# forest as HMM2 emissions, all measured in this run.
#   python scripts/recognize.py experiment=wall_following_hybrid
defaults:
  - /emission@hybrid.emission: mlp
  - override /corpus: null
  - override /recognition: wall_following
name: wall_following_hybrid
corpus:
  _target_: hmm2torch.experiments.recognize.wall_following_corpus
  path: ../shared/data/wall-following/sensor_readings_24.csv
  train_fraction: 0.6
  snap: true
features:
  _target_: hmm2torch.features.FeaturePipeline
  steps:
    - _target_: hmm2torch.features.Normalize
hmm:                       # the Gaussian recogniser of experiment=wall_following
  n_states: 3
  skip: false
min_segment_length: 3
em:
  n_iter: 8
  embedded_iter: 0
hybrid:
  n_states: 1              # states per command (a third of the commands last 1-2 frames)
  initial: uniform         # first targets: segments spread over their states
  n_rounds: 1              # align / train rounds (one state per command: the alignment is the labels)
  transition_iter: 3       # EM iterations of the transitions with the network fixed
  val_fraction: 0.2        # last 20 % of the training part: early stopping, entry penalty, alpha
  refit: true              # then retrain on the whole training part for the chosen epochs
  refit_from: trained      # the fit part's network trained on (chosen over a new one on the selection part)
  penalty_grid: [0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0]
  alpha_grid: [0.0, 0.5, 1.0]
  scale_grid: [1.0, 2.0, 4.0, 8.0]   # emission scales: a large one decodes the per-frame argmax
  # the per-frame forest's posteriors as a second expert of the network, their weight chosen with
  # the point (0: the network alone); the grid chosen on the selection experiment's held-out part
  expert_weight_grid: [0.0, 0.5, 1.0, 2.0, 4.0, 8.0]
  decoder_grid: [viterbi, posterior]  # the frame decoder is chosen with the point, on validation
  point_criterion: frames  # the point rule: frame accuracy, then recognised - inserted
  forest_trees: 300
  forest_jobs: 1
  train:
    max_epochs: 150
    patience: 30
    batch_size: 8          # chunks of 16 frames: 128 frames per step
    chunk: 16
    lr: 0.003
    weight_decay: 0.0001
  sequence:                # boosted MMI plus the frame term after the frame training
    objective: mmi
    n_epochs: 10
    lr: 1.0e-4
    chunk_frames: 200
    boost: 0.5
    frame_weight: 1.0
    batch_size: 8
    weight_decay: 0.0
    patience: 3            # the epochs chosen on the validation objective (stop after 3 without a better one)
  emission:
    encoding: steps        # 0/1 indicators at the bin edges (the commands follow thresholds on distances)
    bins: tree             # edges at the thresholds of a per-feature tree on the state targets
    ring_pool: [3, 5, 7]   # minima over 3, 5, 7 neighbouring sonars of the ring (nearest obstacle per sector)
    n_bins: 16
    seed: ${seed}          # the network's draw follows the run's seed (as the forests do)
    hidden: 256
    layers: 2
    dropout: 0.0
    context: [0, 0]
