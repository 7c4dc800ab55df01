# @package _global_
# The indoor experiment (conf/experiment/indoor.yaml) over five simulator seeds with sensor
# dropouts in every run (hmm2torch.sim.faults: each sonar reading missing with probability
# corpus.faults.dropout_rate, in bursts of corpus.faults.dropout_burst_frames frames), recognised
# three ways on the same corpus of each seed: the missing readings marginalised out, and the
# two experiment baselines, every frame with a missing reading dropped (drop_frames) and the
# training runs' sensor means imputed (impute_mean); docs/robust_and_semisupervised.md.
# The features are the indoor ones with the running minimum taken over the readings present in
# its window (RollingMin min_present: 1, missing only when all three readings are); with every
# reading present (drop_frames, impute_mean) they are the indoor features bit for bit.
#   python scripts/recognize.py experiment=indoor_dropouts
#   python scripts/recognize.py experiment=indoor_dropouts corpus.faults.dropout_rate=0.05
#   python scripts/recognize.py experiment=indoor_dropouts 'corpus.faults.dropout_burst_frames=[5,20]'
defaults:
  - indoor_seeds
  - _self_
name: indoor_dropouts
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
    - {_target_: hmm2torch.features.RollingMin, window: 3, min_present: 1}
    - {_target_: hmm2torch.features.Normalize}
recognition:
  track_features:
    left:
      steps:
        - {_target_: hmm2torch.features.SideSelect, side: left, neighbours: 2}
        - {_target_: hmm2torch.features.RollingMin, window: 3, min_present: 1}
        - {_target_: hmm2torch.features.Normalize}
    right:
      steps:
        - {_target_: hmm2torch.features.SideSelect, side: right, neighbours: 2}
        - {_target_: hmm2torch.features.RollingMin, window: 3, min_present: 1}
        - {_target_: hmm2torch.features.Normalize}
docs:
  section: null
