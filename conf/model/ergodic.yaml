# One ergodic HMM2 per class.
defaults:
  - /schema/model/hmm2@_here_
  - _self_
n_states: 3
topology: ergodic
