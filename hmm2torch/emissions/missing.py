"""Missing readings marginalised out of Gaussian-mixture densities, exactly.

A missing reading is a NaN entry of ``x``; inf is never missing (always an error naming where it
is). Policies (the ``missing`` keyword of the model's inference and training methods):
``"error"`` refuses a NaN (the default), ``"marginalise"`` integrates it out of the density:

* diagonal and spherical covariances: the missing dimensions drop out of the sum;
* full covariances: the Gaussian of the observed sub-vector, ``N(x_o; mu_o, Sigma_oo)``, through
  the precision ``Lambda = Sigma^-1`` of each component and the small block ``Lambda_mm`` of the
  missing readings (Schur complement): with ``r`` the residual ``x - mu`` set to 0 at the missing
  entries and ``b = (Lambda r)_m``, ``r_o' Sigma_oo^-1 r_o = r' Lambda r - b' Lambda_mm^-1 b`` and
  ``|Sigma_oo| = |Sigma| |Lambda_mm|``. Frames are grouped by their count m of missing
  readings and by missing pattern: one batched Cholesky of the m x m blocks of every pattern
  and component per count, the frames then taken in chunks (``Lambda r`` one batched product
  per component; no loop over patterns);
* mixtures: per component, then the log-sum over components;
* a frame with nothing observed contributes log-density 0 (the integral of the whole density).

EM's statistics are the exact expected complete-data statistics given the observed part and the
component: the conditional mean ``x_m = mu_m + Sigma_mo Sigma_oo^-1 (x_o - mu_o)`` in the first
moments, and in the second moments the outer product of that completed frame plus the
conditional covariance ``Sigma_mm - Sigma_mo Sigma_oo^-1 Sigma_om`` of the missing block
(diagonal / spherical: the missing entries take the mean and their variance); with full
covariances the same through the precision: ``x_m = mu_m - Lambda_mm^-1 b`` and the conditional
covariance ``Lambda_mm^-1``. The M-step is the family's usual ``update`` on these statistics.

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


class _MissingBlocks:
    """The frames of one count m (1 <= m < D) of missing readings, grouped by pattern, and
    every pattern's and component's block of the precision at its missing readings.

    ``rows (F_m,)``: the frames' rows in the caller's frames; ``missing (P, m)``: each pattern's
    missing dimensions (ascending); ``pattern_of (F_m,)``; ``whiten (P, K, m, m)``: the inverse of
    the lower Cholesky factor C of ``Lambda_mm`` (so ``Lambda_mm^-1 = whiten' whiten``);
    ``half_logdet (P, K)``: ``log |C| = 0.5 log |Lambda_mm|``."""

    def __init__(self, rows: torch.Tensor, observed: torch.Tensor, precision: torch.Tensor) -> None:
        patterns, self.pattern_of = group_patterns(observed)
        P, D = patterns.shape
        m = D - int(patterns[0].sum())
        self.rows, self.m = rows, m
        self.missing = (~patterns).nonzero()[:, 1].reshape(P, m)
        block = precision[:, self.missing[:, :, None], self.missing[:, None, :]].transpose(0, 1)  # (P, K, m, m)
        chol = torch.linalg.cholesky(block)
        eye = torch.eye(m, dtype=block.dtype, device=block.device).expand_as(chol)
        self.whiten = torch.linalg.solve_triangular(chol, eye, upper=False)
        self.half_logdet = torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)

    def missing_of(self, s: int, e: int, n_components: int) -> torch.Tensor:
        """(f, K, m) long: the missing dimensions of frames ``s:e`` of the group."""
        return self.missing.index_select(0, self.pattern_of[s:e])[:, None, :].expand(-1, n_components, -1)


def _missing_groups(observed: torch.Tensor, precision: torch.Tensor):
    """The frames of ``observed (F, D)`` with some but not all readings missing, one
    :class:`_MissingBlocks` per count of missing readings."""
    n_missing = (~observed).sum(-1)
    for m in torch.unique(n_missing).tolist():
        if m == 0 or m == observed.shape[-1]:
            continue
        rows = (n_missing == m).nonzero().squeeze(1)
        yield _MissingBlocks(rows, observed.index_select(0, rows), precision)


def _precision(cov: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``cov (K, D, D)`` -> (precision (K, D, D), half log-determinant of cov (K,))."""
    chol = torch.linalg.cholesky(cov)
    return torch.cholesky_inverse(chol), torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)


def _residual_terms(
    x0: torch.Tensor,
    present: torch.Tensor,
    means: torch.Tensor,
    precision: torch.Tensor,
    group: _MissingBlocks,
    s: int,
    e: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Frames ``s:e`` of a group: the residuals ``r (f, K, D)`` (0 at the missing readings),
    ``r' Lambda r (f, K)`` and ``z = whiten b (f, K, m)`` with ``b = (Lambda r)_m``."""
    rows = group.rows[s:e]
    resid = (x0.index_select(0, rows)[:, None, :] - means) * present.index_select(0, rows)[:, None, :]
    u = torch.einsum("fkd,kde->fke", resid, precision)  # the precision is symmetric
    b = torch.gather(u, 2, group.missing_of(s, e, means.shape[0]))
    z = (group.whiten.index_select(0, group.pattern_of[s:e]) @ b[..., None]).squeeze(-1)
    return resid, (resid * u).sum(-1), z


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
    precision, half_logdet = _precision(mixture.covariances.double().reshape(K, D, D))
    means = mixture.means.double().reshape(K, D)
    comp = x0.new_zeros(x0.shape[0], K)  # nothing observed: 0
    for group in _missing_groups(observed.index_select(0, incomplete), precision):
        for s, e in _chunks(group.rows.numel(), K * (2 * D + group.m * (group.m + 1))):
            _, quad, z = _residual_terms(x0, present, means, precision, group, s, e)
            logdet = half_logdet + group.half_logdet.index_select(0, group.pattern_of[s:e])  # 0.5 log |Sigma_oo|
            rows = group.rows[s:e]
            comp = comp.index_put(
                (rows,), -0.5 * (quad - (z * z).sum(-1)) - logdet + const.index_select(0, rows)[:, None]
            )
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

    Full covariances: per pattern and component, with ``Lambda`` the precision, ``r`` the
    residual ``x - mu`` set to 0 at the missing readings and ``b = (Lambda r)_m``, the completed
    frame is the readings present and the conditional mean ``mu_m - Lambda_mm^-1 b`` of the
    missing ones, and the second moments add the conditional covariance ``Lambda_mm^-1`` of the
    missing block at its rows and columns (a frame with nothing observed: the component's mean
    and covariance)."""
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
    precision, _ = _precision(cov)
    nothing = (~observed.any(-1)).nonzero().squeeze(1)
    if nothing.numel():  # nothing observed: the component's mean and covariance
        rn = r.index_select(0, nothing).sum(0)  # (K,)
        stats["sum_x"] += (rn[:, None] * means).reshape(N, M, D)
        stats["sum_xx"] += (rn[:, None, None] * (cov + means[:, :, None] * means[:, None, :])).reshape(N, M, D, D)
    sum_x = torch.zeros(K, D, dtype=torch.float64, device=r.device)
    sum_xx = torch.zeros(K, D, D, dtype=torch.float64, device=r.device)
    for group in _missing_groups(observed, precision):
        # the conditional covariance Lambda_mm^-1 of each pattern's missing block, weighted by
        # the pattern's frames, added at its rows and columns
        conditional = group.whiten.transpose(-1, -2) @ group.whiten  # (P, K, m, m)
        rg = r.index_select(0, group.rows)
        pattern_weight = torch.zeros(conditional.shape[0], K, dtype=torch.float64, device=r.device)
        pattern_weight = pattern_weight.index_add(0, group.pattern_of, rg)
        weighted = (pattern_weight[:, :, None, None] * conditional).transpose(0, 1)  # (K, P, m, m)
        cells = (group.missing[:, :, None] * D + group.missing[:, None, :]).reshape(-1)  # (P m m,)
        sum_xx += (
            torch.zeros(K, D * D, dtype=torch.float64, device=r.device)
            .index_add(1, cells, weighted.reshape(K, -1))
            .reshape(K, D, D)
        )
        for s, e in _chunks(group.rows.numel(), K * (3 * D + group.m * (group.m + 1))):
            _, _, z = _residual_terms(x0, present, means, precision, group, s, e)
            shift = -(group.whiten.index_select(0, group.pattern_of[s:e]).transpose(-1, -2) @ z[..., None]).squeeze(-1)
            completed = torch.where(
                observed.index_select(0, group.rows[s:e])[:, None, :],
                x0.index_select(0, group.rows[s:e])[:, None, :],
                means,
            )
            completed = completed.scatter_add(2, group.missing_of(s, e, K), shift)  # (f, K, D)
            w = rg[s:e]
            weighted_frames = w[:, :, None] * completed
            sum_x += weighted_frames.sum(0)
            sum_xx += torch.matmul(weighted_frames.permute(1, 2, 0), completed.permute(1, 0, 2))
    stats["sum_x"] += sum_x.reshape(N, M, D)
    stats["sum_xx"] += sum_xx.reshape(N, M, D, D)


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
