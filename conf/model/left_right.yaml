# One HMM2 per class; topology left-right (no skip), free ending.
defaults:
  - /schema/model/hmm2@_here_
  - _self_
n_states: 3
