# @package _global_
# Insertion control: a Hydra multirun over the per-entry log penalty on the indoor experiment.
#   python scripts/recognize.py -m experiment=sweep_entry_penalty
#   python scripts/recognize.py -m experiment=sweep_entry_penalty recognition.entry_penalty=0,-5,-60
#   tensorboard --logdir outputs/recognize/multirun      (HParams tab: entry_penalty vs the rates)
# The penalty is decode-time only, so with cache_dir the corpus and the trained models of the
# first job are reused by the others (key: code + corpus + features + hmm + em + grammar + seed).
defaults:
  - override /corpus: indoor
  - override /features: indoor_all
  - override /recognition: indoor
name: sweep_entry_penalty
cache_dir: outputs/recognize/cache
hmm:
  n_states: 5
em:
  n_iter: 8
  embedded_iter: 1
recognition:
  penalty_sweep: []        # one penalty per job instead of the in-run sweep
  operating_point: null    # each job decodes the test runs at its own fixed penalty (a test-set diagnostic:
                           # the experiments choose their point on the validation runs instead)
hydra:
  sweeper:
    params:
      recognition.entry_penalty: 0,-10,-20,-40
