# @package _global_
# Experiment 1 (indoor places): 50 training passes (10 held out for validation) + 40 test passes of
# the simulated corridor; per side eight place models (corridor, opposite_door, opposite_t as
# background; start, end, T, door, door_door) on the 16 min-filtered sonars, chosen with
# `-m experiment=select_indoor`; operating point chosen on the validation passes; per-side
# connected recognition, the paper's tables (also written to docs/recognition.md).
#   python scripts/recognize.py experiment=indoor            (make run; five seeds: experiment=indoor_seeds)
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
docs:
  section: indoor
