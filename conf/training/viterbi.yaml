# Viterbi (segmental k-means) training.
defaults:
  - em
algorithm: viterbi
