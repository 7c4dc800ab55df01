_target_: hmm2torch.training.lightning.build_trainer
max_epochs: 20                 # = EM iterations
accelerator: cpu
devices: 1
strategy: auto
num_nodes: 1
default_root_dir: ${paths.output_dir}
enable_progress_bar: true
log_every_n_steps: 1
deterministic: false
checkpoint_dir: ${paths.output_dir}/checkpoints
every_n_epochs: 1
