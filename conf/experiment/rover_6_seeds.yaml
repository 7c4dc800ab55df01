# @package _global_
# Experiment 2 (rover, features of conf/experiment/rover_6.yaml) over five simulator seeds, each
# with 110 test runs (~140 features seen, the paper saw 135) and its own validation runs choosing
# the operating point; mean +- std tables, per-seed rows in <output>/seeds.csv, docs section.
#   python scripts/recognize.py experiment=rover_6_seeds
defaults:
  - rover_6
  - _self_
name: rover_6_seeds
corpus:
  n_test: 110
seeds: [0, 1, 2, 3, 4]
docs:
  section: rover_6_seeds
