"""Semirings over the pair chart (torch implementation, any device, differentiable).

A semiring supplies the one contraction of the HMM2 time recursion,

    out[b, (j, k)] = (+)_i  chart[b, (i, j)] (x) log_trans2[i, j, k],

for dense models (chart ``(B, N, N)``, transitions ``(N, N, N)``) and for sparse ones (chart
``(B, P)``, transitions ``(K,)`` on the structure's triples, gathered from ``gather`` pairs and
reduced into ``scatter`` pairs). ``LogSemiring`` sums (likelihoods, posteriors), ``MaxSemiring``
maximises and also returns the arg-max (Viterbi back-pointers). A fused kernel can replace the
contraction without touching the recursion.
"""

from __future__ import annotations

import torch

NEG_INF = float("-inf")


def safe_log(x: torch.Tensor) -> torch.Tensor:
    """log(x) with log(0) = -inf and a zero (not NaN) gradient there."""
    pos = x > 0
    return torch.where(pos, torch.log(torch.where(pos, x, torch.ones_like(x))), torch.full_like(x, NEG_INF))


def finite_or_zero(m: torch.Tensor) -> torch.Tensor:
    return torch.where(torch.isfinite(m), m, torch.zeros_like(m))


def logsumexp(x: torch.Tensor, dim: int) -> torch.Tensor:
    """logsumexp that returns -inf (not NaN) for all -inf slices, also in the gradient."""
    m = finite_or_zero(x.detach().amax(dim, keepdim=True))
    return safe_log(torch.exp(x - m).sum(dim)) + m.squeeze(dim)


class LogSemiring:
    name = "log"

    @staticmethod
    def reduce(x: torch.Tensor, dim: int) -> torch.Tensor:
        return logsumexp(x, dim)

    @staticmethod
    def contract_dense(chart: torch.Tensor, log_trans2: torch.Tensor) -> torch.Tensor:
        """chart (B, N, N)[b, i, j], log_trans2 (N, N, N) -> (B, N, N)[b, j, k].

        Max-shifted exp-matmul: one batched matmul over j of (B, i) @ (i, k)."""
        m = finite_or_zero(chart.detach().amax(1, keepdim=True))  # (B, 1, j)
        p = torch.exp(chart - m).permute(2, 0, 1)  # (j, B, i)
        s = torch.bmm(p, torch.exp(log_trans2).permute(1, 0, 2))  # (j, B, k)
        return safe_log(s.permute(1, 0, 2)) + m.permute(0, 2, 1)

    @staticmethod
    def contract_sparse(
        chart: torch.Tensor, log_vals: torch.Tensor, gather: torch.Tensor, scatter: torch.Tensor, n_out: int
    ) -> torch.Tensor:
        """chart (B, P_in), log_vals (K,), gather/scatter (K,) -> (B, n_out)."""
        vals = chart[:, gather] + log_vals  # (B, K)
        idx = scatter.expand(vals.shape[0], -1)
        m = torch.full((vals.shape[0], n_out), NEG_INF, dtype=vals.dtype, device=vals.device)
        m = finite_or_zero(m.scatter_reduce(1, idx, vals.detach(), "amax", include_self=True))
        e = torch.exp(vals - m.gather(1, idx))
        s = torch.zeros_like(m).index_add(1, scatter, e)
        return safe_log(s) + m


class MaxSemiring:
    name = "max"

    @staticmethod
    def reduce(x: torch.Tensor, dim: int) -> torch.Tensor:
        return x.amax(dim)

    @staticmethod
    def contract_dense(chart: torch.Tensor, log_trans2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (values (B, N, N)[b, j, k], argmax i (B, N, N))."""
        cand = chart[:, :, :, None] + log_trans2[None]  # (B, i, j, k)
        return cand.max(1)

    @staticmethod
    def contract_sparse(
        chart: torch.Tensor, log_vals: torch.Tensor, gather: torch.Tensor, scatter: torch.Tensor, n_out: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (values (B, n_out), arg-max triple index (B, n_out), -1 where none)."""
        vals = chart[:, gather] + log_vals
        idx = scatter.expand(vals.shape[0], -1)
        best = torch.full((vals.shape[0], n_out), NEG_INF, dtype=vals.dtype, device=vals.device)
        best = best.scatter_reduce(1, idx, vals, "amax", include_self=True)
        k = vals.shape[1]
        tri = torch.arange(k, device=vals.device).expand_as(vals)
        cand = torch.where(vals == best.gather(1, idx), tri, torch.full_like(tri, k))
        arg = torch.full_like(best, k, dtype=torch.long).scatter_reduce(1, idx, cand, "amin", include_self=True)
        return best, torch.where(arg == k, torch.full_like(arg, -1), arg)
