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
# a sweep whose jobs run several Trainer processes is refused before it launches one, unless the
# launcher can start them (hydra/launcher=slurm with trainer=slurm; docs/distributed.md)
callbacks:
  launcher_check:
    _target_: hmm2torch.experiments.distributed.LauncherCheck
