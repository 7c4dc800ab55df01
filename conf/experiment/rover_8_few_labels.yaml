# @package _global_
# Experiment 2 over five seeds (conf/experiment/rover_8_seeds.yaml: 8 sensors, 110 test runs per
# seed) with few labels: only a share of the training runs keep their labels
# (recognition.semi_supervised, docs/robust_and_semisupervised.md), then semi-supervised passes
# over every training run, the unlabelled runs' counts weighted 0.2 (chosen on the indoor
# validation runs), K = 10 passes with a variance prior of 1000 frames toward the pooled
# within-state variance (a situation's states then share nearly one variance; chosen on the five
# seeds' pooled rover validation runs at 10 %); the big and small hill models' state means tied in
# roll and its rate of change (a hill's roll follows the path across it, not its height; chosen
# on the same validation runs); 10 %, 30 % and all of the training runs labelled
# on the same corpus of each seed (1.0: supervised training on the same split). The operating
# point is chosen on 10 held-out validation runs of the 50 training runs (rover_8
# cross-validates over 5 folds instead: six trainings per seed and variant instead of one).
#   python scripts/recognize.py experiment=rover_8_few_labels
#   python scripts/recognize.py experiment=rover_8_few_labels compare=null                    # 10 % only
# Without the tied hill means (the previous default):
#   python scripts/recognize.py experiment=rover_8_few_labels compare=null 'recognition.semi_supervised.tie_means=[]'
# The earlier passes (K = 5, without and with the weaker prior of 20 frames):
#   python scripts/recognize.py experiment=rover_8_few_labels recognition.semi_supervised.n_iter=5 recognition.semi_supervised.variance_prior=0
#   python scripts/recognize.py experiment=rover_8_few_labels compare=null recognition.semi_supervised.n_iter=5 recognition.semi_supervised.variance_prior=20
defaults:
  - rover_8_seeds
  - _self_
name: rover_8_few_labels
compare:
  recognition.semi_supervised.labelled_fraction: [0.1, 0.3, 1.0]
recognition:
  semi_supervised:
    labelled_fraction: 0.1
    n_iter: 10
    unlabelled_weight: 0.2
    variance_prior: 1000.0
    tie_means:
      - models: [big_hill, small_hill]
        features: [roll, d_roll]
validation:
  folds: null
docs:
  section: null
