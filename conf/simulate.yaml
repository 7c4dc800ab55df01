# Write a simulated corpus to disk:  python scripts/simulate.py corpus=rover out_dir=/tmp/rover
defaults:
  - corpus: indoor
  - _self_
  - override hydra/help: simulate   # --help: this command's groups and main keys

out_dir: ${paths.output_root}/corpora/${corpus.name}
paths:
  output_root: ${oc.env:HMM2_OUTPUT_ROOT,outputs}   # every output of this command goes below it

format: csv          # csv | parquet (needs the 'corpora' extra)
overwrite: false
validate: true

hydra:
  run:
    dir: ${paths.output_root}/simulate/${now:%Y-%m-%d_%H-%M-%S}
  output_subdir: null
  job:
    name: simulate
    chdir: false
