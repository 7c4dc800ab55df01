# Main training config (lightning-hydra-template layout).
#   python scripts/train.py                                   # default run
#   python scripts/train.py model.n_states=4 trainer.max_epochs=30
#   python scripts/train.py -m model.n_states=3,5 emission.n_components=1,2   # sweep
#   python scripts/train.py experiment=sweep                  # the same via an experiment
defaults:
  - _self_
  - data: simulated
  - model: left_right
  - emission: gmm_diag
  - training: em
  - trainer: cpu
  - logger: tensorboard
  - hydra: default
  # experiment configs override any of the above (set with `experiment=NAME`)
  - experiment: null

task_name: train
seed: 0
# resume from a Lightning checkpoint (path) ; null = fresh run
ckpt_path: null
# save the trained models' parameters (torch.save of state dicts) next to the checkpoints
save_models: true

paths:
  root_dir: ${oc.env:PROJECT_ROOT,.}
  log_dir: ${paths.root_dir}/outputs
  output_dir: ${hydra:runtime.output_dir}
