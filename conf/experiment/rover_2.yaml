# @package _global_
# Experiment 2 (rover situations), first derivatives of 2 sensors, 5-state models.
#   python scripts/recognize.py experiment=rover_2
defaults:
  - override /corpus: rover
  - override /features: rover_attitude
  - override /recognition: rover
name: rover_2
hmm:
  n_states: 5
recognition:
  paper: rover_2
  operating_point:
    max_inserted: 15.0
