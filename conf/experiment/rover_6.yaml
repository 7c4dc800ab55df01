# @package _global_
# Experiment 2 (rover situations), first derivatives of 6 sensors, 5-state models.
#   python scripts/recognize.py experiment=rover_6
defaults:
  - override /corpus: rover
  - override /features: rover_currents
  - override /recognition: rover
name: rover_6
hmm:
  n_states: 5
recognition:
  paper: rover_6
  operating_point:
    max_inserted: 30.0
