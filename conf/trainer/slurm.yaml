# Multi-node DDP under Slurm: one process per Slurm task (Lightning reads SLURM_PROCID,
# SLURM_LOCALID, SLURM_NODEID, SLURM_NTASKS); devices and num_nodes come from the cluster group,
# which also sets hydra/launcher=slurm's tasks_per_node and nodes. See docs/distributed.md.
defaults:
  - cpu
accelerator: auto
strategy: ddp
devices: ${cluster.tasks_per_node}
num_nodes: ${cluster.nodes}
equal_batches: true
