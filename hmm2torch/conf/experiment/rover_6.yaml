# @package _global_
# Experiment 2 (rover situations), values and first derivatives of 6 sensors, 8-state models with 2 Gaussians per state.
#   python scripts/recognize.py experiment=rover_6
defaults:
  - override /corpus: rover
  - override /features: rover_currents
  - override /recognition: rover
name: rover_6
hmm:                       # chosen on validation: python scripts/recognize.py -m experiment=select_rover_6
  n_states: 8
  n_components: 2
validation:                # the operating point by 5-fold cross-validation over the 50 training runs
  folds: 5                 # (10 held-out runs, ~15 features, were too few to choose on)
recognition:
  paper: rover_6
  operating_point:
    max_inserted: 30.0
