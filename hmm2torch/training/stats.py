"""Sufficient statistics of an HMM2 (float64) and the M-step formulas on count tensors.

Transition counts follow the paper (Aycard, Mari & Washington, Baum-Welch section):

* ``start[i]      = sum_seq gamma_1(i)``
* ``trans1[j, k]  = sum_seq P(q_1 = j, q_2 = k | O)`` (the first step)
* ``trans2[i,j,k] = sum_seq sum_t eta_t(i, j, k)``
* ``end1[j]``, ``end2[i, j]`` ending counts (used when the model has explicit exits).

Second-order normalisation ``a[i,j,k] = sum_t eta(i,j,k) / sum_t xi(i,j)`` where
``sum_t xi_t(i,j) = sum_k sum_t eta_t(i,j,k)`` (plus the exit count with ``end="exit"``).
First-order normalisation: counts summed over ``i`` and the first-step transitions pooled with
them, ``a[j,k] = (sum_i,t eta(i,j,k) + trans1[j,k]) / sum_k (...)``, written back both as
``trans1`` and as ``trans2[i,j,k] = a[j,k]`` - an exact first-order HMM expressed as an HMM2.

Emission statistics are the emission module's own (``Emission.init_stats / accumulate /
update``); for ``GaussianMixture`` per state ``n`` and component ``m``: occupancy, weighted sums
and second moments.
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import torch
from torch import Tensor

NORMALIZATIONS = ("second_order", "first_order")


@dataclass
class HMM2Stats:
    start: Tensor      # (N,)
    trans1: Tensor     # (N, N)
    trans2: Tensor     # (N, N, N)
    end1: Tensor       # (N,)
    end2: Tensor       # (N, N)
    emission: dict     # the emission's own statistics (``Emission.init_stats()``)
    log_lik: Tensor    # () total log-likelihood of the accumulated data
    n_frames: Tensor   # ()
    n_seqs: Tensor     # ()

    @staticmethod
    def zeros(n_states: int, emission_stats: dict[str, Tensor],
              device: torch.device | str = "cpu") -> "HMM2Stats":
        N = n_states
        z = lambda *s: torch.zeros(*s, dtype=torch.float64, device=device)  # noqa: E731
        return HMM2Stats(z(N), z(N, N), z(N, N, N), z(N), z(N, N),
                         {k: v.to(device) for k, v in emission_stats.items()}, z(()), z(()), z(()))

    def tensors(self) -> list[Tensor]:
        out = []
        for f in fields(self):
            v = getattr(self, f.name)
            out.extend([v[k] for k in sorted(v)] if isinstance(v, dict) else [v])
        return out

    def __iadd__(self, other: "HMM2Stats") -> "HMM2Stats":
        for a, b in zip(self.tensors(), other.tensors()):
            a += b
        return self

    def flatten(self) -> Tensor:
        """All statistics as one float64 vector (for all-reduce across processes)."""
        return torch.cat([t.reshape(-1) for t in self.tensors()])

    def load_flat(self, flat: Tensor) -> "HMM2Stats":
        off = 0
        for t in self.tensors():
            n = t.numel()
            t.copy_(flat[off:off + n].reshape(t.shape))
            off += n
        return self

    def clone(self) -> "HMM2Stats":
        return HMM2Stats(**{f.name: ({k: t.clone() for k, t in v.items()} if isinstance(v, dict)
                                     else v.clone())
                            for f in fields(self) for v in [getattr(self, f.name)]})


def _normalise_rows(counts: Tensor, extra: Tensor | None, old: Tensor, old_extra: Tensor | None,
                    min_count: float) -> tuple[Tensor, Tensor | None, int]:
    """Row-normalise ``counts (..., K)`` (+ an optional extra column such as an exit count).

    Rows whose total is below ``min_count`` (or zero) keep their old values. Returns the new
    rows, the new extra column and the number of rows kept."""
    tot = counts.sum(-1)
    if extra is not None:
        tot = tot + extra
    keep = (tot <= 0) | (tot < min_count)
    safe = torch.where(keep, torch.ones_like(tot), tot)
    new = torch.where(keep[..., None], old.to(counts), counts / safe[..., None])
    new_extra = None
    if extra is not None:
        new_extra = torch.where(keep, old_extra.to(counts), extra / safe)
    # rows that hold no allowed entry at all (pairs that cannot occur) are not counted
    live = old.to(counts).sum(-1) > 0
    return new, new_extra, int((keep & live).sum())


def mstep_transitions(stats: HMM2Stats, old: dict[str, Tensor], normalization: str = "second_order",
                      exits: bool = False, min_count: float = 0.0
                      ) -> tuple[dict[str, Tensor], int]:
    """Re-estimate ``start_probs, trans1, trans2`` (and ``exit1, exit2`` when ``exits``).

    ``old`` holds the current values (float64), used for rows without data. Returns the new
    parameters and the number of rows that kept their old values.
    """
    if normalization not in NORMALIZATIONS:
        raise ValueError(f"normalization: expected one of {NORMALIZATIONS}, got {normalization!r}")
    out: dict[str, Tensor] = {}
    skipped = 0
    start, _, k = _normalise_rows(stats.start, None, old["start_probs"], None, 0.0)
    out["start_probs"] = start
    skipped += k
    if normalization == "second_order":
        t2, e2, k2 = _normalise_rows(stats.trans2, stats.end2 if exits else None, old["trans2"],
                                     old.get("exit2"), min_count)
        t1, e1, k1 = _normalise_rows(stats.trans1, stats.end1 if exits else None, old["trans1"],
                                     old.get("exit1"), min_count)
        out.update(trans1=t1, trans2=t2)
        if exits:
            out.update(exit1=e1, exit2=e2)
        skipped += k1 + k2
    else:
        pooled = stats.trans2.sum(0) + stats.trans1                      # (N, N)
        pooled_end = (stats.end2.sum(0) + stats.end1) if exits else None  # (N,)
        # the old first-order matrix: trans1 (a first-order model has trans2[i] == trans1)
        a, e, k1 = _normalise_rows(pooled, pooled_end, old["trans1"], old.get("exit1"), min_count)
        N = a.shape[0]
        out.update(trans1=a, trans2=a[None].expand(N, N, N).clone())
        if exits:
            out.update(exit1=e, exit2=e[None].expand(N, N).clone())
        skipped += k1
    return out, skipped
