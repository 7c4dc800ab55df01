# @package _global_
# Derivative window selection for experiment=rover_6 on the pooled folds of the training runs of
# seeds 0-4 (as experiment=select_rover_window for 8 sensors): the rate of change of each wheel
# current as the least-squares slope over the last `window` frames (features.steps.1.window; 2 is
# the paper's first difference), with the structure chosen by experiment=select_rover_6 (8 x 2, in
# time). Writes its rows into its own generated table in docs/recognition.md and decodes no test
# run; the best job's window is that of conf/experiment/rover_6.yaml.
#   python scripts/recognize.py -m experiment=select_rover_6_window
defaults:
  - select_rover_6
  - _self_
name: select_rover_6_window
validation:
  seeds: [0, 1, 2, 3, 4]
docs:
  select_section: select_rover_6_window
hydra:
  sweeper:
    params:
      features.steps.1.keep: true
      features.resample_step: "null"
      hmm.n_states: 8
      hmm.n_components: 2
      features.steps.1.window: 2,5,8,12,16
