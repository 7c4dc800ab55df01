# Runs write below paths.output_root (outputs/ under the current directory; HMM2_OUTPUT_ROOT or
# paths.output_root=DIR to move it).
run:
  dir: ${paths.output_root}/${task_name}/runs/${now:%Y-%m-%d}_${now:%H-%M-%S}
sweep:
  dir: ${paths.output_root}/${task_name}/multiruns/${now:%Y-%m-%d}_${now:%H-%M-%S}
  subdir: ${hydra.job.num}
job:
  chdir: false
  name: train
