"""Operations on Gaussian-mixture parameters as plain tensors: variance floors, dead-component
reseeding, HTK-style mixture growth, a mixture from frames by k-means (no module state)."""

from __future__ import annotations

import torch

from .kmeans import kmeans

COVARIANCE_TYPES = ("full", "diag", "spherical")
DEAD_COMPONENTS = ("reseed", "remove", "keep")


def floor_covariances(
    cov: torch.Tensor, floor: torch.Tensor, covariance_type: str, per_state: bool = False
) -> tuple[torch.Tensor, torch.Tensor]:
    """Apply a per-dimension variance floor ``floor``, (D,) for every state or (N, D) one per
    state, to covariances (N, M, ...); return (floored covariances, number of floored values:
    a 0-d tensor, or (N,) per state with ``per_state``). No host synchronisation.

    full: eigenvalues of the floor-whitened covariance D^-1/2 S D^-1/2 are clamped at 1, the
    maximiser of the Gaussian auxiliary function under S >= D, so EM stays monotone.
    diag: elementwise max. spherical: the single variance is floored at the mean floor.
    """
    floor = floor.to(cov)
    per_state_floor = floor.dim() == 2

    def count(mask: torch.Tensor) -> torch.Tensor:
        return mask.reshape(mask.shape[0], -1).sum(1) if per_state else mask.sum()

    if covariance_type == "full":
        s = floor.clamp_min(1e-300).sqrt()
        s = s[:, None, :] if per_state_floor else s  # (N, 1, D) or (D,)
        scale = s[..., :, None] * s[..., None, :]
        w = cov / scale
        w = 0.5 * (w + w.transpose(-1, -2))
        evals, evecs = torch.linalg.eigh(w)
        need = (evals < 1.0).any(-1)
        w = (evecs * evals.clamp_min(1.0)[..., None, :]) @ evecs.transpose(-1, -2)
        out = w * scale
        # un-floored matrices stay bit-identical
        return (torch.where(need[..., None, None], 0.5 * (out + out.transpose(-1, -2)), cov), count(evals < 1.0))
    if covariance_type == "diag":
        f = floor[:, None, :] if per_state_floor else floor
        return torch.maximum(cov, f.expand_as(cov)), count(cov < f)
    if covariance_type == "spherical":
        f = floor.mean(-1)
        f = f[:, None] if per_state_floor else f
        return torch.maximum(cov, f.expand_as(cov)), count(cov < f)
    raise ValueError(f"covariance_type: unknown {covariance_type!r}")


def _reseed(
    w: torch.Tensor, mu: torch.Tensor, cov: torch.Tensor, dead: torch.Tensor, covariance_type: str, perturb: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Replace each dead component (``dead (N, M)``) by a split of the heaviest live component
    of its state, component by component (vectorised over states, no host synchronisation).
    Returns the new weights, means, covariances and the number reseeded per state (N,)."""
    N, M, D = mu.shape
    w, mu, cov = w.clone(), mu.clone(), cov.clone()
    rows = torch.arange(N, device=w.device)
    count = dead.new_zeros(N, dtype=torch.long)
    for m in range(M):
        j = torch.where(dead, torch.full_like(w, -1.0), w).argmax(1)  # (N,)
        do = dead[:, m] & (w[rows, j] > 0)
        sd = std_of(cov[rows, j], covariance_type, D)  # (N, D)
        m0 = mu[rows, j]
        mu_j, mu_m = m0 - perturb * sd, m0 + perturb * sd
        half = w[rows, j] / 2
        mu[rows, j] = torch.where(do[:, None], mu_j, mu[rows, j])
        mu[:, m] = torch.where(do[:, None], mu_m, mu[:, m])
        shape = (N,) + (1,) * (cov.dim() - 2)
        cov[:, m] = torch.where(do.reshape(shape), cov[rows, j], cov[:, m])
        w[rows, j] = torch.where(do, half, w[rows, j])
        w[:, m] = torch.where(do, half, w[:, m])
        count = count + do.long()
    return w, mu, cov, count


def split_components(
    weights: torch.Tensor,
    means: torch.Tensor,
    covs: torch.Tensor,
    covariance_type: str,
    n_target: int,
    perturb: float = 0.2,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """HTK-style mixture growth: repeatedly split the heaviest component of each state,
    means moved by +-perturb standard deviations, weight halved, covariance copied."""
    N, M, D = means.shape
    if n_target < M:
        raise ValueError(f"n_components: cannot shrink mixture from {M} to {n_target}")
    w, mu, cv = weights.clone(), means.clone(), covs.clone()
    while w.shape[1] < n_target:
        j = w.argmax(1)  # (N,)
        idx = torch.arange(N, device=w.device)
        sd = std_of(cv[idx, j], covariance_type, D)  # (N, D)
        m0 = mu[idx, j]
        mu[idx, j] = m0 - perturb * sd
        mu = torch.cat([mu, (m0 + perturb * sd)[:, None]], 1)
        w[idx, j] = w[idx, j] / 2
        w = torch.cat([w, w[idx, j][:, None]], 1)
        cv = torch.cat([cv, cv[idx, j][:, None]], 1)
    return w, mu, cv


def gmm_from_frames(
    frames: torch.Tensor,
    n_components: int,
    covariance_type: str,
    floor: torch.Tensor,
    generator: torch.Generator | None = None,
    fallback: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Weights (M,), means (M, D), covariances of a mixture fitted by k-means to ``frames``.

    ``fallback = (mean, var)`` is used where there are too few frames (state with no data)."""
    D = floor.shape[0]
    M = n_components
    kw = dict(dtype=torch.float64, device=floor.device)
    g_mean, g_var = fallback if fallback is not None else (None, None)
    if frames.shape[0] == 0:
        mean = g_mean if g_mean is not None else torch.zeros(D, **kw)
        var = g_var if g_var is not None else torch.ones(D, **kw)
        means = mean.double()[None].expand(M, D).clone()
        var = torch.maximum(var.double(), floor.double())
        w = torch.full((M,), 1.0 / M, **kw)
        return w, means, _cov_from_var(var, M, covariance_type)
    frames = frames.double()
    if M == 1:
        labels = torch.zeros(frames.shape[0], dtype=torch.long, device=frames.device)
        centers = frames.mean(0, keepdim=True)
    else:
        centers, labels = kmeans(frames, M, generator=generator)
    pooled_var = (
        frames.var(0, unbiased=False)
        if frames.shape[0] > 1
        else (g_var.double() if g_var is not None else torch.ones(D, **kw))
    )
    w = torch.stack([(labels == m).sum() for m in range(M)]).double()
    covs = []
    for m in range(M):
        fm = frames[labels == m]
        if fm.shape[0] >= 2:
            d = fm - fm.mean(0)
            if covariance_type == "full":
                c = d.T @ d / fm.shape[0]
            else:
                c = (d * d).mean(0)
                if covariance_type == "spherical":
                    c = c.mean()
        else:
            c = _cov_from_var(pooled_var, 1, covariance_type)[0]
        covs.append(c)
    cov = torch.stack(covs)
    if covariance_type == "full":
        # shrink a little towards the diagonal so small clusters stay positive definite
        cov = 0.9 * cov + 0.1 * torch.diag_embed(torch.diagonal(cov, dim1=-2, dim2=-1))
    cov, _ = floor_covariances(cov, floor.double(), covariance_type)
    w = (w + 1e-3) / (w + 1e-3).sum()
    return w, centers, cov


def _cov_from_var(var: torch.Tensor, M: int, covariance_type: str) -> torch.Tensor:
    D = var.shape[0]
    if covariance_type == "full":
        return torch.diag_embed(var)[None].expand(M, D, D).clone()
    if covariance_type == "diag":
        return var[None].expand(M, D).clone()
    return var.mean()[None].expand(M).clone()


def std_of(cov: torch.Tensor, covariance_type: str, n_features: int) -> torch.Tensor:
    """Per-dimension standard deviations (..., D) of covariances of any type."""
    if covariance_type == "full":
        return torch.diagonal(cov, dim1=-2, dim2=-1).clamp_min(0).sqrt()
    if covariance_type == "diag":
        return cov.clamp_min(0).sqrt()
    return cov.clamp_min(0).sqrt()[..., None].expand(*cov.shape, n_features)
