_target_: hmm2torch.training.tb.build_tensorboard_logger
save_dir: ${paths.output_dir}
name: tensorboard
version: ""
