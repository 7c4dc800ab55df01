# Connected recognition experiment:  python scripts/recognize.py experiment=indoor
# (simulate or load the corpus, train one HMM2 per feature, choose the operating point on the
#  validation runs, decode the test runs, score them, print our tables beside the paper's, log to
#  TensorBoard, save a checkpoint; everything below the run folder)
# The keys and their defaults are the dataclasses of hmm2torch/experiments/config.py
# (RecognizeConfig, stored as recognize_schema): an unknown key or a wrong type is refused by name.
# The place models train by EM through Lightning, one Trainer per track: the callbacks group
# (callbacks=checkpoints: a checkpoint after every EM iteration under <output_dir>/checkpoints/<track>/;
# callbacks=default adds the duration figures, callbacks=early_stopping, callbacks=none,
# callbacks.checkpoint.save_top_k=1, ...) and the logger group (logger=tensorboard:
# <output_dir>/tensorboard, step = EM iteration; logger=csv, logger=none) are those of
# scripts/train.py; the job writes both under its output folder.
#   python scripts/recognize.py experiment=indoor ckpt_path=outputs/recognize/indoor/<run>   # resume
#   hmm2-report outputs/recognize/indoor/<run>     # its tables into the docs section docs.section
# missing=error (default) | marginalise: a missing sensor reading is refused naming file / run, row and
# column before any training, or kept as NaN and counted (summary.json "missing") and integrated out by
# the place-model EM, the embedded passes and the decoding; inf is always refused.
# Experiment baselines only (docs/robust_and_semisupervised.md): missing=drop_frames (every frame with a
# missing reading of a sensor the track reads dropped) | impute_mean (the training runs' sensor means).
defaults:
  - recognize_schema
  - corpus: indoor
  - features: indoor_all
  - recognition: indoor
  - callbacks: checkpoints
  - logger: tensorboard
  - cluster: default
  - _self_
  - experiment: null
  # where the Trainers run: trainer=ddp (processes on this machine), trainer=slurm (docs/distributed.md)
  - trainer: null
  - override hydra/help: recognize   # --help: this command's groups and main keys

hydra:
  run:
    dir: ${paths.output_root}/recognize/${name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: ${paths.output_root}/recognize/multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hmm2_sweep_dirname:${hydra.job.num},${hydra.job.override_dirname}}
  job:
    name: recognize
    chdir: false
  callbacks:
    launcher_check:  # a sweep of multi-process jobs under a launcher that cannot start them: refused
      _target_: hmm2torch.experiments.distributed.LauncherCheck
