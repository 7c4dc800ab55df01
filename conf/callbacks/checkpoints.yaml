# A checkpoint after every EM iteration (iter001.ckpt, ...) plus last.ckpt, no duration figures
# (the recognition job's default: it trains many place models).
defaults:
  - /schema/callbacks/callbacks@_here_
  - _self_
checkpoint:
  dirpath: ${paths.output_dir}/checkpoints
durations: null
