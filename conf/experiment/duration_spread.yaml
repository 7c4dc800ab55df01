# @package _global_
# The paper's duration claim, simulator variant "spread" (conf/corpus/indoor_duration_spread.yaml:
# door and T-intersection profiles close, lengths differ): HMM2 (second-order normalisation) vs
# HMM1 (first-order) on the same corpus of each of five seeds, everything else equal; door <-> T
# confusion counts with 95 % t-intervals over the seeds, and the models' duration pmfs beside
# the training segment lengths (<output>/duration_pmf.png, docs/img/).
#   python scripts/recognize.py experiment=duration_spread
defaults:
  - indoor
  - override /corpus: indoor_duration_spread
  - override /recognition: indoor   # the 16-sonar place models the study was run with
  - _self_
name: duration_spread
cache_dir: outputs/recognize/cache     # the corpus of a seed is simulated once for both variants
seeds: [0, 1, 2, 3, 4]
em:
  embedded_iter: 0          # segment-level Baum-Welch only, for both variants (twenty runs per study)
compare:
  em.normalization: [second_order, first_order]
study:
  groups:
    door->T: [[open_door_left, open_door_right, door_door], [t_left, t_right]]
    T->door: [[t_left, t_right], [open_door_left, open_door_right, door_door]]
    T->other: [[t_left, t_right], [start_left, end_left, start_right, end_right]]
  duration_labels:
    left: [open_door_left, t_left]
docs:
  section: duration_spread
