# @package _global_
# Sweep over the number of states and mixture components, in parallel locally:
#   python scripts/train.py train_experiment=sweep
# on a Slurm cluster:  python scripts/train.py train_experiment=sweep hydra/launcher=slurm
defaults:
  - override /hydra/launcher: local
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      model.n_states: 3,4,5
      emission.n_components: 1,2
