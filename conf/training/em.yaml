# Baum-Welch EM through Lightning: one epoch = one EM iteration (trainer.max_epochs).
_target_: hmm2torch.training.lightning.EMModule
_partial_: true
algorithm: baum_welch          # baum_welch | viterbi
normalization: second_order    # second_order | first_order
tol: 1.0e-4                    # stop when the total log-likelihood gains less than tol
init: auto                     # auto | left_right | kmeans | none
n_init: 1                      # random restarts (ergodic k-means init)
variance_floor: 0.01           # fraction of the global variance (0 = off)
min_variance: 1.0e-6           # absolute floor (constant features)
min_occupancy: 1.0             # states with fewer expected frames keep their emission
min_component_occupancy: 0.5   # components below are dead
dead_components: reseed        # reseed | remove | keep
seed: ${seed}
