# Where a job runs on a Slurm cluster: one setting read by both hydra/launcher=slurm (submitit:
# nodes, tasks_per_node, gpus_per_task, cpus_per_task, mem_gb, partition, time_min) and
# trainer=slurm (num_nodes = nodes, devices = tasks_per_node: one process per Slurm task), so the
# two cannot disagree. See docs/distributed.md.
#   python scripts/train.py -m hydra/launcher=slurm trainer=slurm cluster.nodes=2 cluster.tasks_per_node=4 ...
defaults:
  - /schema/cluster/cluster@_here_
  - _self_
