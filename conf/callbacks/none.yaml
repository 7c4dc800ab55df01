# No checkpoints, no duration figures.
defaults:
  - /schema/callbacks/callbacks@_here_
  - _self_
checkpoint: null
durations: null
