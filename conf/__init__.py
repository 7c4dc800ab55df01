"""The Hydra config root of the commands (a package so that ``pkg://hmm2torch.conf`` resolves)."""
