# Outdoor rover (experiment 2): 50 training + 40 test straight runs.
_target_: hmm2torch.sim.rover.simulate_corpus
name: rover
n_train: 50
n_test: 40
seed: 0
noise_scale: 1.0
