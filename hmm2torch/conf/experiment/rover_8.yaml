# @package _global_
# Experiment 2 (rover situations), values and first derivatives of 8 sensors, 10-state models with 1 Gaussian per state.
#   python scripts/recognize.py experiment=rover_8
defaults:
  - override /corpus: rover
  - override /features: rover_all
  - override /recognition: rover
name: rover_8
hmm:                       # chosen on validation: python scripts/recognize.py -m experiment=select_rover
  n_states: 10             # (95.5 % recognised, 6.1 % inserted on the pooled folds)
  n_components: 1
validation:                # the operating point by 5-fold cross-validation over the 50 training runs
  folds: 5                 # (10 held-out runs, ~15 features, were too few to choose on)
recognition:
  paper: rover_8
