# @package _global_
# Structure selection for experiment=rover_8 on the training runs of all five seeds: the 5 held-out
# folds of each seed's 50 training runs pooled (~330 features; one seed's folds, ~66 features, are
# too few to rank jobs a few points apart). The features (values beside their derivatives) and the
# resampling were chosen by experiment=select_rover on seed 0, where the 5-state jobs trailed; this
# multirun chooses states (8, 10) x mixtures (1, 2) by the same rule, writes its rows into its own
# generated table in docs/recognition.md and decodes no test run. The best job's settings are
# those of conf/experiment/rover_8.yaml.
#   python scripts/recognize.py -m experiment=select_rover_seeds
defaults:
  - select_rover
  - _self_
name: select_rover_seeds
validation:
  seeds: [0, 1, 2, 3, 4]
docs:
  select_section: select_rover_seeds
hydra:
  sweeper:
    params:
      features.steps.1.keep: true
      features.resample_step: "null"
      hmm.n_states: 8,10
      hmm.n_components: 1,2
