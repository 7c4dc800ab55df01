# @package _global_
# Model selection for experiment 2 (2 sensors) on validation data (seed 0, 5-fold cross-validation
# over the 50 training runs; the test set is not decoded): the sensor values beside their
# derivatives or not (features.steps.1.keep) x states x mixture components per model x frames
# in time or resampled to constant travelled distance (features.resample_step, 0.028 m = the mean
# distance per frame, so segment lengths and the scoring tolerance keep their mean size in
# frames); every job chooses its decode-time point on the pooled held-out folds with the grid of
# conf/recognition/rover.yaml (fixed before this selection) and adds its validation row to the
# generated table in docs/recognition.md. The best job's settings are those of
# conf/experiment/rover_2.yaml.
#   python scripts/recognize.py -m experiment=select_rover_2
defaults:
  - rover_2
  - _self_
name: select_rover_2
cache_dir: outputs/recognize/cache
features:                  # the first difference (window 2): the window was chosen after this selection, by
  steps:                   # experiment=select_rover_2_window
    - _target_: hmm2torch.features.SelectSensors
      columns: [roll, pitch]
    - _target_: hmm2torch.features.Derivative
      keep: true
      window: 2
    - _target_: hmm2torch.features.Normalize
validation:
  only: true
docs:
  select_section: select_rover_2
hydra:
  sweeper:
    params:
      features.steps.1.keep: false,true
      features.resample_step: null,0.028
      hmm.n_states: 5,8,10     # 10 added after probes on development seeds 90-92 (not among the reported 0-4)
      hmm.n_components: 1,2
