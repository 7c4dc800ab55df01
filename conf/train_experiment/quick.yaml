# @package _global_
# A few-second smoke run:  python scripts/train.py train_experiment=quick
data:
  n_train: 12
  n_val: 4
  min_length: 10
  max_length: 20
trainer:
  max_epochs: 3
