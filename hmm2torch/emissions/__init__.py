"""Emission models: per-state observation densities behind one interface.

``base`` holds the interface and its statistics contract (:class:`Emission`,
:class:`EmissionScores`, :class:`FixedEmission`); ``gaussian`` the Gaussian mixture;
``gaussian_densities`` its component log-densities (fused CPU kernels, torch); ``gaussian_ops``
its parameter operations on plain tensors; ``kmeans`` the clustering its initialisation (and
the state assignment of EM's k-means init) uses; ``robust`` the heavy-tailed Student-t
mixture (:class:`StudentTMixture`); ``views`` the views of a shared emission
(:class:`IndexedEmission`, :class:`EmissionView`).
"""

from .base import Emission, EmissionScores, FixedEmission
from .gaussian import GaussianMixture
from .gaussian_ops import (
    COVARIANCE_TYPES,
    DEAD_COMPONENTS,
    floor_covariances,
    gmm_from_frames,
    split_components,
    std_of,
)
from .kmeans import kmeans
from .robust import StudentTMixture
from .views import EmissionView, IndexedEmission

__all__ = [
    "COVARIANCE_TYPES",
    "DEAD_COMPONENTS",
    "Emission",
    "EmissionScores",
    "EmissionView",
    "FixedEmission",
    "GaussianMixture",
    "IndexedEmission",
    "StudentTMixture",
    "floor_covariances",
    "gmm_from_frames",
    "kmeans",
    "split_components",
    "std_of",
]
