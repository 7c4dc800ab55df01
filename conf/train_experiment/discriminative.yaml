# @package _global_
# EM is the usual start; this trains the class models jointly with the MMI objective:
#   python scripts/train.py train_experiment=discriminative
defaults:
  - override /training: mmi
trainer:
  max_epochs: 30
