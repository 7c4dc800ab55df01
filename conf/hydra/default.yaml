# Runs write below paths.output_root (outputs/ under the current directory; HMM2_OUTPUT_ROOT or
# paths.output_root=DIR to move it). Sweeps go to <task>/multirun/<date>/<job number>_<its overrides>,
# the same folder name as every other command's sweeps (the overrides name its TensorBoard session;
# past 200 bytes the name is cut and ends in ~ and a hash of the whole: file systems allow 255).
run:
  dir: ${paths.output_root}/${task_name}/runs/${now:%Y-%m-%d}_${now:%H-%M-%S}
sweep:
  dir: ${paths.output_root}/${task_name}/multirun/${now:%Y-%m-%d}_${now:%H-%M-%S}
  subdir: ${hmm2_sweep_dirname:${hydra.job.num},${hydra.job.override_dirname}}
job:
  chdir: false
  name: train
  config:
    override_dirname:
      exclude_keys: [ckpt_path, paths.output_root, hydra/launcher]
# a sweep whose jobs run several Trainer processes is refused before it launches one, unless the
# launcher can start them (hydra/launcher=slurm with trainer=slurm; docs/distributed.md)
callbacks:
  launcher_check:
    _target_: hmm2torch.experiments.distributed.LauncherCheck
