"""Missing readings marginalised out of Gaussian-mixture densities, exactly.

A missing reading is a NaN entry of ``x``; inf is never missing (always an error naming where it
is). Policies (the ``missing`` keyword of the model's inference and training methods):
``"error"`` refuses a NaN (the default), ``"marginalise"`` integrates it out of the density:

* diagonal and spherical covariances: the missing dimensions drop out of the sum;
* full covariances: the Gaussian of the observed sub-vector, ``N(x_o; mu_o, Sigma_oo)``, with
  frames grouped by missing pattern: the observed blocks of every pattern and component are
  factorised in one batched Cholesky, the frames then whitened in chunks by their pattern's
  factor (no loop over patterns);
* mixtures: per component, then the log-sum over components;
* a frame with nothing observed contributes log-density 0 (the integral of the whole density).

EM's statistics are the exact expected complete-data statistics given the observed part and the
component: the conditional mean ``x_m = mu_m + Sigma_mo Sigma_oo^-1 (x_o - mu_o)`` in the first
moments, and in the second moments the outer product of that completed frame plus the
conditional covariance ``Sigma_mm - Sigma_mo Sigma_oo^-1 Sigma_om`` of the missing block
(diagonal / spherical: the missing entries take the mean and their variance). The M-step is the
family's usual ``update`` on these statistics.

Fully observed input never reaches this module (the callers take their usual path), so its
results stay bit-identical to the path without a missing policy.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from ..constants import LOG_2PI
from ..io_utils import short_repr
from ..validation import check_sequences

MISSING_POLICIES = ("error", "marginalise")

_CHUNK_ELEMENTS = 1 << 21  # frames are processed in chunks of at most this many temporary values


def check_policy(missing: Any, name: str = "missing") -> str:
    """The validated policy name (``"error"`` or ``"marginalise"``)."""
    if not isinstance(missing, str) or missing not in MISSING_POLICIES:
        raise ValueError(f"{name}: expected one of {MISSING_POLICIES}, got {short_repr(missing)}")
    return missing


def check_sequences_missing(
    x: Any, lengths: Any, n_features: int, dtype: torch.dtype, device: torch.device, missing: str = "error"
) -> tuple[torch.Tensor, torch.Tensor, bool]:
    """``check_sequences`` under a missing policy: returns ``(x, lengths, has_missing)``.

    ``"error"``: exactly ``check_sequences`` (a NaN or inf is refused). ``"marginalise"``: NaN
    entries of the valid frames are missing readings (``has_missing`` says whether there is one;
    padding is never read), an inf anywhere in a valid frame is refused naming its sequence,
    frame and feature."""
    check_policy(missing)
    if missing == "error" or not isinstance(x, torch.Tensor) or not x.is_floating_point():
        x, lengths_t = check_sequences(x, lengths, n_features, dtype, device)
        return x, lengths_t, False
    if x.dim() == 3 and bool(torch.isfinite(x.sum())):  # no NaN, no inf: the usual path
        x, lengths_t = check_sequences(x, lengths, n_features, dtype, device)
        return x, lengths_t, False
    nan = torch.isnan(x)
    # shapes, dtype, device and lengths checked on a finite copy; NaN and inf judged here
    _, lengths_t = check_sequences(
        torch.where(torch.isfinite(x), x, torch.zeros_like(x)), lengths, n_features, dtype, device
    )
    valid = torch.arange(x.shape[1], device=x.device)[None, :] < lengths_t[:, None]
    inf = torch.isinf(x) & valid[..., None]
    if bool(inf.any()):
        b, t, d = inf.nonzero()[0].tolist()
        raise ValueError(
            f"x: contains {float(x[b, t, d])} in sequence {b} at frame {t}, feature {d} "
            "(inf is never a missing reading; only NaN is)"
        )
    has_missing = bool((nan & valid[..., None]).any())
    return x, lengths_t, has_missing


def observed_mask(x: torch.Tensor) -> torch.Tensor:
    """(..., D) bool: True where a reading is present (not NaN)."""
    return ~torch.isnan(x)


def group_patterns(observed: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Frames grouped by missing pattern: ``observed (F, D)`` -> ``(patterns (P, D) bool,
    pattern_of_frame (F,) long)``, one row per distinct pattern."""
    patterns, inverse = torch.unique(observed, dim=0, return_inverse=True)
    return patterns, inverse


def _chunks(n_frames: int, per_frame: int):
    step = max(1, _CHUNK_ELEMENTS // max(1, per_frame))
    for s in range(0, n_frames, step):
        yield s, min(n_frames, s + step)


def _diag_variances(mixture: nn.Module, dt: torch.dtype) -> torch.Tensor:
    """(N, M, D) per-dimension variances of a diagonal or spherical mixture."""
    var = torch.exp(mixture.log_var.to(dt))
    if mixture.covariance_type == "spherical":
        var = var[..., None].expand(mixture.n_states, mixture.n_components, mixture.n_features)
    return var


def _masked_cholesky(cov: torch.Tensor, patterns: torch.Tensor) -> torch.Tensor:
    """Cholesky factors (P, K, D, D) of every component's covariance ``cov (K, D, D)`` restricted
    to each pattern's observed block, the missing rows and columns replaced by the identity:
    its determinant is that of Sigma_oo and, on residuals that are 0 at the missing entries,
    its inverse acts as Sigma_oo^-1. One batched factorisation for all patterns."""
    present = patterns.to(cov.dtype)  # (P, D)
    keep = present[:, :, None] * present[:, None, :]  # (P, D, D)
    eye = torch.eye(cov.shape[-1], dtype=cov.dtype, device=cov.device)
    masked = cov[None] * keep[:, None] + (eye * (1.0 - present)[:, None, :])[:, None]
    return torch.linalg.cholesky(masked)


def component_log_prob(mixture: nn.Module, x: torch.Tensor, observed: torch.Tensor) -> torch.Tensor:
    """Marginal component log-densities ``log c_nm + log N(x_o; mu_nm,o, Sigma_nm,oo)`` of frames
    ``x (F, D)`` with readings present where ``observed (F, D)`` -> (F, N, M), in x's dtype
    (differentiable w.r.t. the mixture's parameters and the observed readings).

    Diagonal / spherical: three GEMMs over the frames (float64, centred on the mean of the
    means). Full: fully observed frames take the family's own densities (the fused kernels),
    the others one batched Cholesky of the observed blocks of every pattern and component
    (``_masked_cholesky``), then their whitened residuals in chunks."""
    N, M, D = mixture.n_states, mixture.n_components, mixture.n_features
    K = N * M
    dt = x.dtype
    log_w = mixture.log_weights.to(dt)
    present = observed.to(torch.float64)
    x0 = torch.where(observed, x, torch.zeros_like(x)).double()
    const = -0.5 * LOG_2PI * present.sum(-1)  # (F,)
    if mixture.covariance_type != "full":
        means = mixture.means.double().reshape(K, D)
        log_var = torch.log(_diag_variances(mixture, torch.float64)).reshape(K, D)
        inv = torch.exp(-log_var)
        centre = means.detach().mean(0)
        xc = (x0 - centre) * present
        mc = means - centre
        quad = (xc * xc) @ inv.T - 2.0 * (xc @ (mc * inv).T) + present @ (mc * mc * inv).T  # (F, K)
        logdet = 0.5 * (present @ log_var.T)
        comp = -0.5 * quad - logdet + const[:, None]
        return comp.to(dt).reshape(-1, N, M) + log_w
    complete = observed.all(-1)
    incomplete = (~complete).nonzero().squeeze(1)
    out = x.new_zeros(x.shape[0], N, M)
    if bool(complete.any()):  # fully observed frames: the family's own densities (fused kernels)
        rows = complete.nonzero().squeeze(1)
        out = out.index_put((rows,), mixture.component_log_prob(x.index_select(0, rows)))
    if incomplete.numel() == 0:
        return out
    x0, present, const = x0.index_select(0, incomplete), present.index_select(0, incomplete), const[incomplete]
    patterns, pattern_of = group_patterns(observed.index_select(0, incomplete))
    cov = mixture.covariances.double().reshape(K, D, D)
    means = mixture.means.double().reshape(K, D)
    chol = _masked_cholesky(cov, patterns)  # (P, K, D, D)
    eye = torch.eye(D, dtype=torch.float64, device=x.device).expand_as(chol)
    whiten = torch.linalg.solve_triangular(chol, eye, upper=False)  # (P, K, D, D)
    logdet = torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)  # (P, K)
    outs = []
    for s, e in _chunks(x0.shape[0], K * D * D):
        resid = (x0[s:e, None, :] - means) * present[s:e, None, :]  # (f, K, D), 0 where missing
        z = (whiten.index_select(0, pattern_of[s:e]) @ resid[..., None]).squeeze(-1)
        outs.append(-0.5 * (z * z).sum(-1) - logdet.index_select(0, pattern_of[s:e]))
    comp = torch.cat(outs, 0) + const[:, None]
    return out.index_put((incomplete,), comp.to(dt).reshape(-1, N, M) + log_w)


def accumulate(
    mixture: nn.Module,
    stats: dict[str, torch.Tensor],
    frames: torch.Tensor,
    observed: torch.Tensor,
    state_weights: torch.Tensor,
    responsibilities: torch.Tensor | None = None,
) -> None:
    """Add the exact expected statistics of ``frames (F, D)`` (readings present where
    ``observed (F, D)``) with state posteriors ``state_weights (F, N)`` to a Gaussian mixture's
    ``stats`` (occupancy, sum_x, sum_xx; in place, float64). ``responsibilities (F, N, M)``: the
    components' posteriors within each state given the readings present (computed from the
    marginal densities when None; unused with one component).

    Full covariances: per pattern and component, with ``Q`` the inverse of the observed block
    embedded in D x D (zeros elsewhere), the completed frame is ``mu + Sigma Q (x - mu)_o`` (the
    readings present, and the conditional mean of the missing ones) and the second moments add
    ``Sigma - Sigma Q Sigma``, whose only nonzero block is the conditional covariance of the
    missing readings."""
    N, M, D = mixture.n_states, mixture.n_components, mixture.n_features
    K = N * M
    x0 = torch.where(observed, frames, torch.zeros_like(frames)).double()
    present = observed.double()
    w64 = state_weights.double()
    if M == 1:
        resp = w64[:, :, None]
    else:
        if responsibilities is None:
            responsibilities = torch.softmax(component_log_prob(mixture, frames, observed).double(), -1)
        resp = responsibilities.reshape(-1, N, M).double() * w64[:, :, None]
    r = resp.reshape(-1, K)  # (F, K)
    stats["occupancy"] += r.sum(0).reshape(N, M)
    means = mixture.means.detach().double().reshape(K, D)
    if mixture.covariance_type != "full":
        var = _diag_variances(mixture, torch.float64).detach().reshape(K, D)
        miss_weight = r.T @ (1.0 - present)  # (K, D): expected count of missing readings
        stats["sum_x"] += (r.T @ x0 + miss_weight * means).reshape(N, M, D)
        stats["sum_xx"] += (r.T @ (x0 * x0) + miss_weight * (means * means + var)).reshape(N, M, D)
        return
    complete = observed.all(-1)
    rows = complete.nonzero().squeeze(1)
    if rows.numel():  # fully observed frames: the usual statistics
        rc, xc = r.index_select(0, rows), x0.index_select(0, rows)
        stats["sum_x"] += (rc.T @ xc).reshape(N, M, D)
        for s, e in _chunks(xc.shape[0], K * D):
            weighted = rc[s:e].T[:, :, None] * xc[s:e][None]  # (K, f, D)
            stats["sum_xx"] += torch.matmul(weighted.transpose(1, 2), xc[s:e]).reshape(N, M, D, D)
    rows = (~complete).nonzero().squeeze(1)
    if rows.numel() == 0:
        return
    r, x0, present, observed = (t.index_select(0, rows) for t in (r, x0, present, observed))
    cov = mixture.covariances.detach().double().reshape(K, D, D)
    patterns, pattern_of = group_patterns(observed)
    pres = patterns.double()  # (P, D)
    keep = pres[:, :, None] * pres[:, None, :]
    inverse_oo = torch.cholesky_inverse(_masked_cholesky(cov, patterns)) * keep[:, None]  # (P, K, D, D)
    gain = cov[None] @ inverse_oo  # (P, K, D, D): Sigma Q
    absent = 1.0 - pres
    correction = (cov[None] - gain @ cov[None]) * (absent[:, :, None] * absent[:, None, :])[:, None]
    pattern_weight = torch.zeros(patterns.shape[0], K, dtype=torch.float64, device=r.device).index_add(0, pattern_of, r)
    stats["sum_xx"] += torch.einsum("pk,pkij->kij", pattern_weight, correction).reshape(N, M, D, D)
    for s, e in _chunks(x0.shape[0], K * D * D):
        resid = (x0[s:e, None, :] - means) * present[s:e, None, :]  # (f, K, D)
        filled = means + (gain.index_select(0, pattern_of[s:e]) @ resid[..., None]).squeeze(-1)
        completed = torch.where(observed[s:e, None, :], x0[s:e, None, :], filled)  # (f, K, D)
        weighted = r[s:e, :, None] * completed
        stats["sum_x"] += weighted.sum(0).reshape(N, M, D)
        stats["sum_xx"] += torch.matmul(weighted.permute(1, 2, 0), completed.permute(1, 0, 2)).reshape(N, M, D, D)


def observed_mean_var(x: torch.Tensor, lengths: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-dimension mean and variance (float64) over the readings present in the valid frames
    of ``x (B, T, D)``; a dimension with no reading present is refused naming it."""
    valid = torch.arange(x.shape[1], device=x.device)[None, :] < lengths.to(x.device)[:, None]
    frames = x[valid].double()
    obs = ~torch.isnan(frames)
    count = obs.sum(0)
    if bool((count == 0).any()):
        d = int((count == 0).nonzero()[0])
        raise ValueError(f"x: feature {d} has no reading in any valid frame (every one is missing)")
    filled = torch.where(obs, frames, torch.zeros_like(frames))
    mean = filled.sum(0) / count
    dev = torch.where(obs, frames - mean, torch.zeros_like(frames))
    var = (dev * dev).sum(0) / count
    return mean, var


def fill_missing(frames: torch.Tensor, labels: torch.Tensor | None = None) -> torch.Tensor:
    """Frames ``(F, D)`` with each NaN replaced by the mean of the readings present in its column
    (within its ``labels (F,)`` group when given, falling back to the column's overall mean).
    An initialisation device only: the training statistics never use it."""
    obs = ~torch.isnan(frames)
    filled0 = torch.where(obs, frames, torch.zeros_like(frames))
    count = obs.sum(0).to(frames.dtype)
    overall = filled0.sum(0) / count.clamp_min(1)
    fill = overall.expand_as(frames)
    if labels is not None:
        n = int(labels.max()) + 1 if labels.numel() else 0
        sums = torch.zeros(n, frames.shape[1], dtype=frames.dtype, device=frames.device).index_add(0, labels, filled0)
        cnt = torch.zeros(n, frames.shape[1], dtype=frames.dtype, device=frames.device).index_add(
            0, labels, obs.to(frames.dtype)
        )
        group = torch.where(cnt > 0, sums / cnt.clamp_min(1), overall.expand(n, -1))
        fill = group.index_select(0, labels)
    return torch.where(obs, frames, fill)
