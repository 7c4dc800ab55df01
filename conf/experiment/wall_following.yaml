# @package _global_
# Real data: connected recognition of the SCITOS G5 sonar stream (24 sonars, ~9 Hz, UCI
# "Wall-Following Robot Navigation Data", ../shared/data/wall-following/). The first 60 % of the
# run in time (cut at a command boundary) trains one HMM2 per navigation command, the rest is
# decoded with the command-loop grammar and scored.
#   python scripts/recognize.py experiment=wall_following [corpus.path=/abs/or/relative.csv]
defaults:
  - override /corpus: null
  - override /recognition: wall_following
name: wall_following
corpus:
  _target_: hmm2torch.experiments.recognize.wall_following_corpus
  path: ../shared/data/wall-following/sensor_readings_24.csv   # relative: to the cwd or the repo root
  train_fraction: 0.6
  snap: true
features:                  # all 24 sonars, normalised on the training part
  _target_: hmm2torch.features.FeaturePipeline
  steps:
    - _target_: hmm2torch.features.Normalize
hmm:
  n_states: 3
  skip: false
validation:
  fraction: 0.0              # one run, cut in time: no validation runs (operating point as configured)
min_segment_length: 3      # a 3-state left-right model needs >= 3 frames (36 % of the commands last 1-2 frames)
em:
  n_iter: 8
  embedded_iter: 0          # 1 pass: 57 s (the core numba forward underflows on the 3279-frame run, torch fallback) and frame accuracy 68 -> 61 %
