# Baum-Welch EM through Lightning: one epoch = one EM iteration (trainer.max_epochs). The options
# and their defaults are those of hmm2torch.training.em.EMConfig: algorithm (baum_welch | viterbi),
# normalization (second_order | first_order), tol, init, n_init, init_iter, variance_floor,
# min_variance, min_occupancy, min_component_occupancy, dead_components, seed, missing.
defaults:
  - /schema/training/em@_here_
  - _self_
seed: ${seed}
missing: ${missing}   # the job's top-level missing (error | marginalise); set that one, not this
