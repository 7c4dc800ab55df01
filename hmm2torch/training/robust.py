"""Robustness safeguards for EM: the data's variance floor, non-finite checks and the report of
what the emission's M-step safeguards did (occupancy thresholds, dead components and
mixture splitting themselves are ``GaussianMixture.update`` / ``split``).

All functions work on float64 tensors and never modify their inputs in place.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Sequence

import torch
from torch import Tensor

from ..io_utils import finite_real, short_repr
from ..validation import NonFiniteError

log = logging.getLogger("hmm2torch.training")


def check_finite(name: str, value: Tensor | float, iteration: int | None = None) -> None:
    t = torch.as_tensor(value)
    if not bool(torch.isfinite(t).all()):
        where = f" at EM iteration {iteration}" if iteration is not None else ""
        bad = int((~torch.isfinite(t)).sum())
        raise NonFiniteError(
            f"{name} became non-finite{where} ({bad} non-finite value(s)); stopping. "
            "Check the data for NaN/inf, raise variance_floor or min_occupancy."
        )


def global_variance(x: Tensor, lengths: Tensor) -> tuple[Tensor, Tensor]:
    """Per-dimension mean and variance of all valid frames of a padded batch (float64)."""
    frames = valid_frames(x, lengths).double()
    if frames.shape[0] == 0:
        raise ValueError("lengths: no valid frame in the data")
    mean = frames.mean(0)
    var = frames.var(0, unbiased=False) if frames.shape[0] > 1 else torch.zeros_like(mean)
    return mean, var


def valid_frames(x: Tensor, lengths: Tensor) -> Tensor:
    """(F, D) frames with t < lengths[b], sequence-major order."""
    B, T = x.shape[:2]
    mask = torch.arange(T, device=x.device)[None, :] < lengths.to(x.device)[:, None]
    return x[mask]


def variance_floor_vector(global_var: Tensor, variance_floor: float, min_variance: float = 1e-6) -> Tensor:
    """floor_d = max(variance_floor * global_var_d, min_variance) (0 switches both off).

    A constant feature (global variance 0) gets the absolute ``min_variance`` floor and a
    logged warning, so its covariance stays positive definite.
    """
    floor = variance_floor * global_var.double()
    const = global_var <= 0
    if bool(const.any()):
        log.warning(
            "constant feature(s) %s (zero global variance): absolute variance floor %.3g used",
            const.nonzero().flatten().tolist(),
            min_variance,
        )
    return torch.clamp(floor, min=min_variance)


@dataclass
class StepReport:
    """What the safeguards did in one M-step (counted and logged, never silent)."""

    floored_variances: int = 0
    skipped_states: list[int] = field(default_factory=list)
    skipped_components: int = 0
    skipped_rows: int = 0
    reseeded_components: int = 0
    removed_components: int = 0
    non_finite: int = 0

    COUNT_KEYS = (
        "floored_variances",
        "skipped_components",
        "skipped_rows",
        "reseeded_components",
        "removed_components",
        "non_finite",
    )

    @classmethod
    def from_counts(cls, counts: dict[str, float], skipped_states: list[int]) -> "StepReport":
        """From counts read back from the device (see ``training.em.m_update``)."""
        return cls(skipped_states=list(skipped_states), **{k: int(round(counts.get(k, 0))) for k in cls.COUNT_KEYS})

    def as_dict(self) -> dict[str, float]:
        return {
            "floored_variances": self.floored_variances,
            "non_updated_states": len(self.skipped_states),
            "non_updated_components": self.skipped_components,
            "non_updated_transition_rows": self.skipped_rows,
            "reseeded_components": self.reseeded_components,
            "removed_components": self.removed_components,
        }

    def log(self, iteration: int, model_name: str = "model") -> None:
        """Warnings for states and components EM could not update; the routine counts
        (floored variances, components kept below min_component_occupancy) at DEBUG, summed
        over a fit by the training loop's one summary line per model."""
        if self.skipped_states:
            log.warning(
                "%s iter %d: %d state(s) %s below min_occupancy kept their emission",
                model_name,
                iteration,
                len(self.skipped_states),
                self.skipped_states,
            )
        if self.skipped_components:
            log.debug(
                "%s iter %d: %d mixture component(s) below min_component_occupancy kept",
                model_name,
                iteration,
                self.skipped_components,
            )
        if self.reseeded_components or self.removed_components:
            log.warning(
                "%s iter %d: dead mixture components re-seeded %d, removed %d",
                model_name,
                iteration,
                self.reseeded_components,
                self.removed_components,
            )
        if self.floored_variances:
            log.debug("%s iter %d: %d variance(s) floored", model_name, iteration, self.floored_variances)


def validate_nonneg(name: str, value: float) -> float:
    if not finite_real(value) or value < 0:
        raise ValueError(f"{name}: must be a finite non-negative number, got {short_repr(value)}")
    return float(value)


def log_safeguard_summary(name: str, history: Sequence[dict]) -> None:
    """One INFO line per model and fit for what the EM safeguards did over its iterations
    (the per-iteration details are DEBUG messages of ``StepReport.log``)."""
    parts = []
    for key, what in (
        ("floored_variances", "variance(s) floored"),
        ("non_updated_components", "component(s) below min_component_occupancy"),
        ("reseeded_components", "component(s) re-seeded"),
        ("removed_components", "component(s) removed"),
    ):
        counts = [int(r.get(key, 0)) for r in history]
        hit = [c for c in counts if c]
        if hit:
            parts.append(f"{what} in {len(hit)} of {len(counts)} iterations (at most {max(hit)} per iteration)")
    if parts:
        log.info("%s: %s", name, "; ".join(parts))
