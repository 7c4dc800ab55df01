"""Lloyd's k-means with k-means++ seeding (state assignment at initialisation, mixture components)."""

from __future__ import annotations

import torch


def kmeans(
    x: torch.Tensor, k: int, n_iter: int = 25, generator: torch.Generator | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Lloyd's k-means with k-means++ seeding (the generator draws on the CPU). Returns
    (centers (k, D), labels (F,)).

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
            idx = int(torch.multinomial((d2 / tot).cpu(), 1, generator=generator))
        centers.append(x[idx])
        d2 = torch.minimum(d2, ((x - x[idx]) ** 2).sum(1))
    c = torch.stack(centers)
    labels = torch.zeros(F, dtype=torch.long, device=x.device)
    for it in range(n_iter):
        dist = torch.cdist(x, c)
        new = dist.argmin(1)
        if it > 0 and bool((new == labels).all()):
            break
        labels = new
        cnt = torch.zeros(k, dtype=torch.float64, device=x.device).index_add_(
            0, labels, torch.ones(F, dtype=torch.float64, device=x.device)
        )
        sums = torch.zeros_like(c).index_add_(0, labels, x)
        c = torch.where(cnt[:, None] > 0, sums / cnt.clamp_min(1)[:, None], c)
    return c, labels
