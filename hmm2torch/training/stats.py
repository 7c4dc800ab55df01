"""Sufficient statistics of an HMM2 (float64, on the model's device) and the M-step formulas
on count tensors, on the model's pair structure (no dense (N, N, N) tensor).

Transition counts follow the paper (Aycard, Mari & Washington, Baum-Welch section):

* ``start[i]     = sum_seq gamma_1(i)``
* ``trans1[j, k] = sum_seq P(q_1 = j, q_2 = k | O)`` (the first step)
* ``trans2[r]    = sum_seq sum_t eta_t(i, j, k)`` for the structure's triple r = (i, j, k)
* ``end1[j]``, ``end2[p]`` ending counts (one-frame sequences; last pair p = (i, j)), used
  when the model has explicit exits.

Second-order normalisation ``a[i,j,k] = sum_t eta(i,j,k) / sum_t xi(i,j)`` where
``sum_t xi_t(i,j) = sum_k sum_t eta_t(i,j,k)`` (plus the exit count with ``end="exit"``):
the triples of each source pair are normalised together. First-order normalisation: counts
summed over ``i`` and the first-step transitions pooled with them,
``a[j,k] = (sum_i,t eta(i,j,k) + trans1[j,k]) / sum_k (...)``, written back both as ``trans1``
and as ``trans2[i,j,k] = a[j,k]`` on every triple - an exact first-order HMM as an HMM2.

Emission statistics are the emission module's own (``Emission.init_stats / accumulate /
update``).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
from torch import Tensor

from ..inference import TransitionProbs
from ..structure import PairStructure

NORMALIZATIONS = ("second_order", "first_order")


@dataclass
class HMM2Stats:
    start: Tensor  # (N,)
    trans1: Tensor  # (N, N)
    trans2: Tensor  # (K,) on the structure's triples
    end1: Tensor  # (N,)
    end2: Tensor  # (P,) on the structure's pairs
    emission: dict  # the emission's own statistics (``Emission.init_stats()``)
    log_lik: Tensor  # () total log-likelihood of the accumulated data
    n_frames: Tensor  # () frames of the sequences used
    n_seqs: Tensor  # () sequences used (finite log-likelihood)

    @staticmethod
    def zeros(
        structure: PairStructure, emission_stats: dict[str, Tensor], device: torch.device | str = "cpu"
    ) -> "HMM2Stats":
        N, P, K = structure.n_states, structure.n_pairs, structure.n_triples
        z = lambda *s: torch.zeros(*s, dtype=torch.float64, device=device)  # noqa: E731
        return HMM2Stats(
            z(N), z(N, N), z(K), z(N), z(P), {k: v.to(device) for k, v in emission_stats.items()}, z(()), z(()), z(())
        )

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
            t.copy_(flat[off : off + n].reshape(t.shape))
            off += n
        return self

    def clone(self) -> "HMM2Stats":
        return HMM2Stats(
            **{
                f.name: ({k: t.clone() for k, t in v.items()} if isinstance(v, dict) else v.clone())
                for f in fields(self)
                for v in [getattr(self, f.name)]
            }
        )


def with_pseudocounts(stats: HMM2Stats, old: TransitionProbs, pseudocount: float, exits: bool) -> HMM2Stats:
    """A copy of ``stats`` with ``pseudocount`` added on every allowed entry (a Dirichlet
    prior; structural zeros get nothing), exits included when ``exits``."""
    stats = stats.clone()
    a = float(pseudocount)
    stats.start += a * (old.start > 0)
    stats.trans1 += a * (old.trans1 > 0)
    stats.trans2 += a * (old.trans2 > 0)
    if exits:
        stats.end1 += a * (old.exit1 > 0)
        stats.end2 += a * (old.exit2 > 0)
    return stats


def _group_normalise_many(
    counts: Tensor,
    group: Tensor,
    n_groups: int,
    extra: Tensor | None,
    old: Tensor,
    old_extra: Tensor | None,
    min_count: float,
) -> tuple[Tensor, Tensor | None, Tensor]:
    """Normalise G count vectors ``counts (G, K)`` within groups ``group (K,)`` (plus an
    optional per-group extra count ``(G, n_groups)``, e.g. an exit). Groups whose total is below
    ``min_count`` (or zero) keep their old values ``old (G, K)`` / ``old_extra (G, n_groups)``.
    Returns the new values (G, K), the new extra and the number of groups kept per vector (G,)."""
    G = counts.shape[0]
    tot = counts.new_zeros(G, n_groups).index_add(1, group, counts)
    if extra is not None:
        tot = tot + extra
    keep = (tot <= 0) | (tot < min_count)
    safe = torch.where(keep, torch.ones_like(tot), tot)
    new = torch.where(keep[:, group], old.to(counts), counts / safe[:, group])
    new_extra = None
    if extra is not None:
        new_extra = torch.where(keep, old_extra.to(counts), extra / safe)
    # groups that hold no allowed entry at all (pairs that cannot occur) are not counted
    live = counts.new_zeros(G, n_groups).index_add(1, group, old.to(counts)) > 0
    return new, new_extra, (keep & live).sum(1)


def _group_normalise(
    counts: Tensor,
    group: Tensor,
    n_groups: int,
    extra: Tensor | None,
    old: Tensor,
    old_extra: Tensor | None,
    min_count: float,
) -> tuple[Tensor, Tensor | None, Tensor]:
    """``_group_normalise_many`` of one count vector ``counts (K,)`` (extra, old_extra
    ``(n_groups,)`` or None). Returns the new values (K,), the new extra and the number of
    groups kept (0-d)."""
    new, new_extra, kept = _group_normalise_many(
        counts[None],
        group,
        n_groups,
        None if extra is None else extra[None],
        old[None],
        None if old_extra is None else old_extra[None],
        min_count,
    )
    return new[0], None if new_extra is None else new_extra[0], kept[0]


def mstep_transitions(
    stats: HMM2Stats,
    old: TransitionProbs,
    structure: PairStructure,
    normalization: str = "second_order",
    exits: bool = False,
    min_count: float = 0.0,
) -> tuple[TransitionProbs, Tensor]:
    """Re-estimate the transition probabilities (and exits when ``exits``) on the structure.

    ``old`` holds the current values (float64), used for rows without data. Returns the new
    probabilities and the number of rows that kept their old values (0-d tensor); no host
    synchronisation.
    """
    if normalization not in NORMALIZATIONS:
        raise ValueError(f"normalization: expected one of {NORMALIZATIONS}, got {normalization!r}")
    s = structure
    dev = stats.trans2.device
    N, P = s.n_states, s.n_pairs
    src, pi, pj = s.src.to(dev), s.pairs[:, 0].to(dev), s.pairs[:, 1].to(dev)
    tri = s.triples.to(dev)
    zero_group = torch.zeros(N, dtype=torch.long, device=dev)
    start, _, skipped = _group_normalise(stats.start, zero_group, 1, None, old.start, None, 0.0)
    rows = torch.arange(N, device=dev)[:, None].expand(N, N).reshape(-1)
    if normalization == "second_order":
        t2, e2, k2 = _group_normalise(
            stats.trans2, src, P, stats.end2 if exits else None, old.trans2, old.exit2, min_count
        )
        t1, e1, k1 = _group_normalise(
            stats.trans1.reshape(-1),
            rows,
            N,
            stats.end1 if exits else None,
            old.trans1.reshape(-1),
            old.exit1,
            min_count,
        )
        t1 = t1.reshape(N, N)
        skipped = skipped + k1 + k2
    else:
        pooled = stats.trans1.reshape(-1).index_add(0, tri[:, 1] * N + tri[:, 2], stats.trans2)
        pooled_end = stats.end1.index_add(0, pj, stats.end2) if exits else None
        # the old first-order matrix: trans1 (a first-order model has trans2[i] == trans1)
        a, e1, k1 = _group_normalise(pooled, rows, N, pooled_end, old.trans1.reshape(-1), old.exit1, min_count)
        t1 = a.reshape(N, N)
        t2 = t1[tri[:, 1], tri[:, 2]]
        e2 = e1[pj] if exits else None
        skipped = skipped + k1
    del pi
    new = TransitionProbs(start, t1, t2, e1 if exits else old.exit1, e2 if exits else old.exit2)
    return new, skipped
