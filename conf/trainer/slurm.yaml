# Multi-node DDP under Slurm (Lightning reads the SLURM_* environment).
defaults:
  - cpu
accelerator: auto
strategy: ddp
devices: auto
num_nodes: 1
