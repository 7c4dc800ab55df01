# Slurm sweeps through submitit (pip install hydra-submitit-launcher). Self-contained so the
# config composes even where the plugin is not installed; use with `hydra/launcher=slurm`.
# Nodes, tasks, GPUs, CPUs, memory, partition and time come from the cluster group (conf/cluster/),
# which trainer=slurm reads too; one Slurm task is one Trainer process (docs/distributed.md).
_target_: hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
timeout_min: ${cluster.time_min}
cpus_per_task: ${cluster.cpus_per_task}
gpus_per_node: null
tasks_per_node: ${cluster.tasks_per_node}
mem_gb: ${cluster.mem_gb}
nodes: ${cluster.nodes}
name: ${hydra.job.name}
stderr_to_stdout: false
partition: ${cluster.partition}
qos: null
comment: null
constraint: null
exclude: null
gres: null
cpus_per_gpu: null
gpus_per_task: ${cluster.gpus_per_task}
mem_per_gpu: null
mem_per_cpu: null
account: null
signal_delay_s: 120
max_num_timeout: 3
additional_parameters: {}
array_parallelism: 64
setup: null
