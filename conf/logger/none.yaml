_target_: hmm2torch.training.tb.build_no_logger
