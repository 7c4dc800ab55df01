# Write a simulated corpus to disk:  python scripts/simulate.py corpus=rover out_dir=/tmp/rover
defaults:
  - corpus: indoor
  - _self_

out_dir: corpora/${corpus.name}
format: csv          # csv | parquet (needs the 'corpora' extra)
overwrite: false
validate: true

hydra:
  run:
    dir: outputs/simulate/${now:%Y-%m-%d_%H-%M-%S}
  output_subdir: null
  job:
    chdir: false
