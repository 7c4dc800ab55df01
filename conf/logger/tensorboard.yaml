# TensorBoard event files under <run>/tensorboard (step = EM iteration).
defaults:
  - /schema/logger/tensorboard@_here_
  - _self_
save_dir: ${paths.output_dir}
