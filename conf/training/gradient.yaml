# Gradient training of unconstrained parameters (logits, Cholesky factors).
_target_: hmm2torch.training.lightning.GradientModule
_partial_: true
objective: ml                  # ml | mmi (conditional maximum likelihood across classes)
optimizer: adam                # any torch.optim class name
lr: 0.05
weight_decay: 0.0
mmi_weight: 1.0
init: auto
variance_floor: 0.01
min_variance: 1.0e-6
seed: ${seed}
