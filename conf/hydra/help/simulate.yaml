# --help of hmm2-simulate: this command's config groups and main keys only (conf/ also holds the
# groups of the other commands); generated lists from the installed config root.
app_name: hmm2-simulate (scripts/simulate.py)
header: |-
  ${hydra.help.app_name}: write a simulated corpus (indoor corridor or planetary rover) to a folder;
  an existing folder with the same corpus is reused, another one refused unless overwrite=true.
footer: |-
  Example: hmm2-simulate corpus=rover corpus.n_train=10 out_dir=/tmp/rover
  Use --cfg job for the composed config, --hydra-help for Hydra's own options.
  Config files: ${hmm2_config_dir:}
template: |-
  ${hydra.help.header}

  == Configuration groups ==
  Compose your configuration from those groups (group=option)

  ${job_groups:simulate}

  == Main keys ==
  Override anything in the config (foo.bar=value); a misspelt key is answered with the nearest valid one

  ${job_keys:simulate}

  == Config ==
  $CONFIG

  ${hydra.help.footer}
