"""Missing readings marginalised out of Gaussian-mixture densities, exactly.

A missing reading is a NaN entry of ``x``; inf is never missing (always an error naming where it
is). Policies (the ``missing`` keyword of the model's inference and training methods):
``"error"`` refuses a NaN (the default), ``"marginalise"`` integrates it out of the density:

* diagonal and spherical covariances: the missing dimensions drop out of the sum;
* full covariances: the Gaussian of the observed sub-vector, ``N(x_o; mu_o, Sigma_oo)``, with
  frames grouped by missing pattern so that each pattern is one batched Cholesky of the observed
  block over every component;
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
from ..validation import check_sequences

MISSING_POLICIES = ("error", "marginalise")

_CHUNK_ELEMENTS = 1 << 22  # frames per pattern are processed in chunks of at most this many values


def check_policy(missing: Any, name: str = "missing") -> str:
    """The validated policy name (``"error"`` or ``"marginalise"``)."""
    if not isinstance(missing, str) or missing not in MISSING_POLICIES:
        raise ValueError(f"{name}: expected one of {MISSING_POLICIES}, got {missing!r}")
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


def group_patterns(observed: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Frames grouped by missing pattern: ``observed (F, D)`` -> a list of ``(pattern (D,) bool,
    frame indices (F_p,) long)``, one entry per distinct pattern."""
    patterns, inverse = torch.unique(observed, dim=0, return_inverse=True)
    order = torch.argsort(inverse, stable=True)
    counts = torch.bincount(inverse, minlength=patterns.shape[0]).tolist()
    groups, start = [], 0
    for p, n in enumerate(counts):
        groups.append((patterns[p], order[start : start + n]))
        start += n
    return groups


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


def component_log_prob(mixture: nn.Module, x: torch.Tensor, observed: torch.Tensor) -> torch.Tensor:
    """Marginal component log-densities ``log c_nm + log N(x_o; mu_nm,o, Sigma_nm,oo)`` of frames
    ``x (F, D)`` with readings present where ``observed (F, D)`` -> (F, N, M), in x's dtype
    (differentiable w.r.t. the mixture's parameters and the observed readings)."""
    N, M, D = mixture.n_states, mixture.n_components, mixture.n_features
    dt = x.dtype
    log_w = mixture.log_weights.to(dt)
    x0 = torch.where(observed, x, torch.zeros_like(x))
    if mixture.covariance_type != "full":
        obs = observed.to(dt)
        means = mixture.means.to(dt)
        log_var = torch.log(_diag_variances(mixture, dt))
        inv = torch.exp(-log_var)
        outs = []
        for s, e in _chunks(x.shape[0], N * M * D):
            d = x0[s:e, None, None, :] - means
            outs.append(-0.5 * (d * d * inv * obs[s:e, None, None, :]).sum(-1))
        quad = torch.cat(outs, 0) if outs else x.new_zeros(0, N, M)
        logdet = 0.5 * (obs @ log_var.reshape(N * M, D).T).reshape(-1, N, M)
        const = -0.5 * LOG_2PI * obs.sum(-1)
        return quad - logdet + const[:, None, None] + log_w
    pieces, rows = [], []
    cov = mixture.covariances.to(dt)
    means = mixture.means.to(dt)
    for pattern, idx in group_patterns(observed):
        o = pattern.nonzero().squeeze(1)
        k = int(o.numel())
        rows.append(idx)
        xp = x0.index_select(0, idx)
        if k == 0:
            pieces.append(log_w.expand(idx.numel(), N, M))
        elif k == D:
            pieces.append(mixture.component_log_prob(xp))
        else:
            s_oo = cov.index_select(-2, o).index_select(-1, o)  # (N, M, k, k)
            chol = torch.linalg.cholesky(s_oo)
            mu_o = means.index_select(-1, o)  # (N, M, k)
            logdet = torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)  # (N, M)
            xo = xp.index_select(-1, o)  # (F_p, k)
            outs = []
            for s, e in _chunks(xo.shape[0], N * M * k):
                diff = (xo[s:e].T[None, None] - mu_o[..., None]).to(dt)  # (N, M, k, f)
                z = torch.linalg.solve_triangular(chol, diff, upper=False)
                outs.append((-0.5 * (z * z).sum(-2)).permute(2, 0, 1))  # (f, N, M)
            quad = torch.cat(outs, 0)
            pieces.append(quad - logdet + (-0.5 * k * LOG_2PI) + log_w)
    order = torch.cat(rows)
    inverse = torch.empty_like(order)
    inverse[order] = torch.arange(order.numel(), device=order.device)
    return torch.cat(pieces, 0).index_select(0, inverse)


def accumulate(
    mixture: nn.Module,
    stats: dict[str, torch.Tensor],
    frames: torch.Tensor,
    observed: torch.Tensor,
    state_weights: torch.Tensor,
    component_scores: torch.Tensor | None = None,
) -> None:
    """Add the exact expected statistics of ``frames (F, D)`` (readings present where
    ``observed (F, D)``) with state posteriors ``state_weights (F, N)`` to a Gaussian mixture's
    ``stats`` (occupancy, sum_x, sum_xx; in place, float64). ``component_scores (F, N, M)``: the
    marginal component log-densities of these frames (computed when None)."""
    N, M, D = mixture.n_states, mixture.n_components, mixture.n_features
    K = N * M
    x0 = torch.where(observed, frames, torch.zeros_like(frames)).double()
    w64 = state_weights.double()
    if M == 1:
        resp = w64[:, :, None]
    else:
        if component_scores is None:
            component_scores = component_log_prob(mixture, frames, observed)
        resp = torch.softmax(component_scores.reshape(-1, N, M).double(), -1) * w64[:, :, None]
    r = resp.reshape(-1, K)  # (F, K)
    stats["occupancy"] += r.sum(0).reshape(N, M)
    means = mixture.means.detach().double().reshape(K, D)
    if mixture.covariance_type != "full":
        obs = observed.double()
        var = _diag_variances(mixture, torch.float64).detach().reshape(K, D)
        miss_weight = r.T @ (1.0 - obs)  # (K, D): expected count of missing readings
        stats["sum_x"] += (r.T @ x0 + miss_weight * means).reshape(N, M, D)
        stats["sum_xx"] += (r.T @ (x0 * x0) + miss_weight * (means * means + var)).reshape(N, M, D)
        return
    cov = mixture.covariances.detach().double().reshape(K, D, D)
    for pattern, idx in group_patterns(observed):
        o = pattern.nonzero().squeeze(1)
        m = (~pattern).nonzero().squeeze(1)
        rp = r.index_select(0, idx)  # (F_p, K)
        xp = x0.index_select(0, idx)  # (F_p, D)
        if m.numel() == 0:  # fully observed: the usual statistics
            stats["sum_x"] += (rp.T @ xp).reshape(N, M, D)
            for s, e in _chunks(xp.shape[0], K * D):
                weighted = rp[s:e].T[:, :, None] * xp[s:e][None]  # (K, f, D)
                stats["sum_xx"] += torch.matmul(weighted.transpose(1, 2), xp[s:e]).reshape(N, M, D, D)
            continue
        occ = rp.sum(0)  # (K,)
        correction = torch.zeros(K, D, D, dtype=torch.float64, device=frames.device)
        if o.numel() == 0:  # nothing observed: the completed frame is the mean, covariance all of Sigma
            stats["sum_x"] += (occ[:, None] * means).reshape(N, M, D)
            second = means[:, :, None] * means[:, None, :] + cov
            stats["sum_xx"] += (occ[:, None, None] * second).reshape(N, M, D, D)
            continue
        s_oo = cov.index_select(1, o).index_select(2, o)  # (K, k, k)
        s_om = cov.index_select(1, o).index_select(2, m)  # (K, k, m)
        chol = torch.linalg.cholesky(s_oo)
        gain = torch.cholesky_solve(s_om, chol).transpose(1, 2)  # (K, m, k) = Sigma_mo Sigma_oo^-1
        cond_cov = cov.index_select(1, m).index_select(2, m) - gain @ s_om  # (K, m, m)
        correction[:, m[:, None], m[None, :]] = cond_cov
        mu_o, mu_m = means.index_select(1, o), means.index_select(1, m)
        stats["sum_xx"] += (occ[:, None, None] * correction).reshape(N, M, D, D)
        xo = xp.index_select(1, o)
        for s, e in _chunks(xp.shape[0], K * D):
            diff = xo[s:e][None] - mu_o[:, None, :]  # (K, f, k)
            completed = xp[s:e][None].expand(K, -1, -1).clone()  # (K, f, D)
            completed[:, :, m] = mu_m[:, None, :] + diff @ gain.transpose(1, 2)
            weights = rp[s:e].T  # (K, f)
            weighted = weights[:, :, None] * completed
            stats["sum_x"] += weighted.sum(1).reshape(N, M, D)
            stats["sum_xx"] += torch.matmul(weighted.transpose(1, 2), completed).reshape(N, M, D, D)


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
