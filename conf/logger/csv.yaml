defaults:
  - /schema/logger/csv@_here_
  - _self_
save_dir: ${paths.output_dir}
