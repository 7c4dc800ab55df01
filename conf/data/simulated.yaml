# Sequences sampled from known HMM2s (one per class); the default until corpora land.
_target_: hmm2torch.training.data.SimulatedDataModule
n_classes: 2
n_states: 3
dim: 2
n_components: 1
topology: left_right
n_train: 40
n_val: 10
min_length: 20
max_length: 40
separation: 3.0
batch_size: 16
seed: 1234
