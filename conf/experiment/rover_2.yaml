# @package _global_
# Experiment 2 (rover situations), values and rates of change (the least-squares slope over the last 12 frames) of 2
# sensors resampled to constant travelled distance, 8-state models with 2 Gaussians per state.
#   python scripts/recognize.py experiment=rover_2
defaults:
  - override /corpus: rover
  - override /features: rover_attitude
  - override /recognition: rover
name: rover_2
hmm:                       # chosen on validation: python scripts/recognize.py -m experiment=select_rover_2
  n_states: 8              # (seed 0: two jobs tie at 83.3 recognised - inserted, 8 x 2 resampled inserts fewer
  n_components: 2          # than 8 x 1 in time); -m experiment=select_rover_2_seeds (seeds 0-4) keeps 8 x 2
features:
  resample_step: 0.028     # m: the mean distance per frame
  steps:                   # the derivative window by -m experiment=select_rover_2_window (the pooled folds of seeds 0-4:
    - _target_: hmm2torch.features.SelectSensors   # 12 frames 87.8 recognised - inserted; 2 frames 79.3)
      columns: [roll, pitch]
    - _target_: hmm2torch.features.Derivative
      keep: true
      window: 12
    - _target_: hmm2torch.features.Normalize
validation:                # the operating point by 5-fold cross-validation over the 50 training runs
  folds: 5                 # (10 held-out runs, ~15 features, were too few to choose on)
recognition:
  paper: rover_2
  operating_point:
    max_inserted: 15.0
    # recognised - inserted: with 2 sensors the insertion target (15 %) binds. Decided on development
    # seeds 90-92 (not among the reported seeds 0-4): the most recognitions within 15 % inserted on
    # the held-out folds inserted 16.4 % on their test runs, recognised - inserted 11.2 %
    criterion: accuracy
