# Multi-process data parallel training on one machine (gloo on CPU): Lightning starts `devices`
# processes, each reads its own shard; EM all-reduces its statistics each epoch, gradient training
# normalises over the global batch. equal_batches: the shorter shards end with empty batches
# (weight 0), so every process runs as many (Lightning synchronises the processes once per batch).
# Not under a sweep launcher (docs/distributed.md): hydra/launcher=slurm with trainer=slurm instead.
defaults:
  - cpu
strategy: ddp
devices: 2
equal_batches: true
