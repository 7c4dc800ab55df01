"""The lane forward-backward of several models at once (one numba call per batch).

``kernels.posteriors_lanes`` runs one model over a batch, ``LANES`` sequences per chunk.
Training several class models of one structure (``training.fit_many``) calls it once per model,
and each call is small: its chunks run on one thread and pay the call's fixed costs.
``posteriors_lanes_many`` takes the chunks of every model in one call: each chunk holds
sequences of one model only and reads that model's row of the stacked parameter tables (start,
first-step, end and triple weights, via ``chunk_model``), the structure's index tables being
shared. Per chunk it runs exactly the code of ``posteriors_lanes`` (``_lanes_layout``,
``_lanes_forward_chunk``, ``_lanes_backward_chunk``), so every model's statistics equal those of
its own call bit for bit. ``expected_counts_many`` is the torch entry: ``inference.
expected_counts`` for several models of one structure, the sequences the lane bound flags
redone by the exact kernels per model, as ``expected_counts`` does.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import torch

from . import density_kernels, inference, kernels
from .inference import ExpectedCounts, HMM2Params
from .kernels import (
    LANES,
    _alternate,
    _group_charts,
    _group_layout,
    _group_span,
    _lanes_backward_chunk,
    _lanes_forward_chunk,
)
from .numba_jit import jit as _jit
from .structure import PairStructure
from .numba_jit import prange as _prange


@_jit
def posteriors_lanes_many(
    log_obs,
    lengths,
    by_length,
    chunk_model,
    log_start,
    log_end1,
    t1_pairs,
    end2_pairs,
    pair_i,
    pair_j,
    src_by_dst,
    a_by_dst,
    dst_ptr,
    dst,
    a_src,
    src_ptr,
    growth,
    tiny,
    log_lik,
    lossy,
    gamma_out,
    tri_out,
    first_c,
    last_c,
):
    """``kernels.posteriors_lanes`` (triples summed per chunk, no pair posteriors) over the
    chunks of several models. log_obs (C * LANES, T, N) in lane order: row b is lane b
    (padding lanes zero rows); lengths (C * LANES,) the lanes' lengths (0 for padding);
    chunk c holds lanes c * LANES ... and belongs to model ``chunk_model[c]``, whose rows of
    log_start, log_end1 (G, N), t1_pairs, end2_pairs (G, P), a_by_dst, a_src (G, K) and
    growth (G,) it reads; by_length (C,) the chunks by their longest lane (the threads take
    them alternately from both ends). Structure tables as ``posteriors_lanes``. Writes
    log_lik, lossy (C * LANES,), gamma_out (C * LANES, T, N) per lane, tri_out (C, K) per
    chunk and first_c, last_c (C, P, LANES), as ``posteriors_lanes`` with the identity order."""
    w = LANES
    n_chunks = by_length.shape[0]
    P = pair_i.shape[0]
    K = dst.shape[0]
    order = np.arange(lengths.shape[0])
    pair_out = np.zeros((1, 1, 1), dtype=gamma_out.dtype)
    for j in _prange(n_chunks):
        c = by_length[_alternate(j, n_chunks)]
        g = chunk_model[c]
        b0, l_max = _group_span(c, lengths)
        if l_max == 0:
            continue
        lo_c, pr_c, sh_c = _group_layout(log_obs, order, b0, l_max)
        fwd, rescale, back_at = _group_charts(l_max, P)
        _lanes_forward_chunk(
            lo_c,
            pr_c,
            sh_c,
            lengths,
            b0,
            log_start[g],
            log_end1[g],
            t1_pairs[g],
            end2_pairs[g],
            pair_i,
            pair_j,
            src_by_dst,
            a_by_dst[g],
            dst_ptr,
            growth[g],
            tiny,
            log_lik,
            lossy,
            True,
            fwd,
            rescale,
            back_at,
        )
        live = np.zeros(w, dtype=np.bool_)
        for l in range(w):
            b = b0 + l
            live[l] = lengths[b] >= 2 and math.isfinite(log_lik[b]) and not lossy[b]
        tri_c = np.zeros((K, 1))
        for attempt in range(2):  # a lane flagged by the backward: drop it, redo
            bad = _lanes_backward_chunk(
                lo_c,
                pr_c,
                sh_c,
                lengths,
                b0,
                order,
                end2_pairs[g],
                pair_i,
                pair_j,
                dst,
                a_src[g],
                src_ptr,
                tiny,
                fwd,
                rescale,
                back_at,
                live,
                False,
                gamma_out,
                pair_out,
                tri_c,
                first_c[c],
                last_c[c],
            )
            if not bad.any():
                break
            for l in range(w):
                if bad[l]:
                    lossy[b0 + l] = True
                    live[l] = False
            tri_c[:, :] = 0.0
            first_c[c, :, :] = 0.0
            last_c[c, :, :] = 0.0
            for l in range(w):
                gamma_out[b0 + l, :, :] = 0.0
        for r in range(K):
            tri_out[c, r] = tri_c[r, 0]


def lanes_serve(log_obs: torch.Tensor) -> bool:
    """Whether ``inference.expected_counts`` takes the lane kernel for this batch (numba, a
    CPU batch of at least ``LANES // 4`` sequences and two frames): the models
    ``expected_counts_many`` can run together."""
    return (
        kernels.HAVE_NUMBA
        and log_obs.device.type == "cpu"
        and not (torch.is_grad_enabled() and log_obs.requires_grad)
        and log_obs.dim() == 3
        and log_obs.shape[0] >= LANES // 4
        and log_obs.shape[1] >= 2
    )


def structure_key(s: PairStructure) -> tuple:
    """Structures with equal keys share every index table of the pair chart."""
    return (s.n_states, s.pairs.cpu().numpy().tobytes(), s.triples.cpu().numpy().tobytes())


@torch.no_grad()
def expected_counts_many(
    params: Sequence[HMM2Params], log_obs: Sequence[torch.Tensor], lengths: Sequence[torch.Tensor]
) -> list[ExpectedCounts]:
    """``inference.expected_counts`` of several models, each on its own batch ``log_obs[g]
    (B_g, T_g, N)`` with ``lengths[g] (B_g,)``, in one lane kernel call. Every model must have
    the pair structure of the first (``structure_key``) and a batch the lane kernel serves
    (``lanes_serve``), all batches of one dtype. Equal to calling ``expected_counts`` model by
    model."""
    G = len(params)
    if not (G == len(log_obs) == len(lengths)) or G == 0:
        raise ValueError("params: expected one or more models, as many as log_obs and lengths")
    key = structure_key(params[0].structure)
    for g in range(G):
        if structure_key(params[g].structure) != key:
            raise ValueError(f"params[{g}]: expected the pair structure of params[0]")
        if not lanes_serve(log_obs[g]) or log_obs[g].dtype != log_obs[0].dtype:
            raise ValueError(
                f"log_obs[{g}]: expected a CPU batch of at least {LANES // 4} sequences and two frames, "
                f"of log_obs[0]'s dtype, got shape {tuple(log_obs[g].shape)} {log_obs[g].dtype}"
            )
    tables = [inference._tables(p) for p in params]
    tb = tables[0]
    W = LANES
    N = log_obs[0].shape[2]
    P, K = tb.pair_i.shape[0], tb.dst.shape[0]
    T = max(int(lo.shape[1]) for lo in log_obs)
    orders, sorted_lens, chunks = [], [], []
    for g in range(G):
        order, lens_sorted = inference._length_order(lengths[g])
        orders.append(order.numpy().astype(np.int64))
        sorted_lens.append(lens_sorted)
        chunks.append(lens_sorted.shape[0] // W)
    first_chunk = np.concatenate([[0], np.cumsum(chunks)]).astype(np.int64)
    C = int(first_chunk[-1])
    lens_all = np.concatenate(sorted_lens)
    chunk_model = np.repeat(np.arange(G, dtype=np.int64), chunks)
    by_length = np.argsort(lens_all.reshape(C, W).max(1), kind="stable").astype(np.int64)
    dtype = log_obs[0].dtype
    stacked = torch.zeros(C * W, T, N, dtype=dtype)
    for g in range(G):
        B, T_g = log_obs[g].shape[:2]
        b0 = int(first_chunk[g]) * W
        stacked[b0 : b0 + B, :T_g] = log_obs[g].detach()[torch.from_numpy(orders[g])]
    obs = stacked.numpy()
    ll_s = np.full(C * W, -np.inf)
    lossy_s = np.zeros(C * W, dtype=np.bool_)
    gamma_s = np.zeros((C * W, T, N), dtype=obs.dtype)
    tri_c = np.zeros((C, K))
    first_c = np.zeros((C, P, W))
    last_c = np.zeros((C, P, W))

    def rows(name: str) -> np.ndarray:
        return np.ascontiguousarray(np.stack([getattr(t, name) for t in tables]))

    # parallel only when a core is free (a parallel region on busy cores waits for its slowest thread)
    run = density_kernels.launch_robust(posteriors_lanes_many, 3.0 * float(lens_all.sum()) * K, C)
    run(
        obs,
        lens_all,
        by_length,
        chunk_model,
        rows("log_start"),
        rows("log_end1"),
        rows("t1_pairs"),
        rows("end2_pairs"),
        tb.pair_i,
        tb.pair_j,
        tb.src_by_dst,
        rows("a_by_dst"),
        tb.dst_ptr,
        tb.dst,
        rows("a_src"),
        tb.src_ptr,
        np.array([t.growth for t in tables]),
        kernels.LAYOUT_TINY,
        ll_s,
        lossy_s,
        gamma_s,
        tri_c,
        first_c,
        last_c,
    )
    return [
        _counts_of_model(
            params[g],
            tables[g],
            log_obs[g],
            lengths[g],
            orders[g],
            slice(int(first_chunk[g]), int(first_chunk[g + 1])),
            ll_s,
            lossy_s,
            gamma_s,
            tri_c,
            first_c,
            last_c,
        )
        for g in range(G)
    ]


def _counts_of_model(params, tb, log_obs, lengths, o, chunks: slice, ll_s, lossy_s, gamma_s, tri_c, first_c, last_c):
    """One model's share of the joint call, in its sequences' order, finished as
    ``inference._lanes_fb`` and ``expected_counts`` finish theirs."""
    W = LANES
    B, T, N = log_obs.shape
    lanes = slice(chunks.start * W, chunks.stop * W)
    C = chunks.stop - chunks.start

    def unsort(a_c):  # (C, ..., W) lanes -> (B, ...) in the original order
        lanes_ = np.moveaxis(a_c, -1, 1).reshape(C * W, *a_c.shape[1:-1])[:B]
        out = np.empty_like(lanes_)
        out[o] = lanes_
        return out

    ll, lossy = np.empty(B), np.zeros(B, dtype=np.bool_)
    ll[o], lossy[o] = ll_s[lanes][:B], lossy_s[lanes][:B]
    gamma = np.empty((B, T, N), dtype=gamma_s.dtype)
    gamma[o] = gamma_s[lanes][:B, :T]
    first, last = unsort(first_c[chunks]), unsort(last_c[chunks])
    tri = tri_c[chunks].sum(0)
    lens = inference._np(lengths, np.int64)
    one = (lens == 1) & np.isfinite(ll)
    if one.any():
        obs0 = log_obs[torch.from_numpy(one), 0].detach().cpu().numpy()
        gamma[one, 0] = inference._one_frame_posteriors(obs0, tb.log_start, tb.log_end1)
    if lossy.any():  # the bound may matter: these sequences through the exact kernels
        idx = np.flatnonzero(lossy)
        ex = inference._exact_fb(tb, log_obs[torch.from_numpy(idx)], lens[idx])
        ll[idx], gamma[idx], first[idx], last[idx] = ex.log_lik, ex.gamma, ex.first, ex.last
        tri = tri + ex.tri[np.isfinite(ex.log_lik)].sum(0)
    good = np.isfinite(ll)
    g0 = gamma[:, 0][good]
    f64 = dict(dtype=torch.float64)
    return ExpectedCounts(
        torch.from_numpy(ll).to(log_obs.dtype),
        torch.from_numpy(gamma).to(log_obs.dtype),
        torch.from_numpy(g0.sum(0)).to(**f64),
        torch.from_numpy(first[good].sum(0)).to(**f64),
        torch.from_numpy(tri).to(**f64),
        torch.from_numpy(g0[lens[good] == 1].sum(0)).to(**f64),
        torch.from_numpy(last[good].sum(0)).to(**f64),
        params.structure,
    )


# ---------------------------------------------------------------------------------------
# Weighted moments of several mixtures: ``density_kernels.mixture_moments`` (its serial
# twin, so each mixture's sums are those of its own serial call) with the mixtures shared out
# over the threads.

_moments_serial = density_kernels.mixture_moments.serial


@_jit
def mixture_moments_many(xs, center, state_weights, resps, n_parts, full, s0, s1, s2):
    """``density_kernels.mixture_moments`` of G mixtures, one per thread at a time: xs[g]
    (F_g, D), state_weights[g] (F_g, N), resps[g] (F_g, N, M) or no rows (typed lists),
    n_parts (G,) each mixture's accumulators; adds s0[g] (K,), s1[g] (K, D), s2[g] (K, D, E)."""
    n = len(xs)
    for g in _prange(n):
        # the parallel loop's index is unsigned; a typed list takes a signed one (g < n: exact)
        i = np.int64(g)
        _moments_serial(xs[i], center, state_weights[i], resps[i], n_parts[i], full, s0[i], s1[i], s2[i])


def mixture_statistics_many(
    xs: Sequence[np.ndarray], state_weights: Sequence[np.ndarray], resps: Sequence[np.ndarray | None], full: bool
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``density_kernels.mixture_statistics`` (raw moments, center 0) of several mixtures of
    one shape (features D, states N, components M, frames' dtype), each on its own frames
    ``xs[g] (F_g, D)`` with state weights (F_g, N) and responsibilities (F_g, N, M) or None,
    in one call: the mixtures over the threads, each mixture's sums in its own serial pass."""
    from numba.typed import List

    G = len(xs)
    D = xs[0].shape[1]
    N = state_weights[0].shape[1]
    M = 1 if resps[0] is None else resps[0].shape[2]
    K = N * M
    E = D if full else 1
    s0, s1, s2 = np.zeros((G, K)), np.zeros((G, K, D)), np.zeros((G, K, D, E))
    empty = np.zeros((0, N, 1), dtype=np.float64)
    frames = List([np.ascontiguousarray(x) for x in xs])
    weights = List([np.ascontiguousarray(w) for w in state_weights])
    within = List([empty if r is None else np.ascontiguousarray(r, dtype=np.float64) for r in resps])
    n_parts = np.array([max(1, min(16, x.shape[0] // 2048)) for x in xs], dtype=np.int64)
    work = sum(float(x.shape[0]) for x in xs) * K * D * ((D + 1) / 2 if full else 1)
    run = density_kernels.launch_robust(mixture_moments_many, work, G, density_kernels.MOMENTS_PARALLEL_WORK)
    run(frames, np.zeros(D), weights, within, n_parts, full, s0, s1, s2)
    return [(s0[g], s1[g], s2[g]) for g in range(G)]
