"""Argument checks. Every user error raises ``ValueError`` naming the argument, before any
computation is done."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

FLOAT_DTYPES = (torch.float32, torch.float64)


class NonFiniteError(FloatingPointError):
    """A log-likelihood or a re-estimated parameter became NaN or inf during training."""


def as_tensor(
    value: Any, name: str, dtype: torch.dtype | None = None, device: torch.device | str | None = None
) -> torch.Tensor:
    """Convert array-likes to a tensor, refusing non-numeric input with a clear message."""
    if isinstance(value, torch.Tensor):
        t = value
    else:
        try:
            arr = np.asarray(value)
        except Exception as exc:  # pragma: no cover - numpy raises many kinds
            raise ValueError(f"{name}: cannot be converted to an array ({exc})") from exc
        if arr.dtype == object or not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool):
            raise ValueError(f"{name}: expected numbers, got dtype {arr.dtype}")
        try:
            t = torch.as_tensor(arr)
        except (TypeError, RuntimeError):  # e.g. numpy.ulonglong, which torch cannot hold
            raise ValueError(f"{name}: numbers of dtype {arr.dtype} are not supported") from None
    if t.is_complex():
        raise ValueError(f"{name}: complex values are not supported")
    if dtype is not None or device is not None:
        t = t.to(dtype=dtype if dtype is not None else t.dtype, device=device if device is not None else t.device)
    return t


def check_finite(t: torch.Tensor, name: str) -> None:
    if t.is_floating_point() and not bool(torch.isfinite(t).all()):
        bad = (~torch.isfinite(t)).nonzero()[0].tolist()
        raise ValueError(f"{name}: contains NaN or inf (first at index {tuple(bad)})")


def check_probabilities(t: torch.Tensor, name: str, atol: float = 1e-4, row_sums: torch.Tensor | None = None) -> None:
    """Non-negative, finite, and each row (last axis) sums to 1 (or to ``row_sums``)."""
    check_finite(t, name)
    if bool((t < 0).any()):
        raise ValueError(f"{name}: probabilities must be >= 0 (min {float(t.min()):.3g})")
    sums = t.sum(-1)
    target = torch.ones_like(sums) if row_sums is None else row_sums.to(sums)
    if sums.numel() and bool(((sums - target).abs() > atol).any()):
        idx = ((sums - target).abs() > atol).nonzero()[0].tolist()
        raise ValueError(
            f"{name}: rows must sum to 1 (row {tuple(idx)} sums to {float(sums[tuple(idx)]):.6g}"
            + ("" if row_sums is None else f", expected {float(target[tuple(idx)]):.6g}")
            + ")"
        )


def check_sequences(
    x: Any, lengths: Any, n_features: int, dtype: torch.dtype, device: torch.device
) -> tuple[torch.Tensor, torch.Tensor]:
    """Validate a padded batch ``x (B, T, D)`` and its ``lengths (B,)``.

    Returns ``x`` and ``lengths`` as a long tensor on ``x``'s device.
    """
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"x: expected a torch.Tensor of shape (B, T, D), got {type(x).__name__}")
    if x.dim() != 3:
        hint = " (for one sequence use x[None])" if x.dim() == 2 else ""
        raise ValueError(f"x: expected rank 3 (B, T, D), got shape {tuple(x.shape)}{hint}")
    B, T, D = x.shape
    if B == 0 or T == 0:
        raise ValueError(f"x: empty batch or sequence, shape {tuple(x.shape)}")
    if D != n_features:
        raise ValueError(f"x: feature dimension {D} does not match the model's {n_features}")
    if x.dtype not in FLOAT_DTYPES:
        raise ValueError(f"x: expected float32 or float64, got {x.dtype}")
    if x.dtype != dtype:
        raise ValueError(
            f"x: dtype {x.dtype} does not match the model's {dtype} (convert with model.to({x.dtype}) or x.to({dtype}))"
        )
    if x.device != device:
        raise ValueError(f"x: on device {x.device}, the model is on {device}")
    if lengths is None:
        lengths_t = torch.full((B,), T, dtype=torch.long, device=x.device)
    else:
        if isinstance(lengths, torch.Tensor):
            lengths_t = lengths
        else:
            try:
                arr = np.asarray(lengths)
            except (TypeError, ValueError, OverflowError) as exc:
                raise ValueError(f"lengths: expected integers ({type(exc).__name__})") from None
            if not (np.issubdtype(arr.dtype, np.integer)) or arr.dtype == np.uint64:
                raise ValueError(f"lengths: expected integers of at most 63 bits, got dtype {arr.dtype}")
            lengths_t = torch.as_tensor(arr)
        if lengths_t.is_floating_point() or lengths_t.dtype == torch.bool or lengths_t.is_complex():
            raise ValueError(f"lengths: expected an integer tensor, got {lengths_t.dtype}")
        if lengths_t.dim() != 1 or lengths_t.shape[0] != B:
            raise ValueError(f"lengths: expected shape ({B},), got {tuple(lengths_t.shape)}")
        if lengths_t.device != x.device and lengths_t.device.type != "cpu":
            raise ValueError(f"lengths: on device {lengths_t.device}, x is on {x.device}")
        lengths_t = lengths_t.to(device=x.device, dtype=torch.long)
        if bool((lengths_t <= 0).any()):
            raise ValueError(f"lengths: every length must be >= 1, got min {int(lengths_t.min())}")
        if bool((lengths_t > T).any()):
            raise ValueError(f"lengths: a length exceeds the padded length T={T} (max {int(lengths_t.max())})")
    # fast path: one reduction (NaN/inf propagate); numpy's on the CPU (one thread: torch's
    # enters a parallel region, which a loaded machine makes cost milliseconds)
    total = x.detach().numpy().sum() if x.device.type == "cpu" else x.sum()
    if bool(np.isfinite(total) if x.device.type == "cpu" else torch.isfinite(total)):
        return x, lengths_t
    valid = torch.arange(T, device=x.device)[None, :] < lengths_t[:, None]
    finite = torch.isfinite(x).all(-1)
    if not bool(finite[valid].all()):
        b, t = (valid & ~finite).nonzero()[0].tolist()
        raise ValueError(f"x: contains NaN or inf in sequence {b} at frame {t}")
    return x, lengths_t


def check_log_densities(log_obs: torch.Tensor, x: torch.Tensor, lengths: torch.Tensor) -> None:
    """Emission log-densities ``log_obs (B, T, N)`` of the valid frames of ``x (B, T, D)`` must be
    finite or -inf, and not -inf for every state (that is an overflow of the density, e.g.
    frames in raw units far from every mean)."""
    T = log_obs.shape[1]
    valid = torch.arange(T, device=log_obs.device)[None, :] < lengths[:, None]
    bad = (torch.isnan(log_obs) | (log_obs == float("inf"))).any(-1) | (log_obs == float("-inf")).all(-1)
    bad &= valid
    if bool(bad.any()):
        b, t = bad.nonzero()[0].tolist()
        scale = float(x[b, t].abs().max())
        raise ValueError(
            f"x: the emission log-densities overflow at sequence {b}, frame {t} "
            f"(largest |x| there {scale:.3g}; every state scores "
            f"{log_obs[b, t].tolist()[:4]}...): rescale the features (for example "
            "standardise them) or use float64"
        )
