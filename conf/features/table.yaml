# Template features for your own data (corpus=table / corpus=rosbag): every sensor column,
# normalised on the training runs. Copy to conf/features/<mine>.yaml and add steps, e.g.
#   - _target_: hmm2torch.features.SelectSensors   # keep some columns (names or indices)
#     columns: [front, left]
#   - _target_: hmm2torch.features.Derivative      # first differences (keep: true keeps the values too)
_target_: hmm2torch.features.FeaturePipeline
steps:
  - _target_: hmm2torch.features.Normalize
