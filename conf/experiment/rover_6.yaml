# @package _global_
# Experiment 2 (rover situations), values and rates of change (the least-squares slope over the last 16 frames) of
# 6 sensors, 8-state models with 2 Gaussians per state.
#   python scripts/recognize.py experiment=rover_6
defaults:
  - override /corpus: rover
  - override /features: rover_currents
  - override /recognition: rover
name: rover_6
hmm:                       # chosen on validation: python scripts/recognize.py -m experiment=select_rover_6
  n_states: 8
  n_components: 2
features:                  # the derivative window by -m experiment=select_rover_6_window (the pooled folds of seeds
  steps:                   # 0-4: 16 frames 90.2 % recognised, 0.0 % inserted; 2 frames, the first difference, 89.3 / 1.8)
    - _target_: hmm2torch.features.SelectSensors
      columns: [current_lf, current_lm, current_lr, current_rf, current_rm, current_rr]
    - _target_: hmm2torch.features.Derivative
      keep: true
      window: 16
    - _target_: hmm2torch.features.Normalize
validation:                # the operating point by 5-fold cross-validation over the 50 training runs
  folds: 5                 # (10 held-out runs, ~15 features, were too few to choose on)
recognition:
  paper: rover_6
  operating_point:
    max_inserted: 30.0
