"""Emission models: per-state observation densities behind one interface.

``Emission`` is everything training needs of an observation model: densities
(``log_prob``), EM statistics in the accumulate-then-update style (``init_stats``,
``accumulate(stats, frames, state_weights)``, ``update(stats, ...)``), initialisation from
frames with a state assignment (``initialize``) and optional growth (``split``). Training code
touches an emission only through these methods, so any family trains through the same EM code.
Statistics are float64 on the emission's device whatever the model's dtype."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn


class Emission(nn.Module):
    """Interface of a per-state emission density (``N`` states, ``D`` features).

    ``update`` returns a report of tensors (counts, masks) so that an M-step on a GPU needs no
    host synchronisation; keys a family does not use may be left out. Families that EM does not
    re-estimate (e.g. a network trained by gradient) return ``{}`` from ``init_stats`` and
    ``update`` and ignore ``accumulate``.
    """

    n_states: int
    n_features: int

    def log_prob(self, x: torch.Tensor) -> torch.Tensor:
        """x (..., D) -> (..., N) log b_n(x)."""
        raise NotImplementedError

    def init_stats(self) -> dict[str, torch.Tensor]:
        """Zero sufficient statistics (float64, on the emission's device)."""
        raise NotImplementedError

    def accumulate(self, stats: dict[str, torch.Tensor], frames: torch.Tensor, state_weights: torch.Tensor) -> None:
        """Add the statistics of ``frames (F, D)`` with state posteriors ``state_weights (F, N)``
        to ``stats`` in place (any latent structure inside a state is the emission's own)."""
        raise NotImplementedError

    def update(
        self,
        stats: dict[str, torch.Tensor],
        *,
        variance_floor: float | torch.Tensor | None = None,
        min_occupancy: float = 0.0,
        min_component_occupancy: float = 0.0,
        dead_components: str = "reseed",
        perturb: float = 0.2,
    ) -> dict[str, torch.Tensor]:
        """M-step from accumulated statistics (in place); returns a report of tensors."""
        raise NotImplementedError

    def initialize(
        self,
        frames: torch.Tensor,
        states: torch.Tensor,
        *,
        variance_floor: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        """Set the parameters from ``frames (F, D)`` assigned to ``states (F,)`` (long)."""
        raise NotImplementedError

    def split(self, n_components: int, perturb: float = 0.2) -> "Emission":
        """A grown copy with ``n_components`` per state (mixture splitting); families without
        components raise ``NotImplementedError``."""
        raise NotImplementedError(f"{type(self).__name__} has no components to split")

    def sample(self, states: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """One frame per entry of ``states (...)`` -> (..., D)."""
        raise NotImplementedError


class FixedEmission(Emission):
    """Base of the families EM does not re-estimate (a network trained by gradient, a frozen
    classifier, views of a shared one): no statistics, no M-step, nothing to initialise, so EM
    with such an emission re-estimates the transitions and exits only."""

    def init_stats(self) -> dict[str, torch.Tensor]:
        return {}

    def accumulate(self, stats: dict[str, torch.Tensor], frames: torch.Tensor, state_weights: torch.Tensor) -> None:
        """Nothing to accumulate."""

    def update(self, stats: dict[str, torch.Tensor], **options: Any) -> dict[str, torch.Tensor]:
        return {}

    def initialize(
        self,
        frames: torch.Tensor,
        states: torch.Tensor,
        *,
        variance_floor: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        """Nothing to initialise (set up by its own training)."""
