# Lightning Trainer (hmm2torch.training.lightning.build_trainer); max_epochs = EM iterations.
defaults:
  - /schema/trainer/lightning@_here_
  - _self_
accelerator: cpu
devices: 1
default_root_dir: ${paths.output_dir}
