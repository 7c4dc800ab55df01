"""Fused CPU time loops (numba) for the HMM2 recursions over the pair chart.

Every kernel runs a whole time loop on the structure's CSR tables (cost grows with the allowed
triples K) in float64 whatever the input dtype, and computes what ``hmm2torch.inference``'s
torch recursion computes; ``inference`` picks them for CPU tensors when no gradient is needed.

- ``forward_exact`` / ``posteriors_log``: one sequence per thread, every destination (forward)
  or source (backward) pair a logsumexp shifted by its own maximum, the charts shifted per
  frame and every frame's posteriors normalised by their own sum: exact on any dynamic range.
- ``forward_log_lanes`` / ``posteriors_lanes`` / ``viterbi_lanes``: the batch as the SIMD
  axis (``LANES`` sequences per chunk, one chunk per thread). The forward holds a mantissa
  chart and carries a rigorous bound on anything it flushes, the forward-backward adds a scaled
  backward with its own bound; sequences whose bound may matter are recomputed exactly.
- ``viterbi``: one sequence per thread, for small batches. ``forward_scaled``: the classic
  scaled-probability forward, kept for comparison.
- ``forward_single``: the likelihood of few sequences (one per thread) as a mantissa chart
  over the pairs that carry mass, the decayed pairs kept as per-pair log bounds; a sequence
  whose bound may matter is flagged and recomputed by ``forward_exact``.
- ``forward_backward_tasks`` / ``backward_exact`` / ``combine_blocks``: the forward-backward
  of few sequences on two cores: the exact forward and the exact backward as two concurrent
  tasks, then the posteriors from both charts in time blocks.
- ``gaussian_*``: Gaussian log-densities (the emissions' CPU path), defined in
  ``density_kernels`` and re-exported here.

Every parallel kernel has a serial twin (``kernel.serial``); ``launch`` picks it for small
work, where waking the other threads costs more than it saves.
"""

from __future__ import annotations

import math

import numpy as np

from .density_kernels import EXP_FLUSH, _exp_nonpos
from .density_kernels import gaussian_diag_logprob, gaussian_full_lanes, gaussian_quad  # noqa: F401

from .numba_jit import HAVE_NUMBA, SERIAL_WORK, launch  # noqa: F401  (re-exported: callers use kernels.launch)
from .numba_jit import jit as _jit
from .numba_jit import jit_serial as _jit_serial
from .numba_jit import prange as _prange

NEG_INF = -np.inf
FLUSH = -690.0  # exp(FLUSH) ~ 1e-300: the fast kernels flush below this (and then say so)


@_jit_serial
def first_bad_frame(log_obs, lengths):
    """(b, t) of the first frame within its sequence's length whose emission log-densities
    hold a NaN or +inf, or are -inf for every state; (-1, -1) if none. One pass, no
    temporaries (log_obs (B, T, N), lengths (B,))."""
    B, T, N = log_obs.shape
    for b in range(B):
        for t in range(min(lengths[b], T)):
            all_neg_inf = True
            for j in range(N):
                v = log_obs[b, t, j]
                if v != v or v == np.inf:
                    return b, t
                if v != NEG_INF:
                    all_neg_inf = False
            if all_neg_inf:
                return b, t
    return -1, -1


@_jit_serial
def _lse(v):
    m = NEG_INF
    for x in v:
        if x > m:
            m = x
    if m == NEG_INF:
        return NEG_INF
    s = 0.0
    for x in v:
        s += math.exp(x - m)
    return math.log(s) + m


@_jit_serial
def _best_single_frame(a0, log_end1, states, b):
    """Viterbi of a one-frame sequence: writes the best state into states[b, 0] (if any) and
    returns its score."""
    best = NEG_INF
    arg = -1
    for i in range(a0.shape[0]):
        v = a0[i] + log_end1[i]
        if v > best:
            best = v
            arg = i
    if arg >= 0:
        states[b, 0] = arg
    return best


@_jit_serial
def _frame_max(v):
    """Largest entry of v, 0.0 when none is finite (a shift that leaves -inf alone)."""
    m = NEG_INF
    for x in v:
        if x > m:
            m = x
    return m if math.isfinite(m) else 0.0


@_jit
def forward_exact(
    log_obs,
    lengths,
    todo,
    log_start,
    log_end1,
    t1_pairs,
    end2_pairs,
    pair_i,
    pair_j,
    src_by_dst,
    log_a_by_dst,
    dst_ptr,
    alpha,
    offset,
    store,
):
    """Exact log-semiring forward, one sequence per thread: every destination pair is a
    logsumexp shifted by its own maximum (K exps a frame), so nothing is ever dropped however
    wide the chart's dynamic range (long forced alignments). Each frame's emissions are taken
    relative to the frame's best one and the chart is shifted to a maximum of 0, the shifts
    summed in a float64 offset, so the chart keeps full relative precision whatever the
    magnitude of the log-likelihood. Only sequences with ``todo[b]`` are computed. With
    ``store``: alpha (B,T,P) the shifted chart of frames >= 1 and offset (B,T), log alpha_t =
    alpha[b, t] + offset[b, t]. Returns log_lik (B,) and alpha0 (B,N)."""
    B, T, N = log_obs.shape
    P = pair_i.shape[0]
    log_lik = np.full(B, NEG_INF)
    alpha0 = np.full((B, N), NEG_INF)
    for b in _prange(B):
        if not todo[b]:
            continue
        L = lengths[b]
        for i in range(N):
            alpha0[b, i] = log_start[i] + log_obs[b, 0, i]
        if L == 1:
            log_lik[b] = _lse(alpha0[b] + log_end1)
            continue
        lv = np.empty(P)
        new = np.empty(P)
        lo = np.empty(N)
        a0 = np.empty(N)
        for k in range(N):
            lo[k] = log_obs[b, 0, k]
        o = _frame_max(lo)
        for i in range(N):
            a0[i] = log_start[i] + (lo[i] - o)
        m0 = _frame_max(a0)
        off = o + m0
        for k in range(N):
            lo[k] = log_obs[b, 1, k]
        o = _frame_max(lo)
        for p in range(P):
            lv[p] = (a0[pair_i[p]] - m0) + t1_pairs[p] + (lo[pair_j[p]] - o)
        m = _frame_max(lv)
        for p in range(P):
            lv[p] -= m
        off += o + m
        if store:
            alpha[b, 1, :] = lv
            offset[b, 1] = off
        for t in range(2, L):
            for k in range(N):
                lo[k] = log_obs[b, t, k]
            o = _frame_max(lo)
            top = NEG_INF
            for q in range(P):
                m = NEG_INF
                for r in range(dst_ptr[q], dst_ptr[q + 1]):
                    v = lv[src_by_dst[r]] + log_a_by_dst[r]
                    if v > m:
                        m = v
                if m == NEG_INF:
                    new[q] = NEG_INF
                    continue
                acc = 0.0
                for r in range(dst_ptr[q], dst_ptr[q + 1]):
                    acc += math.exp(lv[src_by_dst[r]] + log_a_by_dst[r] - m)
                v = m + math.log(acc) + (lo[pair_j[q]] - o)
                new[q] = v
                if v > top:
                    top = v
            if not math.isfinite(top):
                top = 0.0
            for q in range(P):
                new[q] -= top
            off += o + top
            lv, new = new, lv
            if store:
                alpha[b, t, :] = lv
                offset[b, t] = off
        log_lik[b] = _lse(lv + end2_pairs) + off
    return log_lik, alpha0


@_jit
def forward_scaled(
    obs_prob, obs_shift, lengths, start, end1, t1_pairs, end2_pairs, pair_i, pair_j, src_by_dst, a_by_dst, dst_ptr
):
    """Scaled-probability forward. obs_prob (B,T,N) = exp(log_obs - obs_shift[..., None]);
    the chart is renormalised every frame and the log scales are summed. Returns log_lik (B,)."""
    B, T, N = obs_prob.shape
    P = pair_i.shape[0]
    log_lik = np.empty(B)
    for b in _prange(B):
        L = lengths[b]
        a0 = np.empty(N)
        s = 0.0
        for i in range(N):
            a0[i] = start[i] * obs_prob[b, 0, i]
            s += a0[i]
        if s <= 1e-300:
            log_lik[b] = NEG_INF
            continue
        log_scale = math.log(s) + obs_shift[b, 0]
        inv = 1.0 / s
        for i in range(N):
            a0[i] *= inv
        if L == 1:
            tot = 0.0
            for i in range(N):
                tot += a0[i] * end1[i]
            log_lik[b] = math.log(tot) + log_scale if tot > 0 else NEG_INF
            continue
        chart = np.empty(P)
        new = np.empty(P)
        s = 0.0
        for p in range(P):
            chart[p] = a0[pair_i[p]] * t1_pairs[p] * obs_prob[b, 1, pair_j[p]]
            s += chart[p]
        log_scale += obs_shift[b, 1]
        dead = False
        for t in range(2, L):
            if s <= 1e-300:
                dead = True
                break
            inv = 1.0 / s
            log_scale += math.log(s) + obs_shift[b, t]
            s = 0.0
            for q in range(P):
                acc = 0.0
                for r in range(dst_ptr[q], dst_ptr[q + 1]):
                    acc += chart[src_by_dst[r]] * a_by_dst[r]
                v = acc * inv * obs_prob[b, t, pair_j[q]]
                if v < 1e-300:
                    v = 0.0
                new[q] = v
                s += v
            chart, new = new, chart
        tot = 0.0
        for p in range(P):
            tot += chart[p] * end2_pairs[p]
        log_lik[b] = math.log(tot) + log_scale if (tot > 0 and not dead) else NEG_INF
    return log_lik


@_jit
def posteriors_log(
    log_obs, lengths, log_lik, alpha, end2_pairs, pair_i, pair_j, dst, log_a, src_ptr, gamma, pair_post, tri
):
    """Exact log-space backward pass fused with the posteriors, from the per-frame shifted
    forward chart ``alpha (B,T,P)`` of ``forward_exact``; each source pair's beta is a
    logsumexp shifted by its own maximum and the backward chart is shifted to a maximum of 0
    every frame. Every frame's pair and triple posteriors are normalised by their own sum
    (p(x) in exact arithmetic), so no offset and no log-likelihood enters them: exact on any
    dynamic range. Writes gamma (B,T,N), pair_post (B,T,P), tri (B,K) (zero-initialised by
    the caller); sequences of one frame or of non-finite log_lik are left at zero."""
    B, T, N = log_obs.shape
    P = pair_i.shape[0]
    K = dst.shape[0]
    for b in _prange(B):
        L = lengths[b]
        ll = log_lik[b]
        if L == 1 or not math.isfinite(ll):
            continue
        beta = end2_pairs.copy()
        m = _frame_max(beta)
        for p in range(P):
            beta[p] -= m
        beta_new = np.empty(P)
        joint = np.empty(P)
        w = np.empty(P)
        lo = np.empty(N)
        e = np.empty(K)
        m_src = np.empty(P)
        for t in range(L - 1, 0, -1):
            for p in range(P):
                joint[p] = alpha[b, t, p] + beta[p]
            m = _frame_max(joint)
            s = 0.0
            for p in range(P):
                joint[p] = math.exp(joint[p] - m)
                s += joint[p]
            inv = 1.0 / s if s > 0.0 else 0.0
            for p in range(P):
                pp = joint[p] * inv
                pair_post[b, t, p] = pp
                gamma[b, t, pair_j[p]] += pp
            if t < 2:
                break
            for k in range(N):
                lo[k] = log_obs[b, t, k]
            o = _frame_max(lo)
            for q in range(P):
                w[q] = (lo[pair_j[q]] - o) + beta[q]
            for p in range(P):
                mp = NEG_INF
                for r in range(src_ptr[p], src_ptr[p + 1]):
                    v = log_a[r] + w[dst[r]]
                    if v > mp:
                        mp = v
                m_src[p] = mp
                if mp == NEG_INF:
                    beta_new[p] = NEG_INF
                    for r in range(src_ptr[p], src_ptr[p + 1]):
                        e[r] = 0.0
                    continue
                acc = 0.0
                for r in range(src_ptr[p], src_ptr[p + 1]):
                    x = math.exp(log_a[r] + w[dst[r]] - mp)
                    e[r] = x
                    acc += x
                beta_new[p] = mp + math.log(acc)
            # the frame's triple posteriors sum to the pair posteriors of frame t - 1
            for p in range(P):
                joint[p] = alpha[b, t - 1, p] + beta_new[p]
            z = _lse(joint)
            if math.isfinite(z):
                for p in range(P):
                    ap = alpha[b, t - 1, p]
                    if ap == NEG_INF or m_src[p] == NEG_INF:
                        continue
                    c = math.exp(ap + m_src[p] - z)
                    for r in range(src_ptr[p], src_ptr[p + 1]):
                        tri[b, r] += e[r] * c
            m = _frame_max(beta_new)
            for p in range(P):
                beta[p] = beta_new[p] - m
        for p in range(P):
            gamma[b, 0, pair_i[p]] += pair_post[b, 1, p]


@_jit
def viterbi(
    log_obs,
    lengths,
    log_start,
    log_end1,
    t1_pairs,
    end2_pairs,
    pair_i,
    pair_j,
    src_by_dst,
    log_a_by_dst,
    dst_ptr,
    states,
):
    """Max-product recursion with back-pointers and traceback, one sequence per thread (for
    small batches, where the lane kernel would run mostly empty lanes). Writes states (B,T)
    (caller fills -1). Returns the best path's log probability (B,)."""
    B, T, N = log_obs.shape
    P = pair_i.shape[0]
    score = np.empty(B)
    for b in _prange(B):
        L = lengths[b]
        a0 = np.empty(N)
        for i in range(N):
            a0[i] = log_start[i] + log_obs[b, 0, i]
        if L == 1:
            score[b] = _best_single_frame(a0, log_end1, states, b)
            continue
        bp = np.empty((L, P), dtype=np.int32)
        chart = np.empty(P)
        new = np.empty(P)
        for p in range(P):
            chart[p] = a0[pair_i[p]] + t1_pairs[p] + log_obs[b, 1, pair_j[p]]
        for t in range(2, L):
            for q in range(P):
                best = NEG_INF
                arg = -1
                for r in range(dst_ptr[q], dst_ptr[q + 1]):
                    v = chart[src_by_dst[r]] + log_a_by_dst[r]
                    if v > best:
                        best = v
                        arg = src_by_dst[r]
                new[q] = best + log_obs[b, t, pair_j[q]]
                bp[t, q] = arg
            chart, new = new, chart
        best = NEG_INF
        cur = -1
        for p in range(P):
            v = chart[p] + end2_pairs[p]
            if v > best:
                best = v
                cur = p
        score[b] = best
        if cur < 0:
            continue
        states[b, L - 1] = pair_j[cur]
        states[b, L - 2] = pair_i[cur]
        for t in range(L - 1, 1, -1):
            cur = bp[t, cur]
            states[b, t - 2] = pair_i[cur]
    return score


# ---------------------------------------------------------------------------------------
# Lane kernels: the same recursions with the batch as the innermost (SIMD) axis. Sequences
# are processed LANES at a time (one chunk per thread); every per-triple update is a
# contiguous loop over the lanes, which LLVM vectorises. Each thread lays its chunk out
# lane-major, (T, N, LANES), from log_obs (B, T, N) as it is, up to the chunk's longest sequence;
# the batch is padded to a multiple of LANES (padding lanes have length 0, never read back).
# Lanes past their own length keep running on padding and are simply ignored.

LANES = 32


@_jit_serial
def _exp_shifted_column(lv, m, e, l):
    """e[:, l] = exp(lv - m), entries below exp(FLUSH) set to zero; returns how many finite
    entries were flushed."""
    n = 0
    for p in range(lv.shape[0]):
        d = lv[p] - m
        if d > FLUSH:
            e[p, l] = math.exp(d)
        else:
            e[p, l] = 0.0
            if lv[p] > NEG_INF:
                n += 1
    return n


@_jit_serial(inline="always")
def _alternate(j, n_groups):
    """The lane group (chunk of LANES lanes) the j-th step of a lane kernel's loop over n_groups
    takes: j // 2 from the front of the length order for even j, from its back for odd j, so
    that each thread's contiguous share of the loop holds as many long groups as short ones."""
    return j // 2 if j % 2 == 0 else n_groups - 1 - j // 2


@_jit_serial(inline="always")
def _group_span(c, lengths):
    """Lane group c of lengths (C * LANES,): its first lane c * LANES and its longest lane's
    length (0: padding lanes only)."""
    b0 = c * LANES
    l_max = 0
    for l in range(LANES):
        if lengths[b0 + l] > l_max:
            l_max = lengths[b0 + l]
    return b0, l_max


@_jit_serial(inline="always")
def _group_log_obs(log_obs, order, b0, l_max):
    """The lane group starting at lane b0 laid out by ``_lanes_log_obs``: lo_c (Tc, N, LANES)
    for Tc = min(T, max(l_max, 2)) frames of log_obs (B, T, N)."""
    lo_c = np.empty((min(log_obs.shape[1], max(l_max, 2)), log_obs.shape[2], LANES))
    _lanes_log_obs(log_obs, order, b0, lo_c)
    return lo_c


@_jit_serial(inline="always")
def _group_layout(log_obs, order, b0, l_max):
    """The lane group starting at lane b0 laid out by ``_lanes_layout``: (lo_c, pr_c, sh_c),
    (Tc, N, LANES), (Tc, N, LANES) and (Tc, LANES) for Tc = min(T, max(l_max, 2)) frames of
    log_obs (B, T, N)."""
    n_t = min(log_obs.shape[1], max(l_max, 2))
    N = log_obs.shape[2]
    lo_c = np.empty((n_t, N, LANES))
    pr_c = np.empty((n_t, N, LANES))
    sh_c = np.empty((n_t, LANES))
    _lanes_layout(log_obs, order, b0, lo_c, pr_c, sh_c)
    return lo_c, pr_c, sh_c


@_jit_serial(inline="always")
def _group_charts(l_max, P):
    """The lane forward's stored charts of a group whose longest lane has l_max frames, for its
    backward: fwd (L, P, LANES) mantissas, rescale (L, LANES) zeros and back_at (L, LANES)
    False, L = max(l_max, 2)."""
    n = max(l_max, 2)
    return np.empty((n, P, LANES)), np.zeros((n, LANES)), np.zeros((n, LANES), dtype=np.bool_)


@_jit
def forward_log_lanes(
    log_obs,
    lengths,
    order,
    log_start,
    log_end1,
    t1_pairs,
    end2_pairs,
    pair_i,
    pair_j,
    src_by_dst,
    a_by_dst,
    dst_ptr,
    growth,
    tiny,
    lossy,
):
    """Log-semiring forward likelihood, lane-vectorised: for each chunk of LANES sequences
    (one chunk per thread) the chunk's frames laid out lane-major (``_lanes_layout``, from
    log_obs (B, T, N) as it is, up to the chunk's longest sequence), then the lane forward.
    lengths (C * LANES,) sorted lane lengths (0 for padding lanes), lane b holding sequence
    ``order[b]`` (b < B); ``tiny``: emission ratios below it count as lost (``LAYOUT_TINY``).
    Returns log_lik (C * LANES,) per lane and sets ``lossy[b]`` (per lane; caller zero-fills)
    where the result may differ from the exact one by more than 1e-12 relative; the caller
    recomputes those with ``forward_exact``.

    The chart is a float64 mantissa (max 1) times exp(log_scale); each frame multiplies in the
    pre-exponentiated emissions (exp(log_obs - best emission of the frame), float64), so a
    frame costs K multiply-adds per lane and no exp or log. A frame whose largest entry falls
    below 1e-10 is redone in per-pair log arithmetic; the last frame and the end weights are
    combined in log space. Entries below 1e-300 of the frame's largest are flushed to zero, and
    their mass is carried as a bound: under the transitions (rows sum to <= ``growth``) and
    emissions (<= 1 in the shifted scale) the flushed mass's descendants can grow by at most
    ``growth`` a frame while the kept chart is renormalised by its own largest entry, so
    ``flushed`` (relative to the kept maximum) is updated as flushed * growth / top; at the end
    it bounds the error of the returned likelihood."""
    B, T, N = log_obs.shape
    w = LANES
    n_chunks = lengths.shape[0] // w
    log_lik = np.full(n_chunks * w, NEG_INF)
    no_chart = np.empty((1, 1, w))
    no_rescale = np.empty((1, w))
    no_back = np.empty((1, w), dtype=np.bool_)
    for j in _prange(n_chunks):
        b0, l_max = _group_span(_alternate(j, n_chunks), lengths)
        if l_max == 0:
            continue
        lo_c, pr_c, sh_c = _group_layout(log_obs, order, b0, l_max)
        _lanes_forward_chunk(
            lo_c,
            pr_c,
            sh_c,
            lengths,
            b0,
            log_start,
            log_end1,
            t1_pairs,
            end2_pairs,
            pair_i,
            pair_j,
            src_by_dst,
            a_by_dst,
            dst_ptr,
            growth,
            tiny,
            log_lik,
            lossy,
            False,
            no_chart,
            no_rescale,
            no_back,
        )
    return log_lik


@_jit_serial
def _lanes_log_obs(log_obs, order, b0, lo_c):
    """lo_c (Tc, N, W) float64 = the first Tc frames of log_obs (B, T, N), lane l holding
    sequence ``order[b0 + l]``; padding lanes (beyond B) get zeros."""
    B = log_obs.shape[0]
    Tc, N, w = lo_c.shape
    for l in range(w):
        i = b0 + l
        if i >= B:
            for t in range(Tc):
                for k in range(N):
                    lo_c[t, k, l] = 0.0
            continue
        b = order[i]
        for t in range(Tc):
            for k in range(N):
                lo_c[t, k, l] = log_obs[b, t, k]


@_jit
def viterbi_lanes(
    log_obs,
    lengths,
    order,
    log_start,
    log_end1,
    t1_pairs,
    end2_pairs,
    pair_i,
    pair_j,
    src_by_dst,
    log_a_by_dst,
    dst_ptr,
    states,
):
    """Max-product recursion, lane-vectorised, with back-pointers and traceback: for each
    chunk of LANES sequences (one chunk per thread) the chunk's log-densities laid out
    lane-major from log_obs (B, T, N) (``_lanes_log_obs``), then the recursion.
    lengths (C * LANES,) sorted lane lengths (0 for padding lanes), lane b holding sequence
    ``order[b]`` (b < B). Writes states (B, T) of each sequence (caller fills -1); returns
    scores (B,). Ties go to the first source in destination order."""
    B, T, N = log_obs.shape
    w = LANES
    n_chunks = lengths.shape[0] // w
    P = pair_i.shape[0]
    score = np.full(B, NEG_INF)
    for j in _prange(n_chunks):
        b0, l_max = _group_span(_alternate(j, n_chunks), lengths)
        if l_max == 0:
            continue
        lo_c = _group_log_obs(log_obs, order, b0, l_max)
        chart = np.full((P, w), NEG_INF)
        new = np.empty((P, w))
        bp = np.empty((max(l_max, 2), P, w), dtype=np.int32)
        best_v = np.empty(w)
        best_s = np.empty(w, dtype=np.int32)
        a0 = np.empty(N)
        for l in range(w):
            if b0 + l >= B:
                continue
            b = order[b0 + l]
            L = lengths[b0 + l]
            if L == 0:
                continue
            for i in range(N):
                a0[i] = log_start[i] + lo_c[0, i, l]
            if L == 1:
                score[b] = _best_single_frame(a0, log_end1, states, b)
                continue
            for p in range(P):
                chart[p, l] = a0[pair_i[p]] + t1_pairs[p] + lo_c[1, pair_j[p], l]
        for t in range(1, l_max):
            if t >= 2:
                for q in range(P):
                    for l in range(w):
                        best_v[l] = NEG_INF
                        best_s[l] = -1
                    for r in range(dst_ptr[q], dst_ptr[q + 1]):
                        s = src_by_dst[r]
                        s32 = np.int32(s)
                        la = log_a_by_dst[r]
                        for l in range(w):  # branch-free, so that the lanes vectorise
                            v = chart[s, l] + la
                            better = v > best_v[l]
                            best_v[l] = v if better else best_v[l]
                            best_s[l] = s32 if better else best_s[l]
                    k = pair_j[q]
                    for l in range(w):
                        new[q, l] = best_v[l] + lo_c[t, k, l]
                        bp[t, q, l] = best_s[l]
                chart, new = new, chart
            for l in range(w):  # lanes ending at this frame: traceback
                if b0 + l >= B:
                    continue
                L = lengths[b0 + l]
                if t != L - 1:
                    continue
                b = order[b0 + l]
                best = NEG_INF
                cur = -1
                for p in range(P):
                    v = chart[p, l] + end2_pairs[p]
                    if v > best:
                        best = v
                        cur = p
                score[b] = best
                if cur < 0:
                    continue
                states[b, L - 1] = pair_j[cur]
                states[b, L - 2] = pair_i[cur]
                for tt in range(L - 1, 1, -1):
                    cur = bp[tt, cur, l]
                    states[b, tt - 2] = pair_i[cur]
    return score


# ---------------------------------------------------------------------------------------
# Lane forward-backward: the lane forward above, storing every frame's mantissa chart, then a
# scaled backward over the same lanes that accumulates the posteriors' sufficient statistics.
# Every frame's pair and triple posteriors are normalised by their own sum, so neither pass
# needs a log offset; what either pass flushes is bounded rigorously and a lane whose bound may
# reach 1e-12 of the posteriors is flagged for the exact kernels.

_FB_FASTMATH = {"reassoc", "contract", "nsz", "arcp"}  # lets LLVM vectorise the lane sums;
# no nnan / ninf: -inf stays meaningful
_LOSSY_BOUND = 1e-12
# The smallest emission ratio ``_lanes_layout`` keeps (its exp returns 0 at and below
# exp(EXP_FLUSH)): the lane forward-backward counts smaller ratios as lost with this bound.
LAYOUT_TINY = math.exp(EXP_FLUSH) * (1.0 + 1e-9)


@_jit_serial
def _lanes_layout(log_obs, order, b0, lo_c, pr_c, sh_c):
    """One chunk of lanes laid out from log_obs (B, T, N) as the lane kernels read it, lane l
    holding sequence ``order[b0 + l]``: lo_c (Tc, N, W) = log_obs (float64), sh_c (Tc, W) =
    each frame's best emission (0 if none is finite) and pr_c (Tc, N, W) = exp(log_obs - sh)
    (0 at and below exp(EXP_FLUSH)), for the first Tc frames. Padding lanes (beyond B) get
    zeros (ratios 1)."""
    B = log_obs.shape[0]
    Tc, N, w = lo_c.shape
    for l in range(w):
        i = b0 + l
        if i >= B:
            for t in range(Tc):
                sh_c[t, l] = 0.0
                for k in range(N):
                    lo_c[t, k, l] = 0.0
            continue
        b = order[i]
        for t in range(Tc):
            m = NEG_INF
            for k in range(N):
                v = log_obs[b, t, k]
                lo_c[t, k, l] = v
                if v > m:
                    m = v
            if not math.isfinite(m):
                m = 0.0
            sh_c[t, l] = m
    for t in range(Tc):
        for k in range(N):
            for l in range(w):
                pr_c[t, k, l] = _exp_nonpos(lo_c[t, k, l] - sh_c[t, l])


@_jit_serial
def _lanes_forward_chunk_at(
    lo_c,
    pr_c,
    sh_c,
    lengths,
    b0,
    log_start,
    log_end1,
    t1_pairs,
    end2_pairs,
    pair_i,
    pair_j,
    src_by_dst,
    a_by_dst,
    dst_ptr,
    growth,
    tiny,
    log_lik,
    lossy,
    store,
    fwd,
    rescale,
    back_at,
    start_vec,
    has_start,
    end_log,
    has_end,
):
    """One chunk of ``forward_log_lanes`` (same arithmetic and bounds; see there), with
    optional per-lane boundary messages (lane b = b0 + l): a lane with ``has_start[b]`` takes
    start_vec[b] (P,) as its chart of frame 1 (a mantissa, max 1; frame 0 unused), and one with
    ``has_end[b]`` ends on the log weights end_log[b] (P,) instead of ``end2_pairs``. With
    ``store``: fwd (T, P, W) the mantissa chart of every frame >= 1 (max 1, flushed entries 0),
    rescale (T, W) = fwd[t] / chart(t) computed from fwd[t-1] for t >= 2 (0 where back_at) and back_at (T, W)
    the frames redone in log arithmetic; lanes also get their last frame's chart, and a
    two-frame lane a bound check of its flushes."""
    T, N, w = lo_c.shape
    P = pair_i.shape[0]
    l_max = 0
    for l in range(w):
        if lengths[b0 + l] > l_max:
            l_max = lengths[b0 + l]
    e = np.zeros((P, w))
    acc = np.empty((P, w))
    nv = np.empty((P, w))
    log_scale = np.zeros(w)
    prod = np.ones(w)
    top = np.empty(w)
    inv = np.empty(w)
    flushed = np.zeros(w)  # bound on the dropped mass, relative to the kept maximum
    dropped = np.zeros(w)  # this frame's emission underflows, before renormalising
    dead = np.zeros(w, dtype=np.bool_)
    back = np.zeros(w, dtype=np.bool_)
    lv = np.empty(P)
    a0 = np.empty(N)
    ends = np.empty(P)
    for l in range(w):  # frames 0 and 1, per lane, in log space
        b = b0 + l
        L = lengths[b]
        if L == 0:  # padding lane: keep it alive and finite
            for p in range(P):
                e[p, l] = 1.0
            continue
        if has_start[b]:  # a boundary chart at frame 1
            for p in range(P):
                e[p, l] = start_vec[b, p]
            continue
        # emissions relative to each frame's best one (relative precision kept for the
        # posteriors whatever the magnitude of the log-densities)
        for i in range(N):
            a0[i] = log_start[i] + (lo_c[0, i, l] - sh_c[0, l])
        if L == 1:
            log_lik[b] = _lse(a0 + log_end1) + sh_c[0, l]
            continue
        m = NEG_INF
        for p in range(P):
            lv[p] = a0[pair_i[p]] + t1_pairs[p] + (lo_c[1, pair_j[p], l] - sh_c[1, l])
            if lv[p] > m:
                m = lv[p]
        base = sh_c[0, l] + sh_c[1, l]
        if L == 2:
            for p in range(P):
                ends[p] = lv[p] + (end_log[b, p] if has_end[b] else end2_pairs[p])
            log_lik[b] = _lse(ends) + base
            if not store:
                continue
        if m == NEG_INF:
            dead[l] = True
            continue
        log_scale[l] = m + base
        flushed[l] += 1e-300 * _exp_shifted_column(lv, m, e, l)
        if L == 2 and flushed[l] > 0.0 and math.log(flushed[l]) + m + base - log_lik[b] > math.log(_LOSSY_BOUND):
            lossy[b] = True
    if store and l_max >= 2:
        fwd[1, :, :] = e
    l_min = l_max
    any_dead = False
    for l in range(w):
        if 0 < lengths[b0 + l] < l_min:
            l_min = lengths[b0 + l]
        any_dead = any_dead or dead[l]
    for t in range(2, l_max):
        for q in range(P):
            for l in range(w):
                acc[q, l] = 0.0
            for r in range(dst_ptr[q], dst_ptr[q + 1]):
                s = src_by_dst[r]
                a = a_by_dst[r]
                for l in range(w):
                    acc[q, l] += e[s, l] * a
        for l in range(w):
            top[l] = 0.0
            dropped[l] = 0.0
        for q in range(P):
            k = pair_j[q]
            for l in range(w):
                v = acc[q, l] * pr_c[t, k, l]
                nv[q, l] = v
                if v > top[l]:
                    top[l] = v
                # an emission ratio that underflowed (below ``tiny``): at most acc * tiny is lost
                dropped[l] += acc[q, l] * tiny if v < tiny else 0.0
        min_top = 1.0
        for l in range(w):
            if top[l] < min_top:
                min_top = top[l]
        if t < l_min - 1 and not any_dead and min_top > 1e-10:
            # fast path: every lane is inside its sequence with a well-scaled chart
            for l in range(w):
                inv[l] = 1.0 / top[l]
                prod[l] *= top[l]
                log_scale[l] += sh_c[t, l]
                flushed[l] = min((flushed[l] * growth + dropped[l]) * inv[l], 1.0)
            for q in range(P):
                for l in range(w):
                    v = nv[q, l] * inv[l]
                    small = v <= 1e-300
                    flushed[l] += v if small else 0.0
                    e[q, l] = 0.0 if small else v
            if (t & 15) == 0:  # fold the running products (>= 1e-160)
                for l in range(w):
                    log_scale[l] += math.log(prod[l])
                    prod[l] = 1.0
            if store:
                for l in range(w):
                    rescale[t, l] = inv[l]
                    back_at[t, l] = False
                fwd[t, :, :] = e
            continue
        for l in range(w):  # per-lane bookkeeping
            b = b0 + l
            L = lengths[b]
            inv[l] = 0.0
            back[l] = False
            if L == 0:  # padding lane: renormalise, nothing else
                inv[l] = 1.0 / top[l] if top[l] > 0.0 else 0.0
                continue
            if dead[l] or t > L - 1:
                continue
            if t == L - 1:  # last frame: exact log with the end weights
                ls = log_scale[l] + math.log(prod[l])
                for q in range(P):
                    lv[q] = math.log(acc[q, l]) + lo_c[t, pair_j[q], l] + ls if acc[q, l] > 0.0 else NEG_INF
                    lv[q] += end_log[b, q] if has_end[b] else end2_pairs[q]
                log_lik[b] = _lse(lv)
                bound = flushed[l] * growth + dropped[l]
                if bound > 0.0 and (log_lik[b] == NEG_INF or math.log(bound) + ls + sh_c[t, l] - log_lik[b] > -27.6):
                    lossy[b] = True  # the dropped mass may exceed 1e-12 of the result
                if not store:
                    continue
            if top[l] > 1e-10:
                inv[l] = 1.0 / top[l]
                prod[l] *= top[l]
                log_scale[l] += sh_c[t, l]
                flushed[l] = min((flushed[l] * growth + dropped[l]) * inv[l], 1.0)
                if prod[l] < 1e-150:
                    log_scale[l] += math.log(prod[l])
                    prod[l] = 1.0
                if store:
                    rescale[t, l] = inv[l]
            else:
                back[l] = True
        for q in range(P):
            for l in range(w):
                v = nv[q, l] * inv[l]
                small = v <= 1e-300
                flushed[l] += v if small & (inv[l] > 0.0) else 0.0
                e[q, l] = 0.0 if small else v
        for l in range(w):  # lanes whose best emission is on no live pair
            if store:
                back_at[t, l] = back[l]
            if not back[l]:
                continue
            b = b0 + l
            top_l = NEG_INF  # relative to the frame's best emission
            for q in range(P):
                lv[q] = math.log(acc[q, l]) + (lo_c[t, pair_j[q], l] - sh_c[t, l]) if acc[q, l] > 0.0 else NEG_INF
                if lv[q] > top_l:
                    top_l = lv[q]
            if top_l == NEG_INF:
                dead[l] = True
                any_dead = True
                if flushed[l] > 0.0:
                    lossy[b] = True
                continue
            carried = flushed[l] * growth + dropped[l]
            if carried > 0.0:  # descendants gain at most the best emission
                flushed[l] = min(carried * math.exp(min(-top_l, 700.0)), 1.0)
            flushed[l] += 1e-300 * _exp_shifted_column(lv, top_l, e, l)
            log_scale[l] += math.log(prod[l]) + top_l + sh_c[t, l]
            prod[l] = 1.0
            if store:  # the backward redoes this frame in logs too: no rescale read
                rescale[t, l] = 0.0
        for l in range(w):  # a bound that reached the kept maximum
            if flushed[l] >= 1.0 and lengths[b0 + l] > 0:
                lossy[b0 + l] = True
        if store:
            fwd[t, :, :] = e


@_jit_serial
def _lanes_forward_chunk(
    lo_c,
    pr_c,
    sh_c,
    lengths,
    b0,
    log_start,
    log_end1,
    t1_pairs,
    end2_pairs,
    pair_i,
    pair_j,
    src_by_dst,
    a_by_dst,
    dst_ptr,
    growth,
    tiny,
    log_lik,
    lossy,
    store,
    fwd,
    rescale,
    back_at,
):
    """``_lanes_forward_chunk_at`` without boundary messages (every lane starts and ends the
    sequence)."""
    none = np.zeros(lengths.shape[0], dtype=np.bool_)
    dummy = np.empty((1, 1))
    _lanes_forward_chunk_at(
        lo_c,
        pr_c,
        sh_c,
        lengths,
        b0,
        log_start,
        log_end1,
        t1_pairs,
        end2_pairs,
        pair_i,
        pair_j,
        src_by_dst,
        a_by_dst,
        dst_ptr,
        growth,
        tiny,
        log_lik,
        lossy,
        store,
        fwd,
        rescale,
        back_at,
        dummy,
        none,
        dummy,
        none,
    )


@_jit_serial(fastmath=_FB_FASTMATH)
def _lanes_backward_chunk_at(
    lo_c,
    pr_c,
    sh_c,
    lengths,
    b0,
    order,
    end2_pairs,
    pair_i,
    pair_j,
    dst,
    a_src,
    src_ptr,
    tiny,
    fwd,
    rescale,
    back_at,
    live,
    per_lane,
    gamma_out,
    pair_out,
    tri_c,
    first_c,
    last_c,
    end_vec,
    has_end,
):
    """``_lanes_backward_chunk`` where a lane with ``has_end[b0 + l]`` starts its backward from
    end_vec[b0 + l] (P,) (a mantissa, max 1) instead of the end weights."""
    T, N, w = lo_c.shape
    P = pair_i.shape[0]
    l_max = 0
    for l in range(w):
        if live[l] and lengths[b0 + l] > l_max:
            l_max = lengths[b0 + l]
    bad = np.zeros(w, dtype=np.bool_)
    if l_max < 2:
        return bad
    want_pairs = pair_out.shape[1] == gamma_out.shape[1]
    bet = np.zeros((P, w))
    bn = np.empty((P, w))
    wq = np.empty((P, w))
    pp = np.empty((P, w))
    act = np.zeros(w)
    inv_z = np.empty(w)
    cz = np.empty(w)
    cp = np.empty(w)
    bnv = np.empty(w)
    bmax = np.empty(w)
    lost = np.zeros(w)  # bound on the dropped posterior mass
    e2 = np.empty(P)
    m = _frame_max(end2_pairs)
    for p in range(P):
        e2[p] = math.exp(end2_pairs[p] - m)
    for t in range(l_max - 1, 0, -1):
        for l in range(w):
            if live[l] and not bad[l] and t == lengths[b0 + l] - 1:
                act[l] = 1.0
                for p in range(P):
                    bet[p, l] = end_vec[b0 + l, p] if has_end[b0 + l] else e2[p]
        for l in range(w):
            inv_z[l] = 0.0
        for p in range(P):
            for l in range(w):
                inv_z[l] += fwd[t, p, l] * bet[p, l]
        for l in range(w):
            z = inv_z[l]
            if act[l] > 0.0 and not z > 1e-280:
                bad[l] = True
                act[l] = 0.0
            inv_z[l] = act[l] / z if act[l] > 0.0 else 0.0
        for p in range(P):
            for l in range(w):
                pp[p, l] = fwd[t, p, l] * bet[p, l] * inv_z[l]
        for l in range(w):
            if act[l] > 0.0:
                b = order[b0 + l]
                for p in range(P):
                    gamma_out[b, t, pair_j[p]] += pp[p, l]
                if want_pairs:
                    for p in range(P):
                        pair_out[b, t, p] = pp[p, l]
        for l in range(w):
            if act[l] > 0.0 and t == lengths[b0 + l] - 1:
                for p in range(P):
                    last_c[p, l] += pp[p, l]
        if t == 1:
            for p in range(P):
                for l in range(w):
                    first_c[p, l] += pp[p, l]
            for l in range(w):
                if act[l] > 0.0:
                    b = order[b0 + l]
                    for p in range(P):
                        gamma_out[b, 0, pair_i[p]] += pp[p, l]
            break
        # emissions of frame t into the backward (relative to the frame's best one)
        any_back = False
        for q in range(P):
            k = pair_j[q]
            for l in range(w):
                x = pr_c[t, k, l]
                wq[q, l] = x * bet[q, l]
                lost[l] += pp[q, l] if (x < tiny) & (not back_at[t, l]) else 0.0
        for l in range(w):
            if not (back_at[t, l] and act[l] > 0.0):
                continue
            any_back = True  # the forward redid this frame in logs: so do we
            top_l = NEG_INF
            for q in range(P):
                v = (lo_c[t, pair_j[q], l] - sh_c[t, l]) + math.log(bet[q, l]) if bet[q, l] > 0.0 else NEG_INF
                bn[q, l] = v
                if v > top_l:
                    top_l = v
            for q in range(P):
                d = bn[q, l] - top_l
                if d > FLUSH:
                    wq[q, l] = math.exp(d)
                else:
                    wq[q, l] = 0.0
                    lost[l] += pp[q, l]
        # beta of frame t - 1 and the triple posteriors of frame t
        if not any_back:
            # frame t - 1's total is frame t's times the forward's renormalisation
            for l in range(w):
                cz[l] = inv_z[l] * rescale[t, l] if act[l] > 0.0 else 0.0
        for p in range(P):
            for l in range(w):
                bnv[l] = 0.0
                cp[l] = fwd[t - 1, p, l] * cz[l]
            for r in range(src_ptr[p], src_ptr[p + 1]):
                q = dst[r]
                a = a_src[r]
                if any_back:
                    for l in range(w):
                        bnv[l] += a * wq[q, l]
                elif per_lane:
                    for l in range(w):
                        x = a * wq[q, l]
                        bnv[l] += x
                        tri_c[r, l] += x * cp[l]
                else:
                    s = 0.0
                    for l in range(w):
                        x = a * wq[q, l]
                        bnv[l] += x
                        s += x * cp[l]
                    tri_c[r, 0] += s
            for l in range(w):
                bn[p, l] = bnv[l]
        if any_back:  # totals from the new beta, then the triples
            for l in range(w):
                cz[l] = 0.0
            for p in range(P):
                for l in range(w):
                    cz[l] += fwd[t - 1, p, l] * bn[p, l]
            for l in range(w):
                z = cz[l]
                if act[l] > 0.0 and not z > 1e-280:
                    bad[l] = True
                    act[l] = 0.0
                cz[l] = act[l] / z if act[l] > 0.0 else 0.0
            for p in range(P):
                for l in range(w):
                    cp[l] = fwd[t - 1, p, l] * cz[l]
                for r in range(src_ptr[p], src_ptr[p + 1]):
                    q = dst[r]
                    a = a_src[r]
                    if per_lane:
                        for l in range(w):
                            tri_c[r, l] += a * wq[q, l] * cp[l]
                    else:
                        s = 0.0
                        for l in range(w):
                            s += a * wq[q, l] * cp[l]
                        tri_c[r, 0] += s
        for l in range(w):
            bmax[l] = 0.0
        for p in range(P):
            for l in range(w):
                if bn[p, l] > bmax[l]:
                    bmax[l] = bn[p, l]
        for l in range(w):
            if act[l] > 0.0 and not bmax[l] > 1e-290:
                bad[l] = True
                act[l] = 0.0
            bmax[l] = 1.0 / bmax[l] if act[l] > 0.0 else 0.0
        for p in range(P):
            for l in range(w):
                v = bn[p, l] * bmax[l]
                small = v <= 1e-300
                # the flushed beta's paths through (t - 1, p), relative to the frame's total
                lost[l] += fwd[t - 1, p, l] * bn[p, l] * cz[l] if small else 0.0
                bet[p, l] = 0.0 if small else v
    for l in range(w):
        if live[l] and lost[l] > _LOSSY_BOUND:
            bad[l] = True
    return bad


@_jit_serial(fastmath=_FB_FASTMATH)
def _lanes_backward_chunk(
    lo_c,
    pr_c,
    sh_c,
    lengths,
    b0,
    order,
    end2_pairs,
    pair_i,
    pair_j,
    dst,
    a_src,
    src_ptr,
    tiny,
    fwd,
    rescale,
    back_at,
    live,
    per_lane,
    gamma_out,
    pair_out,
    tri_c,
    first_c,
    last_c,
):
    """Scaled backward over one chunk from the stored forward mantissas ``fwd`` of
    ``_lanes_forward_chunk``, for the lanes with ``live[l]`` (lane l holds sequence
    ``order[b0 + l]``). Adds every frame's normalised posteriors: gamma_out (B, T, N) state
    posteriors (frame 0 included), first_c / last_c (P, W) pair posteriors of frame 1 / of
    each lane's last frame, and the triple posteriors into tri_c: (K, W) per lane with
    ``per_lane``, else (K, 1) summed over the live lanes (no per-lane array, for large K);
    pair_out (B, T, P) unless it is a one-frame dummy. The backward chart is a
    mantissa renormalised by its maximum every frame; what it flushes (entries below 1e-300,
    emission ratios below ``tiny``) is bounded relative to the frame's total. Returns a mask
    of the live lanes whose bound may exceed 1e-12 of the posteriors, or whose frame total
    left the normal range (the caller recomputes those exactly)."""
    return _lanes_backward_chunk_at(
        lo_c,
        pr_c,
        sh_c,
        lengths,
        b0,
        order,
        end2_pairs,
        pair_i,
        pair_j,
        dst,
        a_src,
        src_ptr,
        tiny,
        fwd,
        rescale,
        back_at,
        live,
        per_lane,
        gamma_out,
        pair_out,
        tri_c,
        first_c,
        last_c,
        np.empty((1, 1)),
        np.zeros(lengths.shape[0], dtype=np.bool_),
    )


@_jit
def posteriors_lanes(
    log_obs,
    lengths,
    order,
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
    per_lane,
    log_lik,
    lossy,
    gamma_out,
    pair_out,
    tri_out,
    first_c,
    last_c,
):
    """Lane forward-backward: for each chunk of LANES sequences (one chunk per thread) the
    chunk's frames laid out lane-major (``_lanes_layout``, from log_obs (B, T, N) as it is,
    up to the chunk's longest sequence), the lane forward storing every frame's mantissa
    chart, then the scaled backward accumulating the posteriors. lengths (C * LANES,) sorted
    lane lengths (0 for padding lanes), lane b holding sequence ``order[b]`` (b < B); tables
    as ``forward_log_lanes``; ``dst, a_src, src_ptr`` the triples in source order (exp'd
    transitions); ``tiny``: emission ratios below it count as lost (``LAYOUT_TINY``). Writes
    log_lik, lossy (C*W,) per lane (caller zero-fills lossy; flagged lanes get no statistics
    and are recomputed exactly), gamma_out (B, T, N) and, unless it has one frame, pair_out
    (B, T, P) per sequence (zero-filled by the caller), tri_out (B, K) per sequence with
    ``per_lane`` or (C, K) summed over each chunk's lanes, and first_c / last_c (C, P, W) per
    lane. Sequences of non-finite log_lik get no statistics; one-frame lanes only log_lik."""
    B, T, N = log_obs.shape
    w = LANES
    n_chunks = lengths.shape[0] // w
    P = pair_i.shape[0]
    K = dst.shape[0]
    for j in _prange(n_chunks):
        c = _alternate(j, n_chunks)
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
            log_start,
            log_end1,
            t1_pairs,
            end2_pairs,
            pair_i,
            pair_j,
            src_by_dst,
            a_by_dst,
            dst_ptr,
            growth,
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
        tri_c = np.zeros((K, w if per_lane else 1))
        for attempt in range(2):  # a lane flagged by the backward: drop it, redo
            bad = _lanes_backward_chunk(
                lo_c,
                pr_c,
                sh_c,
                lengths,
                b0,
                order,
                end2_pairs,
                pair_i,
                pair_j,
                dst,
                a_src,
                src_ptr,
                tiny,
                fwd,
                rescale,
                back_at,
                live,
                per_lane,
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
                if b0 + l < B:
                    gamma_out[order[b0 + l], :, :] = 0.0
                    if pair_out.shape[1] == T:
                        pair_out[order[b0 + l], :, :] = 0.0
        if per_lane:
            for l in range(w):
                if live[l]:
                    b = order[b0 + l]
                    for r in range(K):
                        tri_out[b, r] = tri_c[r, l]
        else:
            for r in range(K):
                tri_out[c, r] = tri_c[r, 0]


# ---------------------------------------------------------------------------------------
# Single-sequence forward for one sequence or a few (one sequence per thread): the lane
# kernels' mantissa arithmetic without lanes, and without their global bound. Pairs whose
# value falls below exp(FLUSH) of the frame's largest become "deep": they leave the mantissa
# chart and keep a per-pair upper bound in log space (max-plus over their deep sources plus
# the log of their count, or an exact log-sum-exp of the sources' bounds near the relevance
# line), so long left-right runs, where most pairs decay for good, keep their exact result
# without a fallback. A sequence is flagged (and recomputed by ``forward_exact``) only where a
# bound reaches ``exp(_RELEVANT)`` of the frame's largest live value, or the end.

_LIVE = -640.0  # log of the smallest live mantissa: smaller values move into the deep set
_LIVE_MIN = math.exp(_LIVE)
MIN_LOG_A = -40.0  # smallest finite log transition the kernel takes (live products stay normal)
_RELEVANT = -60.0  # a deep bound above this (log, relative to the frame's largest) may matter
_NEGLIGIBLE = 45.0  # a bound this many nats below an exact value is dropped (exp(-45) ~ 3e-20)
_NEAR = 150.0  # deep bounds within this of _RELEVANT use an exact log-sum-exp (no count inflation)


@_jit_serial
def _log_add(x, y):
    """log(exp(x) + exp(y)) for x, y > -inf or one of them -inf."""
    if x == NEG_INF:
        return y
    if y == NEG_INF:
        return x
    return max(x, y) + math.log1p(math.exp(-abs(x - y)))


@_jit(fastmath=_FB_FASTMATH)
def forward_single(
    log_obs,
    lengths,
    log_start,
    log_end1,
    t1_pairs,
    end2_pairs,
    pair_i,
    pair_j,
    src_by_dst,
    log_a_by_dst,
    a_by_dst,
    dst_ptr,
    lossy,
):
    """Exact forward likelihood, one sequence per thread, for few sequences. log_obs (B, T, N)
    in its dtype; the triples' weights both as logs and as probabilities, every finite log
    weight >= ``MIN_LOG_A`` (the caller checks). Emissions enter relative to each frame's best
    one, exponentiated only for the states that some live pair reaches. Returns
    log_lik (B,) and sets ``lossy[b]`` (caller zero-fills) where a deep pair's bound may
    matter; the caller recomputes those with ``forward_exact``.

    Frames 0 and 1 are done in log space as in ``forward_exact``. From frame 2 the live pairs
    are a float64 mantissa chart (max 1, entries >= exp(_LIVE)) times exp(log_scale), updated
    with K multiply-adds and no exp or log (every product stays a normal float). A pair whose
    mantissa falls below exp(_LIVE) moves, with its exact log value, into the deep set, whose
    members keep an upper bound in log space: the max-plus recursion over their deep sources
    plus the log of their count, or an exact log-sum-exp of the sources' bounds near the
    relevance line. A live destination's deep part is dropped where its bound lies
    ``_NEGLIGIBLE`` nats below the exact live part, and kept as a bound (the pair then deep)
    otherwise; an exact value that regains the live range is promoted back. The sequence is
    flagged where a bound reaches ``_RELEVANT`` nats below the frame's largest value, where no
    live pair is left while a bound is finite, or where the final sum's deep bound is not
    negligible."""
    B, T, N = log_obs.shape
    P = pair_i.shape[0]
    log_lik = np.full(B, NEG_INF)
    for b in _prange(B):
        L = lengths[b]
        if L <= 0:
            continue
        a0 = np.empty(N)
        for i in range(N):
            a0[i] = log_start[i] + log_obs[b, 0, i]
        if L == 1:
            log_lik[b] = _lse(a0 + log_end1)
            continue
        # frames 0 and 1 in log space, relative to each frame's best emission
        lo = np.empty(N)
        for i in range(N):
            lo[i] = log_obs[b, 0, i]
        o0 = _frame_max(lo)
        for i in range(N):
            a0[i] = log_start[i] + (log_obs[b, 0, i] - o0)
        m0 = _frame_max(a0)
        for i in range(N):
            lo[i] = log_obs[b, 1, i]
        o1 = _frame_max(lo)
        lv = np.empty(P)
        for p in range(P):
            lv[p] = (a0[pair_i[p]] - m0) + t1_pairs[p] + (log_obs[b, 1, pair_j[p]] - o1)
        m = _frame_max(lv)
        off = o0 + m0 + o1 + m
        if L == 2:
            for p in range(P):
                lv[p] += end2_pairs[p] - m
            log_lik[b] = _lse(lv) + off
            continue
        e = np.zeros(P)  # live mantissas (0 for deep and impossible pairs)
        ub = np.full(P, NEG_INF)  # deep pairs' bounds, absolute logs (-inf for the others)
        n_deep = 0
        for p in range(P):
            d = lv[p] - m
            if d > _LIVE:
                e[p] = math.exp(d)
            elif d > NEG_INF:
                ub[p] = d + off
                n_deep += 1
        log_scale = off
        e_new = np.empty(P)
        ub_new = np.empty(P)
        exact_new = np.zeros(P, dtype=np.bool_)
        log_count = np.empty(N + 1)  # log(number of deep sources), a destination has <= N
        for i in range(N + 1):
            log_count[i] = math.log(i) if i > 0 else NEG_INF
        bad = False
        pr = np.empty(N)  # the frame's emission ratios, computed on first use
        pr_at = np.full(N, -1)
        for t in range(2, L):
            for k in range(N):
                lo[k] = log_obs[b, t, k]
            o = _frame_max(lo)
            top = 0.0
            any_deep_src = n_deep > 0
            n_deep = 0
            for q in range(P):
                acc = 0.0
                u = NEG_INF
                nd = 0
                if any_deep_src:
                    for r in range(dst_ptr[q], dst_ptr[q + 1]):
                        s = src_by_dst[r]
                        acc += e[s] * a_by_dst[r]
                        x = ub[s] + log_a_by_dst[r]
                        nd += 1 if x > NEG_INF else 0
                        u = max(u, x)
                else:
                    for r in range(dst_ptr[q], dst_ptr[q + 1]):
                        acc += e[src_by_dst[r]] * a_by_dst[r]
                k = pair_j[q]
                lo_q = lo[k]
                v = 0.0
                if acc > 0.0:
                    if pr_at[k] != t:
                        pr[k] = math.exp(lo_q - o)
                        pr_at[k] = t
                    v = acc * pr[k]
                ub_new[q] = NEG_INF
                exact_new[q] = False
                if nd > 0:
                    if nd > 1 and u - log_scale > _RELEVANT - _NEAR:
                        tot = 0.0
                        for r in range(dst_ptr[q], dst_ptr[q + 1]):
                            tot += math.exp(ub[src_by_dst[r]] + log_a_by_dst[r] - u)
                        u += math.log(tot)
                    else:
                        u += log_count[nd]
                    u += lo_q
                if v < 1e-300:  # the live part, if any, as an exact log value
                    x = math.log(acc) + lo_q + log_scale if acc > 0.0 else NEG_INF
                    exact_new[q] = u == NEG_INF
                    ub_new[q] = _log_add(x, u)
                    v = 0.0
                elif u > NEG_INF:
                    x = math.log(v) + log_scale + o
                    if u > x - _NEGLIGIBLE:  # the deep part may count: keep the pair as a bound
                        ub_new[q] = _log_add(x, u)
                        v = 0.0
                e_new[q] = v
                if v > top:
                    top = v
            if top == 0.0:  # no live pair left
                for q in range(P):
                    if ub_new[q] > NEG_INF:
                        bad = True
                log_scale = NEG_INF
                break
            inv = 1.0 / top
            base = log_scale + o  # log of the unnormalised mantissas' unit
            log_scale = base + math.log(top)
            for q in range(P):
                v = e_new[q] * inv
                x = ub_new[q]
                if v > 0.0 and v < _LIVE_MIN:  # demote, with its exact log value
                    x = math.log(e_new[q]) + base
                    v = 0.0
                elif exact_new[q] and x - log_scale > _LIVE:  # promote an exact value
                    v = math.exp(x - log_scale)
                    x = NEG_INF
                e[q] = v
                ub[q] = x
                if x > NEG_INF:
                    n_deep += 1
                    if x - log_scale > _RELEVANT:
                        bad = True
            if bad:
                break
        if bad:
            lossy[b] = True
            continue
        if log_scale == NEG_INF:
            continue
        tot = 0.0
        u = NEG_INF
        for p in range(P):
            tot += e[p] * math.exp(end2_pairs[p])
            x = ub[p] + end2_pairs[p]
            if x > u:
                u = x
        ll = math.log(tot) + log_scale if tot > 0.0 else NEG_INF
        if u > NEG_INF and (ll == NEG_INF or u + math.log(P) > ll - _NEGLIGIBLE):
            lossy[b] = True
            continue
        log_lik[b] = ll
    return log_lik


# ---------------------------------------------------------------------------------------
# Forward-backward for few sequences on two cores: the exact forward and an exact backward
# of the same sequences as two concurrent tasks, then the posteriors from both stored charts
# in time blocks shared out over the threads.


@_jit_serial
def backward_exact(log_obs, lengths, todo, end2_pairs, pair_j, dst, log_a, src_ptr, beta, bshift):
    """Exact log-space backward of the sequences with ``todo[b]``: beta (B, T, P) the chart
    of frames 1 .. L - 1 shifted to a maximum of 0 every frame, bshift (B, T) the shifts
    (log beta_t = beta[b, t] + bshift[b, t] up to the emissions' per-frame shifts, which are
    common to every pair of a frame). Each source pair is a logsumexp shifted by its own
    maximum, as in ``posteriors_log``."""
    B, T, N = log_obs.shape
    P = pair_j.shape[0]
    w = np.empty(P)
    lo = np.empty(N)
    for b in range(B):
        L = lengths[b]
        if not todo[b] or L < 2:
            continue
        m = _frame_max(end2_pairs)
        for p in range(P):
            beta[b, L - 1, p] = end2_pairs[p] - m
        bshift[b, L - 1] = m
        for t in range(L - 1, 1, -1):
            for k in range(N):
                lo[k] = log_obs[b, t, k]
            o = _frame_max(lo)
            for q in range(P):
                w[q] = (lo[pair_j[q]] - o) + beta[b, t, q]
            top = NEG_INF
            for p in range(P):
                mp = NEG_INF
                for r in range(src_ptr[p], src_ptr[p + 1]):
                    v = log_a[r] + w[dst[r]]
                    if v > mp:
                        mp = v
                if mp == NEG_INF:
                    beta[b, t - 1, p] = NEG_INF
                    continue
                acc = 0.0
                for r in range(src_ptr[p], src_ptr[p + 1]):
                    acc += math.exp(log_a[r] + w[dst[r]] - mp)
                v = mp + math.log(acc)
                beta[b, t - 1, p] = v
                if v > top:
                    top = v
            if not math.isfinite(top):
                top = 0.0
            for p in range(P):
                beta[b, t - 1, p] -= top
            bshift[b, t - 1] = top


_forward_exact_serial = forward_exact.serial


@_jit
def forward_backward_tasks(
    log_obs,
    lengths,
    todo,
    log_start,
    log_end1,
    t1_pairs,
    end2_pairs,
    pair_i,
    pair_j,
    src_by_dst,
    log_a_by_dst,
    dst_ptr,
    dst,
    log_a,
    src_ptr,
    alpha,
    offset,
    beta,
    bshift,
    log_lik,
):
    """The exact forward (``forward_exact``, storing alpha and offset) and the exact backward
    (``backward_exact``, storing beta and bshift) of the same sequences as two parallel tasks.
    Writes log_lik (B,)."""
    for task in _prange(2):
        if task == 0:
            ll, _ = _forward_exact_serial(
                log_obs,
                lengths,
                todo,
                log_start,
                log_end1,
                t1_pairs,
                end2_pairs,
                pair_i,
                pair_j,
                src_by_dst,
                log_a_by_dst,
                dst_ptr,
                alpha,
                offset,
                True,
            )
            log_lik[:] = ll
        else:
            backward_exact(log_obs, lengths, todo, end2_pairs, pair_j, dst, log_a, src_ptr, beta, bshift)


@_jit_serial
def _frame_joint(alpha, beta, b, t, e):
    """e = exp(alpha[b, t] + beta[b, t] - max), returns (sum, max) (sum 0 when none is
    finite)."""
    P = e.shape[0]
    m = NEG_INF
    for p in range(P):
        v = alpha[b, t, p] + beta[b, t, p]
        e[p] = v
        if v > m:
            m = v
    if m == NEG_INF:
        for p in range(P):
            e[p] = 0.0
        return 0.0, 0.0
    s = 0.0
    for p in range(P):
        x = math.exp(e[p] - m)
        e[p] = x
        s += x
    return s, m


@_jit
def combine_blocks(
    log_obs, lengths, log_lik, alpha, beta, bshift, pair_i, pair_j, dst, log_a, src_ptr, block, gamma, pair_post, tri_b
):
    """Posteriors from the stored charts of ``forward_backward_tasks``, in blocks of ``block``
    frames (frames 1 .. L - 1 of sequence b in blocks; work item i = b * n_blocks + block
    index, one per thread at a time). Every frame's pair posteriors are normalised by their
    own sum, and its triple posteriors by the previous frame's pair total (the same sum in
    exact arithmetic), as in ``posteriors_log``. Writes gamma (B, T, N), pair_post (B, T, P)
    (zero-initialised by the caller) and tri_b (B * n_blocks, K) per block; sequences of one
    frame or of non-finite log_lik are left at zero."""
    B, T, N = log_obs.shape
    P = pair_i.shape[0]
    n_blocks = tri_b.shape[0] // B
    for item in _prange(B * n_blocks):
        b = item // n_blocks
        c = item % n_blocks
        L = lengths[b]
        if L < 2 or not math.isfinite(log_lik[b]):
            continue
        t0 = 1 + c * block
        t1 = min(t0 + block, L)
        if t0 >= t1:
            continue
        e = np.empty(P)
        lo = np.empty(N)
        z_prev = NEG_INF  # log total of frame t - 1 (stored alpha + stored beta + bshift)
        if t0 >= 2:
            s, m = _frame_joint(alpha, beta, b, t0 - 1, e)
            z_prev = math.log(s) + m + bshift[b, t0 - 1] if s > 0.0 else NEG_INF
        for t in range(t0, t1):
            s, m = _frame_joint(alpha, beta, b, t, e)
            inv = 1.0 / s if s > 0.0 else 0.0
            for p in range(P):
                pp = e[p] * inv
                pair_post[b, t, p] = pp
                gamma[b, t, pair_j[p]] += pp
                if t == 1:
                    gamma[b, 0, pair_i[p]] += pp
            if t >= 2 and z_prev > NEG_INF:
                for k in range(N):
                    lo[k] = log_obs[b, t, k]
                o = _frame_max(lo)
                for p in range(P):
                    ap = alpha[b, t - 1, p]
                    if ap == NEG_INF:
                        continue
                    base = ap - z_prev
                    for r in range(src_ptr[p], src_ptr[p + 1]):
                        q = dst[r]
                        v = base + log_a[r] + (lo[pair_j[q]] - o) + beta[b, t, q]
                        if v > NEG_INF:
                            tri_b[item, r] += math.exp(v)
            z_prev = math.log(s) + m + bshift[b, t] if s > 0.0 else NEG_INF
