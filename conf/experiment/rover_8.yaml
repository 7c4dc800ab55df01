# @package _global_
# Experiment 2 (rover situations), values and rates of change (the least-squares slope over the last 12 frames) of
# 8 sensors, 8-state models with 2 Gaussians per state.
#   python scripts/recognize.py experiment=rover_8
defaults:
  - override /corpus: rover
  - override /features: rover_all
  - override /recognition: rover
name: rover_8
hmm:                       # chosen on validation: the features by python scripts/recognize.py -m experiment=select_rover
  n_states: 8              # (seed 0), states x mixtures by -m experiment=select_rover_seeds (the folds of seeds
  n_components: 2          # 0-4 pooled: 92.1 % recognised, 6.1 % inserted; 8 x 1 and 10 x 1/2 91.8 %)
features:                  # the derivative window by -m experiment=select_rover_window (the pooled folds of seeds 0-4:
  steps:                   # 12 frames 92.7 % recognised, 0.9 % inserted; 2 frames, the first difference, 92.1 / 6.1)
    - _target_: hmm2torch.features.SelectSensors
      columns: [roll, pitch, current_lf, current_lm, current_lr, current_rf, current_rm, current_rr]
    - _target_: hmm2torch.features.Derivative
      keep: true
      window: 12
    - _target_: hmm2torch.features.Normalize
validation:                # the operating point by 5-fold cross-validation over the 50 training runs
  folds: 5                 # (10 held-out runs, ~15 features, were too few to choose on)
recognition:
  paper: rover_8
