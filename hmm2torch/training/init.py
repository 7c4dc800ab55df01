"""Initialisation of HMM2 parameters from data.

* ``left_right``: each sequence is cut uniformly over the states (frame t of a sequence of
  length L goes to state floor(t N / L)); per-state k-means gives the mixture components;
  transition rows are estimated from the segmentation (with one pseudo-count on every
  allowed transition so no allowed transition starts at zero).
* ``kmeans`` (ergodic): k-means over all frames gives the states, k-means within each
  cluster the components; transitions start from a random near-uniform draw on the allowed
  entries.  ``fit(..., n_init=R)`` does R random restarts and keeps the best likelihood.
"""
from __future__ import annotations

import logging

import torch
from torch import Tensor

from .robust import floor_covariances

log = logging.getLogger("hmm2torch.training")


def kmeans(x: Tensor, k: int, n_iter: int = 25, generator: torch.Generator | None = None
           ) -> tuple[Tensor, Tensor]:
    """Lloyd's k-means with k-means++ seeding. Returns (centers (k, D), labels (F,)).

    Works with fewer distinct points than ``k``: surplus centers duplicate existing ones and get
    no points (the caller treats empty clusters)."""
    x = x.double()
    F = x.shape[0]
    if F == 0:
        raise ValueError("x: k-means needs at least one frame")
    idx = int(torch.randint(F, (1,), generator=generator))
    centers = [x[idx]]
    d2 = ((x - centers[0]) ** 2).sum(1)
    for _ in range(1, k):
        tot = d2.sum()
        if tot <= 0:
            idx = int(torch.randint(F, (1,), generator=generator))
        else:
            idx = int(torch.multinomial(d2 / tot, 1, generator=generator))
        centers.append(x[idx])
        d2 = torch.minimum(d2, ((x - x[idx]) ** 2).sum(1))
    c = torch.stack(centers)
    labels = torch.zeros(F, dtype=torch.long)
    for it in range(n_iter):
        dist = torch.cdist(x, c)
        new = dist.argmin(1)
        if it > 0 and bool((new == labels).all()):
            break
        labels = new
        cnt = torch.bincount(labels, minlength=k).double()
        sums = torch.zeros_like(c).index_add_(0, labels, x)
        c = torch.where(cnt[:, None] > 0, sums / cnt.clamp_min(1)[:, None], c)
    return c, labels


def gmm_from_frames(frames: Tensor, n_components: int, covariance_type: str, floor: Tensor,
                    generator: torch.Generator | None = None,
                    fallback: tuple[Tensor, Tensor] | None = None):
    """Weights (M,), means (M, D), covariances of a mixture fitted by k-means to ``frames``.

    ``fallback = (mean, var)`` is used where there are too few frames (state with no data)."""
    D = floor.shape[0]
    M = n_components
    g_mean, g_var = fallback if fallback is not None else (None, None)
    if frames.shape[0] == 0:
        mean = g_mean if g_mean is not None else torch.zeros(D, dtype=torch.float64)
        var = g_var if g_var is not None else torch.ones(D, dtype=torch.float64)
        means = mean.double()[None].expand(M, D).clone()
        var = torch.maximum(var.double(), floor.double())
        w = torch.full((M,), 1.0 / M, dtype=torch.float64)
        return w, means, _cov_from_var(var, M, covariance_type)
    frames = frames.double()
    if M == 1:
        labels = torch.zeros(frames.shape[0], dtype=torch.long)
        centers = frames.mean(0, keepdim=True)
    else:
        centers, labels = kmeans(frames, M, generator=generator)
    pooled_var = frames.var(0, unbiased=False) if frames.shape[0] > 1 else \
        (g_var.double() if g_var is not None else torch.ones(D, dtype=torch.float64))
    w = torch.bincount(labels, minlength=M).double()
    covs = []
    for m in range(M):
        fm = frames[labels == m]
        if fm.shape[0] >= 2:
            mu = fm.mean(0)
            d = fm - mu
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


def _cov_from_var(var: Tensor, M: int, covariance_type: str) -> Tensor:
    D = var.shape[0]
    if covariance_type == "full":
        return torch.diag_embed(var)[None].expand(M, D, D).clone()
    if covariance_type == "diag":
        return var[None].expand(M, D).clone()
    return var.mean()[None].expand(M).clone()


def uniform_segmentation(lengths: Tensor, n_states: int, T: int) -> Tensor:
    """(B, T) state labels, frame t of a sequence of length L in state floor(t N / L); -1 pad."""
    t = torch.arange(T)[None, :]
    L = lengths.long().cpu()[:, None]
    lab = (t * n_states) // L.clamp_min(1)
    return torch.where(t < L, lab.clamp_max(n_states - 1), torch.full_like(lab, -1))


def counts_from_paths(states: Tensor, lengths: Tensor, n_states: int):
    """Hard transition counts of state paths ``states (B, T)`` (start, trans1, trans2, end1,
    end2), float64."""
    N = n_states
    z = lambda *s: torch.zeros(*s, dtype=torch.float64)  # noqa: E731
    start, t1, t2, e1, e2 = z(N), z(N, N), z(N, N, N), z(N), z(N, N)
    lengths = lengths.long().cpu()
    st = states.long().cpu()
    for b in range(st.shape[0]):
        L = int(lengths[b])
        q = st[b, :L]
        start[q[0]] += 1
        if L == 1:
            e1[q[0]] += 1
            continue
        t1[q[0], q[1]] += 1
        e2[q[L - 2], q[L - 1]] += 1
        if L >= 3:
            t2.index_put_((q[:-2], q[1:-1], q[2:]), torch.ones(L - 2, dtype=torch.float64),
                          accumulate=True)
    return start, t1, t2, e1, e2
