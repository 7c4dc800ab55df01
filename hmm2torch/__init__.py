"""hmm2torch: second-order hidden Markov models (HMM2) in PyTorch."""

from .emissions import Emission, FixedEmission, GaussianMixture
from .inference import ExpectedCounts, HMM2Params, Posteriors, ViterbiResult
from .model import HMM2
from .structure import PairStructure
from .topology import Topology

__version__ = "0.1.0"

__all__ = [
    "HMM2",
    "GaussianMixture",
    "Emission",
    "FixedEmission",
    "Topology",
    "PairStructure",
    "HMM2Params",
    "Posteriors",
    "ExpectedCounts",
    "ViterbiResult",
]
