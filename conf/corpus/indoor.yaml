# Indoor corridor (experiment 1): 50 training + 40 test passes, back and forth.
_target_: hmm2torch.sim.indoor.simulate_corpus
name: indoor
n_train: 50
n_test: 40
seed: 0
noise_scale: 1.0
