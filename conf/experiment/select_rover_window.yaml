# @package _global_
# Derivative window selection for experiment=rover_8 on the pooled folds of the training runs of
# seeds 0-4 (as experiment=select_rover_seeds): the rate of change of each sensor as the
# least-squares slope over the last `window` frames (features.steps.1.window; 2 is the paper's
# first difference), with the states x mixtures chosen there (8 x 2). The grid was set after
# probes on development seeds 90-92 (not among the reported 0-4). Writes its rows into its own
# generated table in docs/recognition.md and decodes no test run; the best job's window is that
# of conf/experiment/rover_8.yaml.
#   python scripts/recognize.py -m experiment=select_rover_window
defaults:
  - select_rover_seeds
  - _self_
name: select_rover_window
docs:
  select_section: select_rover_window
hydra:
  sweeper:
    params:
      features.steps.1.keep: true
      features.resample_step: "null"
      hmm.n_states: 8
      hmm.n_components: 2
      features.steps.1.window: 2,5,8,12,16
