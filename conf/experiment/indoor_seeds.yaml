# @package _global_
# Experiment 1 over five simulator seeds: the indoor experiment (conf/experiment/indoor.yaml) once
# per seed, each with its own validation runs choosing the operating point; mean +- std tables,
# per-seed rows in <output>/seeds.csv, and the generated section of docs/recognition.md.
#   python scripts/recognize.py experiment=indoor_seeds
defaults:
  - indoor
  - _self_
name: indoor_seeds
seeds: [0, 1, 2, 3, 4]
docs:
  section: indoor_seeds
