# Network emission (hybrid HMM2): a temporal 1-D convolution over a context window of
# standardised frames, then a linear head; scaled likelihoods log p(q | x) - alpha log p(q).
_target_: hmm2torch.neural.build_neural_emission
_partial_: true
network: conv
context: [2, 2]        # frames of past / future context (the convolution's window)
encoding: standard
n_bins: 16
bins: quantile
alpha: 1.0
channels: 64
kernel: 3
layers: 2
hidden: 128
dropout: 0.1
seed: 0
members: 1             # > 1: an ensemble of that many networks (mean posterior)
missing_indicators: false  # true: NaN readings given to the network as indicator channels (an approximation)
