# Connected recognition experiment:  python scripts/recognize.py experiment=indoor
# (simulate or load the corpus, train one HMM2 per feature, decode the test runs, score them,
#  print our tables beside the paper's, log to TensorBoard, save a checkpoint)
# The place models train by EM through Lightning, one Trainer per track: the callbacks group
# (callbacks=checkpoints: a checkpoint after every EM iteration under <output_dir>/checkpoints/<track>/;
# callbacks=default adds the duration figures, callbacks=early_stopping, callbacks=none,
# callbacks.checkpoint.save_top_k=1, ...) and the logger group (logger=tensorboard:
# <output_dir>/tensorboard, step = EM iteration; logger=csv, logger=none) are those of
# scripts/train.py; the job writes both under its output folder.
#   python scripts/recognize.py experiment=indoor ckpt_path=outputs/recognize/indoor/<run>   # resume
defaults:
  - corpus: indoor
  - features: indoor_all
  - recognition: indoor
  - callbacks: checkpoints
  - logger: tensorboard
  - _self_
  - experiment: null

name: recognize
corpus_path: null          # a corpus directory (read_corpus) instead of simulating cfg.corpus
seed: 0
seeds: null                # a list: run once per simulator seed (corpus.seed = seed), mean +- std tables
compare: null              # with seeds: {key: [values]} variants run on every seed's corpus
validation:
  fraction: 0.2            # share of the training runs held out to choose the operating point (0: none)
  n_runs: null             # or a number of runs (overrides fraction)
  folds: null              # k >= 2: k-fold cross-validation over the training runs instead (each fold held
                           # out once, the grids pooled), then one final training on all training runs
  fold: null               # set by the cross-validation on each fold's job (not by hand)
  seeds: null              # selection jobs (only: true) with folds: pool the folds of these seeds' training
                           # runs (each seed's test runs stay unseen)
  only: false              # true: stop after the validation grid (model-selection multiruns; no test decode)
docs:
  section: null            # write the printed tables into this generated section of docs.path
  select_section: null     # validation-only jobs: add their row to this generated table
  path: docs/recognition.md
  force: false             # write even when not run as a command (tests composing a config write nothing)
min_segment_length: 1      # train each model on its segments of at least this many frames
cache_dir: null            # e.g. outputs/recognize/cache: reuse the corpus and the trained models when
                           # only decode-time settings (entry_penalty, grammar_scale, decode.*) change
hmm:                       # one left-right HMM2 per feature (end="exit" so the exits are learned)
  n_states: 5
  n_components: 1
  covariance_type: diag
  topology: left_right
  skip: false
em:
  n_iter: 8                # Baum-Welch iterations on the segmented training corpus
  normalization: second_order   # or first_order (the HMM1 ablation)
  variance_floor: 0.01
  tol: 1.0e-4
  embedded_iter: 1         # HERest-style embedded re-estimation passes on whole runs (0: off)
recognition:
  discriminative:          # lattice-free MMI fine-tuning of the EM-trained place models on whole runs
    enabled: false         # (recognition.discriminative_lightning.DiscriminativeConfig; off: EM models as trained)
    objective: mmi         # mmi, or bmmi: denominator frames whose label differs from the reference raised by boost
    boost: 0.0
    ml_weight: 0.0         # + ml_weight * log p(x | reference)
    params: all            # all, transitions (start / transition / exit logits), emissions
    lr: 0.01
    optimizer: adam
    weight_decay: 0.0
    epochs: 5              # at most; the best epoch on the validation runs' objective is kept (0 = EM)
    batch_runs: 8          # runs per optimizer step
    patience: 2            # early stopping on the validation objective (0: off)
    variance_floor: 0.01   # share of the training frames' global variance
    seed: 0
decode:
  device: cpu              # or cuda
  beam: null               # log-score beam (null: exact Viterbi)
  batch_size: 16
output_dir: ${hydra:runtime.output_dir}
paths:
  output_root: ${oc.env:HMM2_OUTPUT_ROOT,outputs}   # every output of this command goes below it
  output_dir: ${output_dir}   # what the callbacks / logger groups' paths refer to
ckpt_path: null            # resume the place models' EM: an earlier run's output (or checkpoints/) folder, each
                           # track from its <track>/last.ckpt there; or {left: .../iter002.ckpt, ...}

hydra:
  run:
    dir: ${paths.output_root}/recognize/${name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: ${paths.output_root}/recognize/multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}
  job:
    name: recognize
    chdir: false
