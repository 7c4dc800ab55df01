# Export a recogniser checkpoint to deployable artefacts (issue 6):
#   python scripts/export.py checkpoint=outputs/deploy/indoor/recogniser.pt out_dir=outputs/deploy/indoor/export
#   python scripts/export.py checkpoint=... onnx.window=null          # TorchScript + metadata only
checkpoint: ???          # a hmm2torch-recogniser checkpoint (Recogniser.save) or a recognition checkpoint
out_dir: outputs/deploy/export
name: detector           # writes <name>.pt, <name>.onnx, <name>.json
max_lag: 100             # streaming: frames after which an undecided frame is forced (fixed lag)
onnx:
  window: 10             # frames per ONNX window step; null = no ONNX file
check:
  enabled: true          # decode random frames with the exported module and the eager model, compare
  frames: 300
  seed: 0

hydra:
  run:
    dir: outputs/export/${now:%Y-%m-%d_%H-%M-%S}
  output_subdir: null
  job:
    chdir: false
