# --help of hmm2-detect: this command's config groups and main keys only (conf/ also holds the
# groups of the other commands); generated lists from the installed config root.
app_name: hmm2-detect (scripts/detect.py)
header: |-
  ${hydra.help.app_name}: replay a recorded run or CSV frames through an exported detector, online.
footer: |-
  Example: hmm2-detect artefact=<dir>/detector_left.pt corpus_dir=<corpus> run=test_000
  Use --cfg job for the composed config, --hydra-help for Hydra's own options.
  Config files: ${hmm2_config_dir:}
template: |-
  ${hydra.help.header}

  == Configuration groups ==
  Compose your configuration from those groups (group=option)

  ${job_groups:detect}

  == Main keys ==
  Override anything in the config (foo.bar=value); a misspelt key is answered with the nearest valid one

  ${job_keys:detect}

  == Config ==
  $CONFIG

  ${hydra.help.footer}
