_target_: hmm2torch.training.tb.build_csv_logger
save_dir: ${paths.output_dir}
name: csv
