"""The pair structure of an HMM2: which state pairs (i, j) the chart holds and which triples
(i, j, k) connect them. Dense models hold all N^2 pairs and N^3 triples; sparse ones only the
pairs reachable from the start and the allowed triples between them, so cost grows with the
number of allowed triples."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True)
class PairStructure:
    """Index tables of the pair chart (all long tensors, on CPU unless moved with ``to``).

    pairs      (P, 2)  the chart's pairs (i, j), sorted lexicographically
    pair_index (N, N)  pair number of (i, j), -1 where (i, j) is not a pair
    triples    (K, 3)  allowed (i, j, k), sorted lexicographically (so by source pair)
    src, dst   (K,)    pair numbers of (i, j) and (j, k)
    src_ptr    (P+1,)  triples[src_ptr[p]:src_ptr[p+1]] leave pair p
    by_dst     (K,)    a permutation of the triples sorted by destination pair
    dst_ptr    (P+1,)  triples[by_dst[dst_ptr[q]:dst_ptr[q+1]]] enter pair q
    dense      bool    P == N^2 and K == N^3 in natural order (triples index == i*N*N + j*N + k)
    """

    n_states: int
    pairs: torch.Tensor
    pair_index: torch.Tensor
    triples: torch.Tensor
    src: torch.Tensor
    dst: torch.Tensor
    src_ptr: torch.Tensor
    by_dst: torch.Tensor
    dst_ptr: torch.Tensor
    dense: bool

    @property
    def n_pairs(self) -> int:
        return int(self.pairs.shape[0])

    @property
    def n_triples(self) -> int:
        return int(self.triples.shape[0])

    def to(self, device: torch.device | str) -> "PairStructure":
        kw = {
            f: getattr(self, f).to(device)
            for f in ("pairs", "pair_index", "triples", "src", "dst", "src_ptr", "by_dst", "dst_ptr")
        }
        return PairStructure(self.n_states, dense=self.dense, **kw)

    @staticmethod
    def build(n_states: int, pairs: torch.Tensor, triples: torch.Tensor, dense: bool = False) -> "PairStructure":
        n = n_states
        if dense:  # built by dense_structure: every pair and triple, once
            pairs, triples = pairs.long().reshape(-1, 2), triples.long().reshape(-1, 3)
        else:
            pairs, triples = _states(pairs, n, 2, "pairs"), _states(triples, n, 3, "triples")
        pkey = pairs[:, 0] * n + pairs[:, 1]
        order = torch.argsort(pkey)
        pairs, pkey = pairs[order], pkey[order]
        tkey = (triples[:, 0] * n + triples[:, 1]) * n + triples[:, 2]
        triples = triples[torch.argsort(tkey)]
        pair_index = torch.full((n * n,), -1, dtype=torch.long)
        pair_index[pkey] = torch.arange(pairs.shape[0])
        src = pair_index[triples[:, 0] * n + triples[:, 1]]
        dst = pair_index[triples[:, 1] * n + triples[:, 2]]
        if bool((src < 0).any()) or bool((dst < 0).any()):
            raise ValueError("triples: every triple's (i, j) and (j, k) must be pairs of the chart")
        n_pairs = pairs.shape[0]
        src_ptr = torch.zeros(n_pairs + 1, dtype=torch.long)
        src_ptr[1:] = torch.cumsum(torch.bincount(src, minlength=n_pairs), 0)
        by_dst = torch.argsort(dst * (triples.shape[0] + 1) + src)
        dst_ptr = torch.zeros(n_pairs + 1, dtype=torch.long)
        dst_ptr[1:] = torch.cumsum(torch.bincount(dst, minlength=n_pairs), 0)
        return PairStructure(n, pairs, pair_index.reshape(n, n), triples, src, dst, src_ptr, by_dst, dst_ptr, dense)

    @staticmethod
    def dense_structure(n_states: int) -> "PairStructure":
        n = n_states
        ii, jj = torch.meshgrid(torch.arange(n), torch.arange(n), indexing="ij")
        pairs = torch.stack([ii.reshape(-1), jj.reshape(-1)], 1)
        a, b, c = torch.meshgrid(torch.arange(n), torch.arange(n), torch.arange(n), indexing="ij")
        triples = torch.stack([a.reshape(-1), b.reshape(-1), c.reshape(-1)], 1)
        return PairStructure.build(n, pairs, triples, dense=True)

    @staticmethod
    def reachable(
        start_mask: torch.Tensor, trans1_mask: torch.Tensor, triples: torch.Tensor, n_states: int
    ) -> "PairStructure":
        """Sparse structure: the pairs reachable from the start through ``trans1_mask`` and then
        the allowed ``triples (K, 3)``; triples leaving unreachable pairs are dropped."""
        n = n_states
        triples = _states(triples, n, 3, "triples")
        for name, mask, shape in (("start_mask", start_mask, (n,)), ("trans1_mask", trans1_mask, (n, n))):
            if not isinstance(mask, torch.Tensor) or tuple(mask.shape) != shape:
                got = tuple(mask.shape) if isinstance(mask, torch.Tensor) else type(mask).__name__
                raise ValueError(f"{name}: expected a tensor of shape {shape}, got {got}")
        src_key = (triples[:, 0] * n + triples[:, 1]).numpy()
        dst_key = (triples[:, 1] * n + triples[:, 2]).numpy()
        order = np.argsort(src_key, kind="stable")
        src_sorted, dst_sorted = src_key[order], dst_key[order]
        reach = np.zeros(n * n, dtype=bool)
        frontier = np.flatnonzero((start_mask.bool()[:, None] & trans1_mask.bool()).reshape(-1).numpy())
        reach[frontier] = True
        while frontier.size:  # breadth-first over the triples' CSR
            lo = np.searchsorted(src_sorted, frontier, "left")
            hi = np.searchsorted(src_sorted, frontier, "right")
            idx = np.concatenate([np.arange(a, b) for a, b in zip(lo, hi)]) if frontier.size else []
            nxt = np.unique(dst_sorted[np.asarray(idx, dtype=np.int64)])
            frontier = nxt[~reach[nxt]]
            reach[frontier] = True
        reach = torch.from_numpy(reach)
        src_key = torch.from_numpy(src_key)
        keys = reach.nonzero().squeeze(1)
        pairs = torch.stack([keys // n, keys % n], 1)
        return PairStructure.build(n, pairs, triples[reach[src_key]])

    def dense_pairs(self, values: torch.Tensor) -> torch.Tensor:
        """Scatter ``values (..., P)`` into ``(..., N, N)`` (zeros where no pair)."""
        n = self.n_states
        if self.dense:
            return values.reshape(*values.shape[:-1], n, n)
        out = values.new_zeros(*values.shape[:-1], n * n)
        key = (self.pairs[:, 0] * n + self.pairs[:, 1]).to(values.device)
        out[..., key] = values
        return out.reshape(*values.shape[:-1], n, n)

    def dense_triples(self, values: torch.Tensor) -> torch.Tensor:
        """Scatter ``values (..., K)`` into ``(..., N, N, N)`` (zeros where no triple)."""
        n = self.n_states
        if self.dense:
            return values.reshape(*values.shape[:-1], n, n, n)
        out = values.new_zeros(*values.shape[:-1], n * n * n)
        t = self.triples.to(values.device)
        out[..., (t[:, 0] * n + t[:, 1]) * n + t[:, 2]] = values
        return out.reshape(*values.shape[:-1], n, n, n)


def _states(rows: torch.Tensor, n_states: int, width: int, name: str) -> torch.Tensor:
    """``rows`` as a (K, width) long tensor of distinct rows of state numbers in ``[0, n_states)``;
    a ``ValueError`` naming ``name`` and the first bad row otherwise."""
    if isinstance(n_states, bool) or not isinstance(n_states, int) or n_states < 1:
        raise ValueError(f"n_states: expected a positive integer, got {n_states!r}")
    rows = torch.as_tensor(rows)
    if rows.is_floating_point() or rows.is_complex() or rows.dtype == torch.bool:
        raise ValueError(f"{name}: expected integer state numbers, got dtype {rows.dtype}")
    if rows.numel() % width:
        raise ValueError(f"{name}: expected shape (K, {width}), got {tuple(rows.shape)}")
    rows = rows.long().reshape(-1, width).cpu()
    bad = ((rows < 0) | (rows >= n_states)).any(1)
    if bool(bad.any()):
        r = int(bad.nonzero()[0])
        raise ValueError(f"{name}: row {r} {rows[r].tolist()} has a state outside [0, {n_states})")
    key = torch.zeros(rows.shape[0], dtype=torch.long)
    for c in range(width):
        key = key * n_states + rows[:, c]
    uniq, counts = torch.unique(key, return_counts=True)
    if bool((counts > 1).any()):
        k = int(uniq[counts > 1][0])
        row = [(k // n_states ** (width - 1 - c)) % n_states for c in range(width)]
        raise ValueError(f"{name}: {row} is given {int(counts[counts > 1][0])} times (each must appear once)")
    return rows
