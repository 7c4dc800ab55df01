# One HMM2 per class; topology left-right (no skip), free ending.
_target_: hmm2torch.training.build.build_model
_partial_: true
n_states: 3
topology: left_right
skip: false
end: free
