# Padded sequences from an .npz file with arrays x (B, T, D), lengths (B,), labels (B,):
#   python scripts/train.py data=arrays data.path=/path/data.npz
defaults:
  - /schema/data/arrays@_here_
  - _self_
