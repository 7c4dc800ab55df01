# Replay a recorded run (or CSV frames on stdin) through an exported artefact:
#   python scripts/detect.py artefact=outputs/deploy/indoor/detector_left.pt corpus_dir=outputs/deploy/corpora/indoor run=test_000
#   python scripts/detect.py artefact=outputs/deploy/indoor/detector_left.json runtime=onnx csv=/path/run.csv
#   cat frames.csv | python scripts/detect.py artefact=outputs/deploy/indoor/detector_left.pt
defaults:
  - _self_
  - override hydra/help: detect   # --help: this command's groups and main keys

artefact: ???            # <name>.pt (TorchScript) or <name>.json (metadata; needed for runtime=onnx)
runtime: torchscript     # torchscript | onnx
corpus_dir: null         # a corpus directory (scripts/simulate.py) ...
run: null                # ... and the run id to replay
csv: null                # or a CSV file whose columns include the artefact's sensor names; '-' = stdin
max_lag: null            # override the exported max_lag
threads: 1               # torch / onnxruntime intra-op threads (null: library default; on the 2-core VM the
                         # default 2 threads made a TorchScript push ~7.6 ms instead of ~75 us)
realtime: false          # sleep one frame period between frames (a live replay)
show_background: true    # also print the background label's segments
background: null         # e.g. corridor / level_ground
missing: error           # a missing reading (empty, ?, NaN): error (refused with line and column) | marginalise
                         # (dropped from the density; needs an artefact exported from a recogniser with missing: marginalise)

paths:
  output_root: ${oc.env:HMM2_OUTPUT_ROOT,outputs}   # every output of this command goes below it

hydra:
  run:
    dir: ${paths.output_root}/detect/${now:%Y-%m-%d_%H-%M-%S}
  output_subdir: null
  job:
    name: detect
    chdir: false
