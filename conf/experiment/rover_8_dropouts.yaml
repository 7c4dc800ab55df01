# @package _global_
# Experiment 2 with 8 sensors (conf/experiment/rover_8_seeds.yaml: five simulator seeds, 110 test
# runs each, the operating point by 5-fold cross-validation over the training runs) with sensor
# dropouts in every run (hmm2torch.sim.faults: each reading of the 8 sensors missing with
# probability corpus.faults.dropout_rate, in bursts of corpus.faults.dropout_burst_frames frames),
# recognised three ways on the same corpus of each seed: the missing readings marginalised out
# and the two experiment baselines, every frame with a missing reading dropped (drop_frames) and
# the training runs' sensor means imputed (impute_mean); docs/robust_and_semisupervised.md.
# The features are rover_8's (values and their least-squares slope over the last 12 frames) with
# the slope taken over the readings present in its window (Derivative min_present: 6, missing
# only when fewer than 6 of the 12 readings are); with every reading present (drop_frames,
# impute_mean) they are rover_8's features bit for bit. min_present: 6 is set here, not chosen
# on validation runs.
#   python scripts/recognize.py experiment=rover_8_dropouts
#   python scripts/recognize.py experiment=rover_8_dropouts corpus.faults.dropout_rate=0.05
#   python scripts/recognize.py experiment=rover_8_dropouts 'corpus.faults.dropout_burst_frames=[5,20]'
defaults:
  - rover_8_seeds
  - _self_
name: rover_8_dropouts
missing: marginalise
compare:
  missing: [marginalise, drop_frames, impute_mean]
corpus:
  faults:
    enabled: true
    fraction: 1.0
    kinds: [dropout]
    dropout_rate: 0.2
features:
  steps:
    - _target_: hmm2torch.features.SelectSensors
      columns: [roll, pitch, current_lf, current_lm, current_lr, current_rf, current_rm, current_rr]
    - {_target_: hmm2torch.features.Derivative, keep: true, window: 12, min_present: 6}
    - {_target_: hmm2torch.features.Normalize}
docs:
  section: null
