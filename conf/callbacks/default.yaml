# A checkpoint after every EM iteration (iter001.ckpt, ...; save_top_k=-1 keeps all, k > 0 the k
# best by train/loglik_per_frame) plus last.ckpt; the learned duration pmfs in TensorBoard.
defaults:
  - /schema/callbacks/callbacks@_here_
  - _self_
checkpoint:
  dirpath: ${paths.output_dir}/checkpoints
