# @package _global_
# Experiment 2 (rover situations), first derivatives of 8 sensors, 5-state models.
#   python scripts/recognize.py experiment=rover_8
defaults:
  - override /corpus: rover
  - override /features: rover_all
  - override /recognition: rover
name: rover_8
hmm:
  n_states: 5
recognition:
  paper: rover_8
