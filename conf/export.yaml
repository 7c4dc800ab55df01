# Export a recogniser checkpoint to deployable artefacts:
#   python scripts/export.py checkpoint=outputs/recognize/indoor/<run>/checkpoint.pt out_dir=outputs/deploy/indoor corpus_dir=config
#     (a scripts/recognize.py checkpoint: one <name>_<track>.* per track, e.g. detector_left.pt / detector_right.pt)
#   python scripts/export.py checkpoint=outputs/deploy/indoor/recogniser.pt out_dir=outputs/deploy/indoor/export
#   python scripts/export.py checkpoint=... onnx.window=null          # TorchScript + metadata only
defaults:
  - _self_
  - override hydra/help: export   # --help: this command's groups and main keys

checkpoint: ???          # a hmm2torch-recogniser checkpoint (Recogniser.save) or a recognition checkpoint
out_dir: ${paths.output_root}/deploy/export
name: detector           # writes <name>.pt, <name>.onnx, <name>.json (<name>_<track>.* per track of a multi-track checkpoint)
track: null              # recognition checkpoint: export only this track (as <name>.*); null = every track
corpus_dir: null         # sensor units + frame period for the metadata: a corpus directory, or 'config' (rebuild
                         # the corpus from the recognition checkpoint's config); null = sensor names only
max_lag: 100             # streaming: frames after which an undecided frame is forced (fixed lag)
onnx:
  window: 10             # frames per ONNX window step (the ONNX model's fixed input length W; the host pads the
                         # last block, so W sets runtime calls and latency, not labels); null = no ONNX file
                         # (TorchScript only: needs neither onnx nor onnxruntime)
paths:
  output_root: ${oc.env:HMM2_OUTPUT_ROOT,outputs}   # every output of this command goes below it
check:
  enabled: true          # decode random frames with the exported module and the eager model, compare
  frames: 300
  seed: 0

hydra:
  run:
    dir: ${paths.output_root}/export/${now:%Y-%m-%d_%H-%M-%S}
  output_subdir: null
  job:
    name: export
    chdir: false
