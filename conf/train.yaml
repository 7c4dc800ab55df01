# Root config of scripts/train.py (Lightning + Hydra). Every key is typed: the schemas in
# hmm2torch/experiments/train.py (register_configs) carry the defaults of each group option, taken from the
# signature of what it builds; an unknown key fails naming it.
#   python scripts/train.py                                   # default run
#   python scripts/train.py model.n_states=4 trainer.max_epochs=30
#   python scripts/train.py -m model.n_states=3,5 emission.n_components=1,2   # sweep
#   python scripts/train.py train_experiment=sweep            # the same via an experiment
#   python scripts/train.py ckpt_path=outputs/train/runs/<run>/checkpoints/iter002.ckpt  # resume
#   python scripts/train.py --help                            # groups and every option
#   python scripts/train.py data=arrays data.path=d.npz missing=error   # a NaN reading: refused by sequence, frame, feature
#   python scripts/train.py data=arrays data.path=d.npz missing=marginalise   # EM integrates NaN readings out
defaults:
  - train_schema
  - _self_
  - data: simulated
  - model: left_right
  - emission: gmm_diag
  - training: em
  - trainer: cpu
  - logger: tensorboard
  - callbacks: default
  - cluster: default
  - hydra: default
  # training experiments override any of the above (train_experiment=NAME, conf/train_experiment/)
  - train_experiment: null
  - override hydra/help: train   # --help: this command's groups and main keys
