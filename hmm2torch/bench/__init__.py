"""Benchmark helpers (random HMM2 models, pair expansion, peer runners).

Used by ``scripts/bench_inference.py``; the peers (hmmlearn, pomegranate,
dynamax/jax) come from the ``bench`` extra and are imported lazily.
"""

from .models import BenchModel, random_hmm2, reachable_pairs, sample, topology_masks
from .peers import PairExpansion, expand_model, expand_pairs

__all__ = [
    "BenchModel",
    "PairExpansion",
    "expand_model",
    "expand_pairs",
    "random_hmm2",
    "reachable_pairs",
    "sample",
    "topology_masks",
]
