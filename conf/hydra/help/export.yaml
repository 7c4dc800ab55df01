# --help of hmm2-export: this command's config groups and main keys only (conf/ also holds the
# groups of the other commands); generated lists from the installed config root.
app_name: hmm2-export (scripts/export.py)
header: |-
  ${hydra.help.app_name}: export a recogniser checkpoint to TorchScript, ONNX (onnx.window frames per
  step; needs the deploy extra) and metadata, checked against the eager model; the folder is written atomically.
footer: |-
  Example: hmm2-export checkpoint=outputs/recognize/indoor/<run>/checkpoint.pt corpus_dir=config
  onnx.window=null exports TorchScript only.
  Use --cfg job for the composed config, --hydra-help for Hydra's own options.
  Config files: ${hmm2_config_dir:}
template: |-
  ${hydra.help.header}

  == Configuration groups ==
  Compose your configuration from those groups (group=option)

  ${job_groups:export}

  == Main keys ==
  Override anything in the config (foo.bar=value); a misspelt key is answered with the nearest valid one

  ${job_keys:export}

  == Config ==
  $CONFIG

  ${hydra.help.footer}
