# --help of hmm2-recognize: this command's config groups and main keys only (conf/ also holds the
# groups of the other commands); generated lists from the installed config root.
app_name: hmm2-recognize (scripts/recognize.py)
header: |-
  ${hydra.help.app_name}: a connected-recognition experiment: build or read the corpus, train one HMM2
  per place, choose the operating point on the validation runs, decode and score the test runs.
footer: |-
  Experiments: experiment=NAME (the experiment group above). Resume: ckpt_path=<run folder>: the run's own
  overrides are restored, the command line's go on top. Runs under outputs/recognize/.
  Use --cfg job for the composed config, --hydra-help for Hydra's own options.
  Config files: ${hmm2_config_dir:}
template: |-
  ${hydra.help.header}

  == Configuration groups ==
  Compose your configuration from those groups (group=option)

  ${job_groups:recognize}

  == Main keys ==
  Override anything in the config (foo.bar=value); a misspelt key is answered with the nearest valid one

  ${job_keys:recognize}

  == Config ==
  $CONFIG

  ${hydra.help.footer}
