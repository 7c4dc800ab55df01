"""The emission interface: per-state observation densities and their EM statistics contract.

``Emission`` is everything training needs of an observation model:

* densities: ``log_prob(x (..., D)) -> (..., N)``; ``score(x)`` gives the same log-densities
  with the family's per-state detail (:class:`EmissionScores`) that its ``accumulate`` reuses,
  so the E-step evaluates the densities once; ``score_missing(x)`` scores frames whose NaN
  entries are missing readings, marginalised out (families that can; the scores carry the
  mask, so ``accumulate`` adds the expected statistics of the missing part);
* EM statistics, accumulate-then-update: ``stats = init_stats()``, then
  ``accumulate(stats, frames, state_weights, scores)`` per batch (in place), then
  ``update(stats, **options)``. What ``update`` receives is exactly the dict ``init_stats``
  made and ``accumulate`` added to (summed across processes by the caller); nothing else
  passes from the E-step to the M-step, and the emission keeps no state between them;
* initialisation from frames with a state assignment (``initialize``) and optional growth
  (``split``).

Training code touches an emission only through these methods, so any family trains through the
same EM code. Statistics are float64 on the emission's device whatever the model's dtype. A
family's M-step and initialisation options (variance floors, occupancy thresholds, ...) are
keyword arguments of its own ``update`` / ``initialize``, which the training loop passes by name
(``training.em.m_update``); families without such options take and ignore them (``**options``).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import torch
from torch import nn


class EmissionScores(NamedTuple):
    """One scoring of frames ``x (..., D)``: ``log_prob (..., N)`` the state log-densities and
    ``within_state`` the family's per-state detail that its ``accumulate`` reuses for the same
    frames (a Gaussian mixture: the component responsibilities (..., N, M)), or None."""

    log_prob: torch.Tensor
    within_state: torch.Tensor | None = None
    # (..., D) bool, True where a reading is present, for frames scored with their missing
    # readings marginalised (``Emission.score_missing``); None otherwise
    observed: torch.Tensor | None = None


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

    def score(self, x: torch.Tensor) -> EmissionScores:
        """x (..., D) -> the log-densities (..., N) and the detail ``accumulate`` reuses (none
        by default)."""
        return EmissionScores(self.log_prob(x))

    def score_missing(self, x: torch.Tensor) -> EmissionScores:
        """x (..., D) with NaN at the missing readings -> the log-densities (..., N) with those
        readings marginalised out (a frame with none present scores 0), the detail
        ``accumulate`` reuses and the ``observed`` mask, which ``accumulate`` then honours.
        Families that cannot marginalise raise a ``ValueError``."""
        raise ValueError(
            f"missing: {type(self).__name__} cannot marginalise missing readings (NaN); "
            "use missing='error' and complete the data"
        )

    def init_stats(self) -> dict[str, torch.Tensor]:
        """Zero sufficient statistics (float64, on the emission's device)."""
        raise NotImplementedError

    def accumulate(
        self,
        stats: dict[str, torch.Tensor],
        frames: torch.Tensor,
        state_weights: torch.Tensor,
        scores: EmissionScores | None = None,
    ) -> None:
        """Add the statistics of ``frames (F, D)`` with state posteriors ``state_weights (F, N)``
        to ``stats`` in place (any latent structure inside a state is the emission's own).
        ``scores``: what ``score`` gave for these frames (any leading shape of ``F`` frames),
        None: computed here when needed."""
        raise NotImplementedError

    def update(self, stats: dict[str, torch.Tensor], **options: Any) -> dict[str, torch.Tensor]:
        """M-step from the statistics ``accumulate`` added up (in place); ``options``: the
        family's own M-step options (see its ``update``). Returns a report of tensors."""
        raise NotImplementedError

    def initialize(
        self,
        frames: torch.Tensor,
        states: torch.Tensor,
        *,
        generator: torch.Generator | None = None,
        **options: Any,
    ) -> None:
        """Set the parameters from ``frames (F, D)`` assigned to ``states (F,)`` (long);
        ``options``: the family's own (see its ``initialize``)."""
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

    def accumulate(
        self,
        stats: dict[str, torch.Tensor],
        frames: torch.Tensor,
        state_weights: torch.Tensor,
        scores: EmissionScores | None = None,
    ) -> None:
        """Nothing to accumulate."""

    def update(self, stats: dict[str, torch.Tensor], **options: Any) -> dict[str, torch.Tensor]:
        return {}

    def initialize(
        self,
        frames: torch.Tensor,
        states: torch.Tensor,
        *,
        generator: torch.Generator | None = None,
        **options: Any,
    ) -> None:
        """Nothing to initialise (set up by its own training)."""
