# @package _global_
# Experiment 2 over five seeds (conf/experiment/rover_8_seeds.yaml: 8 sensors, 110 test runs per
# seed, the operating point by 5-fold cross-validation over the 50 training runs) with few labels:
# only a share of the training runs keep their labels (recognition.semi_supervised,
# docs/robust_and_semisupervised.md), the semi-supervised passes of the indoor few-labels
# experiment (K = 5 passes, the unlabelled runs' counts weighted 0.2, chosen on the indoor
# validation runs) over every training run; 10 % and 30 % labelled on the same corpus of each seed.
#   python scripts/recognize.py experiment=rover_8_few_labels
defaults:
  - rover_8_seeds
  - _self_
name: rover_8_few_labels
compare:
  recognition.semi_supervised.labelled_fraction: [0.1, 0.3]
recognition:
  semi_supervised:
    labelled_fraction: 0.1
    n_iter: 5
    unlabelled_weight: 0.2
docs:
  section: null
