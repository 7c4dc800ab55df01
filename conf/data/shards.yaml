# Sequences read lazily from disk, each rank its own shard, batch by batch
# (hmm2torch.training.lightning.ShardedSequenceDataModule; docs/data_at_scale.md):
#   python scripts/train.py data=shards data.train=/path/to/sequences trainer=ddp
# data.train / data.val: a sequence directory (sequences.json), an .npz file or a corpus directory.
defaults:
  - /schema/data/shards@_here_
  - _self_
