# --help of scripts/train.py: only the train root's config groups (conf/ also holds the groups
# of the other entry points).
app_name: scripts/train.py
header: |-
  ${hydra.help.app_name}: train one HMM2 per class with EM (Baum-Welch / Viterbi) or gradients
  under Lightning; one epoch = one EM iteration (docs/training.md).
footer: |-
  Resume: ckpt_path=<run>/checkpoints/last.ckpt (or any iterNNN.ckpt).
  Use --hydra-help for Hydra's own options, --cfg job for the composed config.
template: |-
  ${hydra.help.header}

  == Configuration groups ==
  Compose your configuration from those groups (group=option)

  ${train_groups:}

  == Config ==
  Override anything in the config (foo.bar=value)

  $CONFIG

  ${hydra.help.footer}
