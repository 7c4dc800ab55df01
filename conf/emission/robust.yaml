# Heavy-tailed emissions: a Student-t mixture per state (hmm2torch.emissions.robust), trained by
# EM through its latent scale weights, so that single spikes get little weight.
# Recognition job:  python scripts/recognize.py experiment=indoor +emission@hmm.emission=robust
#   (the number of components and the covariance type come from hmm.*)
# Training job:     python scripts/train.py emission=robust
_target_: hmm2torch.emissions.robust.build_student_t
_partial_: true
n_components: 1
covariance_type: diag
dof: 4.0               # initial (learn_dof: true) or fixed degrees of freedom
learn_dof: true        # re-estimate the degrees of freedom in every M-step
dtype: float64
