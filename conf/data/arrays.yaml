# Padded sequences from an .npz file with arrays x (B, T, D), lengths (B,), labels (B,).
_target_: hmm2torch.training.data.NpzDataModule
path: ???
batch_size: 32
val_fraction: 0.0
seed: 0
