# --help of hmm2-train: this command's config groups and main keys only (conf/ also holds the
# groups of the other commands); generated lists from the installed config root.
app_name: hmm2-train (scripts/train.py)
header: |-
  ${hydra.help.app_name}: train one HMM2 per class with EM (Baum-Welch / Viterbi) or gradients
  under Lightning; one epoch = one EM iteration.
footer: |-
  Resume: ckpt_path=<run folder> (its checkpoints/last.ckpt) or ckpt_path=<run>/checkpoints/iterNNN.ckpt:
  the run's own overrides are restored, the command line's go on top.
  Sweeps: -m model.n_states=3,5 (hydra/launcher=local: in parallel); runs under outputs/train/.
  Use --cfg job for the composed config, --hydra-help for Hydra's own options.
  Config files: ${hmm2_config_dir:}
template: |-
  ${hydra.help.header}

  == Configuration groups ==
  Compose your configuration from those groups (group=option)

  ${job_groups:train}

  == Main keys ==
  Override anything in the config (foo.bar=value); a misspelt key is answered with the nearest valid one

  ${job_keys:train}

  == Config ==
  $CONFIG

  ${hydra.help.footer}
