# @package _global_
# Experiment 2 (rover situations), first derivatives of 8 sensors, 8-state models with 2 Gaussians per state.
#   python scripts/recognize.py experiment=rover_8
defaults:
  - override /corpus: rover
  - override /features: rover_all
  - override /recognition: rover
name: rover_8
hmm:                       # chosen on validation: python scripts/recognize.py -m experiment=select_rover
  n_states: 8
  n_components: 2
recognition:
  paper: rover_8
