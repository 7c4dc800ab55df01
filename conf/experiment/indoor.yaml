# @package _global_
# Experiment 1 (indoor places): 50 training + 40 test passes of the simulated corridor, ten place
# models (5 per side) on the 16 sonars, per-side connected recognition, the paper's tables.
#   python scripts/recognize.py experiment=indoor
defaults:
  - override /corpus: indoor
  - override /features: indoor_min3
  - override /recognition: indoor
name: indoor
hmm:
  n_states: 5
em:
  n_iter: 8
  embedded_iter: 1
