"""hmm2torch: second-order hidden Markov models (HMM2) in PyTorch."""

__version__ = "0.1.0"
