# @package _global_
# Derivative window selection for experiment=rover_2 on the pooled folds of the training runs of
# seeds 0-4 (as experiment=select_rover_window for 8 sensors): the rate of change of roll and
# pitch as the least-squares slope over the last `window` frames (features.steps.1.window; 2 is
# the paper's first difference; frames resampled every 0.028 m), with the structure chosen by
# experiment=select_rover_2_seeds (8 x 2) and its criterion (recognised - inserted). Writes its
# rows into its own generated table in docs/recognition.md and decodes no test run; the best
# job's window is that of conf/experiment/rover_2.yaml.
#   python scripts/recognize.py -m experiment=select_rover_2_window
defaults:
  - select_rover_2_seeds
  - _self_
name: select_rover_2_window
docs:
  select_section: select_rover_2_window
hydra:
  sweeper:
    params:
      features.steps.1.keep: true
      features.resample_step: 0.028
      hmm.n_states: 8
      hmm.n_components: 2
      features.steps.1.window: 2,5,8,12,16
