# @package _global_
# Experiment 2 (rover situations), first derivatives of 2 sensors, 5-state models with 1 Gaussian per state.
#   python scripts/recognize.py experiment=rover_2
defaults:
  - override /corpus: rover
  - override /features: rover_attitude
  - override /recognition: rover
name: rover_2
hmm:                       # chosen on validation: python scripts/recognize.py -m experiment=select_rover_2
  n_states: 5              # (six jobs tie at 80 % recognised, 0 inserted: the fewest parameters, frames in time)
  n_components: 1
recognition:
  paper: rover_2
  operating_point:
    max_inserted: 15.0
