"""Topologies: which starts, first-step transitions and second-order transitions are allowed."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Topology:
    """Boolean masks of the allowed parameters of an HMM2 with ``N`` states.

    start_mask  (N,)      may the chain start in state i
    trans1_mask (N, N)    q_1 = j -> q_2 = k allowed
    trans2_mask (N, N, N) (q_{t-2}, q_{t-1}) = (i, j) -> q_t = k allowed (None when the
                          allowed triples are given to ``HMM2`` as a list instead)
    final_mask  (N,)      states a sequence may end in when ``end="final"`` or ``"exit"``
    """

    start_mask: torch.Tensor
    trans1_mask: torch.Tensor
    trans2_mask: torch.Tensor | None
    final_mask: torch.Tensor

    @property
    def n_states(self) -> int:
        return int(self.start_mask.shape[0])

    @staticmethod
    def ergodic(n_states: int) -> "Topology":
        _check_n(n_states)
        n = n_states
        return Topology(
            torch.ones(n, dtype=torch.bool),
            torch.ones(n, n, dtype=torch.bool),
            torch.ones(n, n, n, dtype=torch.bool),
            torch.ones(n, dtype=torch.bool),
        )

    @staticmethod
    def left_right(n_states: int, skip: bool = False) -> "Topology":
        """Left-right chain: start in state 0, move j -> j or j -> j+1 (or j+2 with ``skip``),
        end in state N-1."""
        _check_n(n_states)
        n = n_states
        steps = (0, 1, 2) if skip else (0, 1)
        idx = torch.arange(n)
        move = torch.zeros(n, n, dtype=torch.bool)
        for s in steps:
            ok = idx + s < n
            move[idx[ok], idx[ok] + s] = True
        start = torch.zeros(n, dtype=torch.bool)
        start[0] = True
        final = torch.zeros(n, dtype=torch.bool)
        final[-1] = True
        trans2 = move[:, :, None] & move[None, :, :]
        return Topology(start, move.clone(), trans2, final)

    @staticmethod
    def from_masks(start_mask, trans1_mask, trans2_mask, final_mask=None) -> "Topology":
        start = torch.as_tensor(start_mask).bool()
        n = start.shape[0] if start.dim() == 1 else -1
        if start.dim() != 1 or n == 0:
            raise ValueError(f"start_mask: expected shape (N,), got {tuple(start.shape)}")
        t1 = torch.as_tensor(trans1_mask).bool()
        t2 = None if trans2_mask is None else torch.as_tensor(trans2_mask).bool()
        if tuple(t1.shape) != (n, n):
            raise ValueError(f"trans1_mask: expected shape {(n, n)}, got {tuple(t1.shape)}")
        if t2 is not None and tuple(t2.shape) != (n, n, n):
            raise ValueError(f"trans2_mask: expected shape {(n, n, n)}, got {tuple(t2.shape)}")
        final = torch.ones(n, dtype=torch.bool) if final_mask is None else torch.as_tensor(final_mask).bool()
        if tuple(final.shape) != (n,):
            raise ValueError(f"final_mask: expected shape {(n,)}, got {tuple(final.shape)}")
        return Topology(start, t1, t2, final)

    @staticmethod
    def resolve(topology: "str | Topology", n_states: int, skip: bool = False) -> "Topology":
        if isinstance(topology, Topology):
            if topology.n_states != n_states:
                raise ValueError(f"topology: has {topology.n_states} states, expected {n_states}")
            return topology
        if topology == "ergodic":
            return Topology.ergodic(n_states)
        if topology in ("left_right", "left-right"):
            return Topology.left_right(n_states, skip=skip)
        raise ValueError(f"topology: unknown {topology!r} (use 'ergodic', 'left_right' or a Topology)")


def _check_n(n_states: int) -> None:
    if not isinstance(n_states, int) or isinstance(n_states, bool) or n_states < 1:
        raise ValueError(f"n_states: expected a positive integer, got {n_states!r}")
