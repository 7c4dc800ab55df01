_target_: hmm2torch.training.build.build_model
_partial_: true
n_states: 3
topology: ergodic
skip: false
end: free
