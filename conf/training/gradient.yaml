# Gradient training of unconstrained parameters (logits, Cholesky factors):
# objective ml | mmi, optimizer (any torch.optim class name), lr, weight_decay, mmi_weight, ...
defaults:
  - /schema/training/gradient@_here_
  - _self_
seed: ${seed}
