# Multi-process data parallel training on one machine (gloo on CPU): Lightning starts `devices`
# processes, each reads its own shard; EM all-reduces its statistics each epoch, gradient training
# normalises over the global batch. pad_shards: every shard padded with zero-length sequences
# (weight 0) to the same number of batches (Lightning synchronises the processes once per batch).
# Not under a sweep launcher (docs/distributed.md): hydra/launcher=slurm with trainer=slurm instead.
defaults:
  - cpu
strategy: ddp
devices: 2
pad_shards: true
