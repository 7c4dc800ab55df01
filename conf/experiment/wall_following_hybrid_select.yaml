# @package _global_
# Model selection for experiment=wall_following_hybrid on the training part only: the first
# 60 % of the log in time, its last 25 % held out as the "test" part (the real test part is
# never read). Every choice of the hybrid (input encoding, context, network, ensemble,
# sequence training) is made on the tables this experiment prints; see docs/hybrid.md.
#   python scripts/recognize.py -m experiment=wall_following_hybrid_select hybrid.emission.context=[0,0],[1,0]
defaults:
  - wall_following_hybrid
name: wall_following_hybrid_select
corpus:
  _target_: hmm2torch.experiments.hybrid.validation_corpus
  source: hmm2torch.experiments.recognize.wall_following_corpus
  validation_fraction: 0.25
