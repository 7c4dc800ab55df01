# @package _global_
# Experiment 1 (conf/experiment/indoor.yaml) with few labels: only a share of the training runs
# keep their labels (recognition.semi_supervised, docs/robust_and_semisupervised.md); the place
# models train on those, then semi-supervised EM passes run over every training run (the
# unlabelled ones decoded by the free grammar's network of all place models).
#   python scripts/recognize.py experiment=indoor_few_labels
#   python scripts/recognize.py experiment=indoor_few_labels recognition.semi_supervised.labelled_fraction=0.3
# Self-training of the unlabelled runs on their decoded label sequences (pseudo-labels; the other
# options: unlabelled_weight_end, confidence_keep, entry_penalty; docs/robust_and_semisupervised.md):
#   python scripts/recognize.py experiment=indoor_few_labels recognition.semi_supervised.n_iter=5 recognition.semi_supervised.unlabelled_weight=1.0 recognition.semi_supervised.pseudo_labels=sequence recognition.semi_supervised.entry_penalty=-40
# With the variance prior toward the pooled within-state variance (chosen on the five seeds'
# validation runs among the self-training options, docs/robust_and_semisupervised.md):
#   python scripts/recognize.py experiment=indoor_few_labels 'seeds=[0,1,2,3,4]' recognition.semi_supervised.n_iter=5 recognition.semi_supervised.unlabelled_weight=0.2 recognition.semi_supervised.variance_prior=20
defaults:
  - indoor
  - _self_
name: indoor_few_labels
recognition:
  semi_supervised:
    labelled_fraction: 0.1
    n_iter: 2
    unlabelled_weight: 0.2  # the unlabelled runs count a fifth (1.0: plain EM)
docs:
  section: null
