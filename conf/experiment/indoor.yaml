# @package _global_
# Experiment 1 (indoor places): 50 training passes (10 held out for validation) + 40 test passes of
# the simulated corridor; each side recognised independently from its own five sonars
# (conf/recognition/indoor_per_side.yaml: corridor, start, end, T and door models of that side,
# 5 states x 1 Gaussian; door_door is a left and a right door event facing each other), chosen on
# validation with `-m experiment=select_indoor` over these and the 16-sonar place models
# (recognition=indoor: door_door and opposite-side background models on all 16 min-filtered
# sonars, conf/features/indoor_min3.yaml); operating point chosen on the validation passes; the
# paper's tables (also written to docs/recognition.md).
#   python scripts/recognize.py experiment=indoor            (make run; five seeds: experiment=indoor_seeds)
defaults:
  - override /corpus: indoor
  - override /features: indoor_min3
  - override /recognition: indoor_per_side
name: indoor
hmm:                       # chosen on validation: python scripts/recognize.py -m experiment=select_indoor
  n_states: 5
  n_components: 1
em:
  n_iter: 8
  embedded_iter: 1
docs:
  section: indoor
