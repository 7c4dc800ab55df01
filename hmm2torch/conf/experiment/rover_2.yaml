# @package _global_
# Experiment 2 (rover situations), first derivatives of 2 sensors, 8-state models with 2 Gaussians per state.
#   python scripts/recognize.py experiment=rover_2
defaults:
  - override /corpus: rover
  - override /features: rover_attitude
  - override /recognition: rover
name: rover_2
hmm:                       # chosen on validation: python scripts/recognize.py -m experiment=select_rover
  n_states: 8
  n_components: 2
recognition:
  paper: rover_2
  operating_point:
    max_inserted: 15.0
