# Sequences sampled from known HMM2s, one per class (hmm2torch.training.data.SimulatedDataModule;
# every option and its default: scripts/train.py --help).
defaults:
  - /schema/data/simulated@_here_
  - _self_
