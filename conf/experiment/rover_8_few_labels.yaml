# @package _global_
# Experiment 2 over five seeds (conf/experiment/rover_8_seeds.yaml: 8 sensors, 110 test runs per
# seed) with few labels: only a share of the training runs keep their labels
# (recognition.semi_supervised, docs/robust_and_semisupervised.md), the semi-supervised passes of
# the indoor few-labels experiment (K = 5 passes, the unlabelled runs' counts weighted 0.2, chosen
# on the indoor validation runs) over every training run; 10 % and 30 % labelled on the same
# corpus of each seed, and all of them (1.0: supervised training on the same split). The
# operating point is chosen on 10 held-out validation runs of the 50 training runs (rover_8
# cross-validates over 5 folds instead: six trainings per seed and variant instead of one).
#   python scripts/recognize.py experiment=rover_8_few_labels
# With the variance prior chosen on the validation runs (docs/robust_and_semisupervised.md):
#   python scripts/recognize.py experiment=rover_8_few_labels compare=null recognition.semi_supervised.variance_prior=20
defaults:
  - rover_8_seeds
  - _self_
name: rover_8_few_labels
compare:
  recognition.semi_supervised.labelled_fraction: [0.1, 0.3, 1.0]
recognition:
  semi_supervised:
    labelled_fraction: 0.1
    n_iter: 5
    unlabelled_weight: 0.2
validation:
  folds: null
docs:
  section: null
