# Network emission (hybrid HMM2): an MLP over a context window of standardised frames,
# scaled likelihoods log p(q | x) - alpha log p(q). Used as `hybrid.emission` by the
# *_hybrid experiments (n_states and n_features are given by the experiment).
_target_: hmm2torch.neural.build_neural_emission
_partial_: true
network: mlp
context: [0, 0]        # frames of past / future context
ring_pool: []           # odd sizes: minima over neighbouring sensors of a circular array
encoding: standard     # or ple: piecewise-linear encoding on the bins (n_bins per feature); steps: 0/1 indicators at the inner bin edges
n_bins: 16
bins: quantile         # ple / steps bin edges: training quantiles, or tree (thresholds of a per-feature tree on the state targets)
alpha: 1.0             # prior scale (0: posteriors, 1: scaled likelihoods)
hidden: 256
layers: 2
dropout: 0.1
seed: 0
members: 1             # > 1: an ensemble of that many networks (mean posterior)
missing_indicators: false  # true: NaN readings given to the network as indicator channels (an approximation)
