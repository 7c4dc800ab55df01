"""Time-chunked lane forward for few long sequences (numba).

A long sequence is cut into time chunks and the chunks fill the SIMD lanes (``LANES`` chunks
per group, one group per thread), so one sequence uses the lanes and the cores as a batch
does. The first pass runs every chunk after a sequence's first from a guessed boundary
message, the all-ones pair vector (full support); a second pass re-runs each chunk from the
end message of the chunk before it only until its normalised chart agrees with the first
pass's. Both passes are the lane forward's mantissa arithmetic: a float64 chart renormalised
by its largest entry every frame, entries below 1e-300 flushed to zero and their mass carried
as a bound.

Why the agreement makes the boundaries exact: the recursion is linear and positive, so a
message within relative ``delta`` of the first pass's entrywise stays within it at every later
frame, and the log-likelihood from there on is the first pass's up to log(1 + delta). What the
chart of the history flushed (additive, bounded by mass) is compared with the guess, whose
support is full: under the positive recursion it becomes a relative error at the agreement
frame. ``hmm2torch.inference`` assembles the chunks' log normalisers and these bounds per
sequence and sends a sequence whose bound may reach 1e-11 to the exact kernels.

Layout of the chunk tables (C lanes, a multiple of ``LANES``): ``seq`` the sequence, frames
``t_lo <= t < t_hi``; ``head`` lanes start the sequence (frames 0 and 1 from the start and
first-step weights, ``t_hi >= 2``), the others start from ``start[c]`` as the chart of frame
``t_lo - 1`` (``t_lo >= 2``); padding lanes have ``t_hi == t_lo``. Checkpoints are every
``stride``-th frame of a chunk (local frame i with (i + 1) % stride == 0), stored at row
``ck_base[c] + (i + 1) // stride - 1``.
"""

from __future__ import annotations

import math
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from .density_kernels import _exp_nonpos
from .kernels import (
    LANES,
    NEG_INF,
    _alternate,
    _group_charts,
    _group_layout,
    _group_span,
    _lanes_backward_chunk_at,
    _lanes_forward_chunk_at,
)
from .numba_jit import jit as _jit
from .numba_jit import num_threads
from .numba_jit import prange as _prange

TINY_TOP = 1e-200  # a lane whose frame maximum falls below this is flagged (exact fallback)
SUBNORMAL = 5e-324  # absolute rounding of a product in the subnormal range

# columns of ``stats`` / ``ref_cum``
S_LOG = 0  # log normaliser so far (log of the chart's scale, emission shifts included)
S_TOP = 1  # sum of log frame maxima so far (the bound's propagation factor)
S_FLUSH = 2  # bound on flushed mass, relative to the chart's maximum
S_REST = 3  # mass outside the delta band at the agreement frame (re-runs)
S_BAD = 4  # 1.0: the lane's frame maximum collapsed (zero or below TINY_TOP)
N_STATS = 5


@_jit
def chunk_forward_lanes(
    log_obs,
    seq,
    t_lo,
    t_hi,
    head,
    start,
    ck_base,
    stride,
    compare,
    delta,
    rho,
    ref_vec,
    ref_cum,
    ref_end_top,
    log_start,
    t1_pairs,
    pair_i,
    pair_j,
    src_by_dst,
    a_by_dst,
    dst_ptr,
    growth,
    tiny,
    out_vec,
    stats,
    stop_at,
):
    """One pass over the chunk lanes (see the module docstring for the tables).

    log_obs (B, T, N) as it is; start (C, P) mantissas of the non-head lanes' boundary charts.
    Without ``compare`` (first pass) every lane runs to its end and writes its checkpoints
    into ref_vec (n_ck, P) (the chart, max 1) and ref_cum (n_ck, N_STATS). With ``compare``
    (re-run) a lane stops at the first checkpoint where its chart agrees with ref_vec: every
    entry within relative ``delta`` except a mass ``rest`` for which rest times the first
    pass's propagation bound up to the chunk's end (from ref_cum and ref_end_top (C,), the
    first pass's S_TOP at its end) stays below ``rho``; stop_at[c] is that local frame, -1
    when it ran to the end. Writes out_vec (C, P) the chart where the lane stopped (max 1) and
    stats (C, N_STATS) there. Tables as ``kernels.forward_log_lanes``."""
    B, T, N = log_obs.shape
    w = LANES
    C = seq.shape[0]
    P = pair_i.shape[0]
    n_groups = C // w
    log_growth = math.log(growth)
    n_products = SUBNORMAL * (src_by_dst.shape[0] + P)  # a frame's products, each off by <= SUBNORMAL
    for g in _prange(n_groups):
        c0 = g * w
        # lane l runs the second-order recursion over frames first_t[l] + i, i < n_rec[l]
        # (a head lane's frames 0 and 1 are its start)
        first_t = np.empty(w, dtype=np.int64)
        n_rec = np.empty(w, dtype=np.int64)
        n_max = 0
        any_lane = False
        for l in range(w):
            c = c0 + l
            first_t[l] = t_lo[c] + (2 if head[c] else 0)
            n_rec[l] = max(t_hi[c] - first_t[l], 0)
            if n_rec[l] > n_max:
                n_max = n_rec[l]
            any_lane = any_lane or t_hi[c] > t_lo[c]
        if not any_lane:
            continue
        e = np.zeros((P, w))
        acc = np.empty((P, w))
        nv = np.empty((P, w))
        pr = np.empty((N, w))
        lo_f = np.empty((N, w))
        sh = np.zeros(w)
        top = np.empty(w)
        inv = np.empty(w)
        prod = np.ones(w)
        s_log = np.zeros(w)  # emission shifts and folded log maxima
        s_top = np.zeros(w)
        flushed = np.zeros(w)
        dropped = np.empty(w)
        active = np.zeros(w, dtype=np.bool_)
        lv = np.empty(P)
        a0 = np.empty(N)
        live = np.zeros(w, dtype=np.bool_)
        for l in range(w):
            c = c0 + l
            n = t_hi[c] - t_lo[c]
            stop_at[c] = -1
            for k in range(N_STATS):
                stats[c, k] = 0.0
            if n <= 0:
                continue
            active[l] = True
            if head[c]:  # frames 0 and 1 in log space, relative to each frame's best emission
                b = seq[c]
                m0 = NEG_INF
                m1 = NEG_INF
                for k in range(N):
                    if log_obs[b, 0, k] > m0:
                        m0 = log_obs[b, 0, k]
                    if log_obs[b, 1, k] > m1:
                        m1 = log_obs[b, 1, k]
                m0 = m0 if math.isfinite(m0) else 0.0
                m1 = m1 if math.isfinite(m1) else 0.0
                for i in range(N):
                    a0[i] = log_start[i] + (log_obs[b, 0, i] - m0)
                m = NEG_INF
                for p in range(P):
                    lv[p] = a0[pair_i[p]] + t1_pairs[p] + (log_obs[b, 1, pair_j[p]] - m1)
                    if lv[p] > m:
                        m = lv[p]
                if m == NEG_INF:
                    stats[c, S_BAD] = 1.0
                    active[l] = False
                    continue
                s_log[l] = m + m0 + m1
                nf = 0
                for p in range(P):
                    d = lv[p] - m
                    if d > -690.0:
                        e[p, l] = math.exp(d)
                    else:
                        e[p, l] = 0.0
                        if lv[p] > NEG_INF:
                            nf += 1
                flushed[l] = 1e-300 * nf
                if n_rec[l] == 0:  # a two-frame head: done
                    for p in range(P):
                        out_vec[c, p] = e[p, l]
                    stats[c, S_LOG] = s_log[l]
                    stats[c, S_FLUSH] = flushed[l]
                    active[l] = False
            else:
                for p in range(P):
                    e[p, l] = start[c, p]
        for i in range(n_max):
            # emissions of each lane's frame, relative to its best one (the exps across lanes)
            for l in range(w):
                c = c0 + l
                t = first_t[l] + i
                live[l] = active[l] and i < n_rec[l]
                if not live[l]:
                    sh[l] = 0.0
                    for k in range(N):
                        lo_f[k, l] = 0.0
                    continue
                b = seq[c]
                m = NEG_INF
                for k in range(N):
                    v = log_obs[b, t, k]
                    lo_f[k, l] = v
                    m = v if v > m else m
                sh[l] = m if math.isfinite(m) else 0.0
            for k in range(N):
                for l in range(w):
                    pr[k, l] = _exp_nonpos(lo_f[k, l] - sh[l])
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
                    x = pr[k, l]
                    v = acc[q, l] * x
                    nv[q, l] = v
                    top[l] = v if v > top[l] else top[l]
                    # an emission ratio that underflowed: at most acc * tiny is lost
                    dropped[l] += acc[q, l] * tiny if x < tiny else 0.0
            for l in range(w):
                c = c0 + l
                inv[l] = 0.0
                if not live[l]:
                    continue
                if not top[l] >= TINY_TOP:
                    stats[c, S_BAD] = 1.0
                    active[l] = False
                    live[l] = False
                    continue
                inv[l] = 1.0 / top[l]
                prod[l] *= top[l]
                s_log[l] += sh[l]
                # flushed descendants grow at most by growth a frame (emission ratios <= 1);
                # products in the subnormal range are off by at most SUBNORMAL each
                flushed[l] = (flushed[l] * growth + dropped[l] + n_products) * inv[l]
            for q in range(P):
                for l in range(w):
                    v = nv[q, l] * inv[l]
                    small = v <= 1e-300
                    flushed[l] += v if small else 0.0
                    v = 0.0 if small else v
                    e[q, l] = v
            for l in range(w):
                if prod[l] < 1e-150:
                    s_top[l] += math.log(prod[l])
                    prod[l] = 1.0
            for l in range(w):
                c = c0 + l
                if not active[l]:
                    continue
                n = n_rec[l]
                if i >= n:
                    continue
                at_ck = (i + 1) % stride == 0
                last = i == n - 1
                if not (at_ck or last):
                    continue
                s_top[l] += math.log(prod[l])
                prod[l] = 1.0
                if at_ck and not head[c]:
                    row = ck_base[c] + (i + 1) // stride - 1
                    if not compare:
                        for p in range(P):
                            ref_vec[row, p] = e[p, l]
                        ref_cum[row, S_LOG] = s_log[l] + s_top[l]
                        ref_cum[row, S_TOP] = s_top[l]
                        ref_cum[row, S_FLUSH] = flushed[l]
                    else:
                        rest = 0.0
                        for p in range(P):
                            ref = ref_vec[row, p]
                            d = abs(e[p, l] - ref) - delta * ref
                            rest += d if d > 0.0 else 0.0
                        ok = rest == 0.0
                        if not ok:
                            log_g = (n - 1 - i) * log_growth + ref_cum[row, S_TOP] - ref_end_top[c]
                            ok = math.log(rest) + log_g < math.log(rho)
                        if ok:
                            stop_at[c] = i
                            stats[c, S_REST] = rest
                            last = True
                if last:
                    for p in range(P):
                        out_vec[c, p] = e[p, l]
                    stats[c, S_LOG] = s_log[l] + s_top[l]
                    stats[c, S_TOP] = s_top[l]
                    stats[c, S_FLUSH] = flushed[l]
                    active[l] = False
            any_active = False
            for l in range(w):
                any_active = any_active or active[l]
            if not any_active:
                break


# ---------------------------------------------------------------------------------------
# The driver: chunk tables, the passes, and the per-sequence assembly of the log-likelihood
# with its bound (numpy; the kernels above do the frames).

DELTA = 1e-14  # entrywise agreement of a re-run with the first pass (relative)
RHO = 1e-16  # mass outside the band allowed at agreement, after its propagation bound
STRIDE = 4  # frames between checkpoints
MAX_ERROR = 1e-11  # a sequence whose relative bound may exceed this is recomputed exactly
MAX_ROUNDS = 3  # re-run rounds before a sequence whose re-runs keep running to the end goes exact


def default_cuts(lengths: np.ndarray, max_chunk: int = 512, min_chunk: int = 128) -> list[np.ndarray]:
    """Chunk starts per sequence (each a sorted int64 array starting at 0): the batch's
    frames shared out in about a multiple of two lane groups of chunks, each chunk at most
    ``max_chunk`` and (but for a short last one) at least ``min_chunk`` frames."""
    total = int(np.sum(lengths))
    groups = 2 * max(1, -(-total // (2 * LANES * max_chunk)))
    chunk = int(min(max_chunk, max(min_chunk, -(-total // (groups * LANES)))))
    cuts = []
    for L in lengths:
        L = int(L)
        n = max(1, L // chunk) if L >= 2 else 1
        starts = (np.arange(n, dtype=np.int64) * L) // n
        if n > 1 and starts[1] < 2:
            starts = starts[:1]
        cuts.append(starts)
    return cuts


class _Plan:
    """Chunk tables in lane order (padded to a multiple of LANES) and each sequence's chunks."""

    def __init__(self, lengths: np.ndarray, cuts: list[np.ndarray], stride: int):
        seq, lo, hi = [], [], []
        self.chunks = []
        for b, (L, starts) in enumerate(zip(lengths, cuts)):
            starts = np.asarray(starts, dtype=np.int64)
            L = int(L)
            if (
                L < 2
                or starts.size == 0
                or starts[0] != 0
                or (starts.size > 1 and (starts[1] < 2 or np.any(np.diff(starts) < 1) or starts[-1] >= L))
            ):
                raise ValueError(f"cuts: chunk starts {starts.tolist()} do not fit a sequence of length {L}")
            ends = np.append(starts[1:], L)
            self.chunks.append(np.arange(len(seq), len(seq) + starts.size))
            seq += [b] * starts.size
            lo += starts.tolist()
            hi += ends.tolist()
        n = len(seq)
        C = -(-n // LANES) * LANES
        self.n = n
        self.seq = np.zeros(C, dtype=np.int64)
        self.t_lo = np.zeros(C, dtype=np.int64)
        self.t_hi = np.zeros(C, dtype=np.int64)
        self.seq[:n], self.t_lo[:n], self.t_hi[:n] = seq, lo, hi
        self.head = np.zeros(C, dtype=np.bool_)
        self.head[[ch[0] for ch in self.chunks]] = True
        n_ck = (self.t_hi - self.t_lo) // stride
        self.ck_base = np.concatenate([[0], np.cumsum(n_ck)[:-1]]).astype(np.int64)
        self.n_ck = int(n_ck.sum())

    def subset(self, idx: np.ndarray):
        """Tables of the chunks idx only (padded), for a re-run round."""
        C = -(-idx.size // LANES) * LANES
        out = {}
        for name in ("seq", "t_lo", "t_hi", "ck_base"):
            a = np.zeros(C, dtype=np.int64)
            a[: idx.size] = getattr(self, name)[idx]
            out[name] = a
        out["t_hi"][idx.size :] = out["t_lo"][idx.size :]
        return out


def _stale_starts(chains: list[np.ndarray], out: np.ndarray, used: np.ndarray, settled: np.ndarray) -> np.ndarray:
    """Chunks to re-run because their last run did not start from the exact message.

    chains: each sequence's chunks in running order (the forward: head first; the backward:
    last chunk first), the first chunk's output ``out`` (n, P) exact by construction; ``used``
    (n, P): the start message of each chunk's last run; ``settled`` (n,): False where a chunk
    is already queued for the next round or failed. Walking each chain, a chunk whose last run
    started exactly (``used`` equal bit for bit to the output of the chunk before it) has an
    exact output too; the first one that did not is returned, its exact start written to
    ``used``, and the walk of that chain stops there (what follows depends on it). An
    agreement reached from an inexact start (a predecessor's run from a guessed boundary that
    ran to its end) is thereby never taken as exact. Returns the chunk indices (int64)."""
    stale = []
    for ch in chains:
        if len(ch) < 2:
            continue
        prev = ch[0]
        for c in ch[1:]:
            if not settled[c]:
                break
            if not np.array_equal(used[c], out[prev]):
                used[c] = out[prev]
                stale.append(c)
                break
            prev = c
    return np.asarray(stale, dtype=np.int64)


def chunked_forward(
    obs,
    lengths,
    cuts,
    log_start,
    t1_pairs,
    end2_pairs,
    pair_i,
    pair_j,
    src_by_dst,
    a_by_dst,
    dst_ptr,
    growth,
    tiny,
    launch,
    delta=DELTA,
    rho=RHO,
    stride=STRIDE,
    max_rounds=MAX_ROUNDS,
):
    """log_lik (B,) of the sequences of obs (B, T, N) cut at ``cuts`` (``default_cuts``), and
    ok (B,): False where a lane collapsed or the bound may exceed MAX_ERROR relative (the
    caller recomputes those exactly). Also returns a dict of diagnostics: seconds of the first
    pass, the re-runs and the assembly, each chunk's frames, each sequence's relative bound,
    the re-run rounds and the frames each re-run took (round after round), and ``starts``
    (n_chunks, P): each non-head chunk's exact chart of frame t_lo - 1 (max 1; chunks in the
    order of ``cuts``, a sequence's valid where ok). A chunk whose
    re-run ran to its end sends the next chunk to another round; after ``max_rounds`` the
    sequences still waiting are left to the caller's exact kernels (ok False)."""
    plan = _Plan(lengths, cuts, stride)
    P = pair_i.shape[0]
    C = plan.seq.shape[0]
    tables = (log_start, t1_pairs, pair_i, pair_j, src_by_dst, a_by_dst, dst_ptr, growth, tiny)
    ref_vec = np.zeros((max(plan.n_ck, 1), P))
    ref_cum = np.zeros((max(plan.n_ck, 1), N_STATS))
    first_vec = np.zeros((C, P))
    first_stats = np.zeros((C, N_STATS))
    first_stop = np.zeros(C, dtype=np.int64)
    K = dst_ptr[-1]
    work = float((plan.t_hi - plan.t_lo).sum()) * K
    kern = launch(chunk_forward_lanes, work, C // LANES)
    clock = [time.perf_counter()]
    kern(
        obs,
        plan.seq,
        plan.t_lo,
        plan.t_hi,
        plan.head,
        np.ones((C, P)),
        plan.ck_base,
        stride,
        False,
        delta,
        rho,
        ref_vec,
        ref_cum,
        np.zeros(C),
        *tables,
        first_vec,
        first_stats,
        first_stop,
    )
    clock.append(time.perf_counter())
    end_top = first_stats[:, S_TOP].copy()
    # re-runs: round 1 every non-head chunk from the first pass's end of the chunk before it
    run_vec = np.zeros((C, P))
    run_stats = np.zeros((C, N_STATS))
    run_stop = np.full(C, -1, dtype=np.int64)
    pred = np.full(C, -1, dtype=np.int64)
    succ = np.full(C, -1, dtype=np.int64)
    for ch in plan.chunks:
        pred[ch[1:]] = ch[:-1]
        succ[ch[:-1]] = ch[1:]
    todo = np.flatnonzero(pred >= 0)
    starts = first_vec[np.maximum(pred, 0)]
    used = np.zeros((C, P))  # the start message of each chunk's last run
    rounds, lengths_run = 0, []
    while todo.size:
        rounds += 1
        used[todo] = starts[todo]
        sub = plan.subset(todo)
        Cs = sub["seq"].shape[0]
        st = np.ones((Cs, P))
        st[: todo.size] = starts[todo]
        vec, stats, stop = np.zeros((Cs, P)), np.zeros((Cs, N_STATS)), np.zeros(Cs, dtype=np.int64)
        etop = np.zeros(Cs)
        etop[: todo.size] = end_top[todo]
        n_frames = sub["t_hi"] - sub["t_lo"]
        kern = launch(chunk_forward_lanes, float(n_frames.sum()) * K, Cs // LANES)
        kern(
            obs,
            sub["seq"],
            sub["t_lo"],
            sub["t_hi"],
            np.zeros(Cs, dtype=np.bool_),
            st,
            sub["ck_base"],
            stride,
            True,
            delta,
            rho,
            ref_vec,
            ref_cum,
            etop,
            *tables,
            vec,
            stats,
            stop,
        )
        run_vec[todo], run_stats[todo], run_stop[todo] = vec[: todo.size], stats[: todo.size], stop[: todo.size]
        ran = np.where(stop[: todo.size] >= 0, stop[: todo.size] + 1, n_frames[: todo.size])
        lengths_run.append(ran)
        # a chunk that ran to its end: the chunk after it starts from its exact end, next round
        ran_out = todo[(run_stop[todo] < 0) & (run_stats[todo, S_BAD] == 0.0) & (succ[todo] >= 0)]
        nxt = succ[ran_out]
        starts[nxt] = run_vec[ran_out]
        # each chunk's output now: the first pass's where its re-run agreed, else the re-run's
        out = np.where((plan.head | (run_stop >= 0))[:, None], first_vec, run_vec)
        settled = (run_stats[:, S_BAD] == 0.0) & (first_stats[:, S_BAD] == 0.0)
        settled[nxt] = False
        stale = _stale_starts(plan.chunks, out, used, settled)
        starts[stale] = used[stale]
        todo = np.union1d(nxt, stale)
        if rounds >= max_rounds and todo.size:  # one chunk a round is the sequential cost:
            run_stats[todo, S_BAD] = 1.0  # leave those sequences to the exact kernels
            break
    clock.append(time.perf_counter())
    # per-sequence assembly
    B = len(plan.chunks)
    ll = np.full(B, NEG_INF)
    ok = np.zeros(B, dtype=np.bool_)
    bound = np.full(B, np.inf)
    exact_start = np.zeros((plan.n, P))  # each non-head chunk's exact chart at t_lo - 1
    log_growth = math.log(growth)
    for b, ch in enumerate(plan.chunks):
        h = ch[0]
        if first_stats[h, S_BAD]:
            continue
        s = first_stats[h, S_LOG]
        eps, alpha = 0.0, first_stats[h, S_FLUSH]
        vec = first_vec[h]
        bad = False
        for c in ch[1:]:
            if first_stats[c, S_BAD] or run_stats[c, S_BAD] or not np.array_equal(used[c], vec):
                bad = True
                break
            exact_start[c] = vec
            n = plan.t_hi[c] - plan.t_lo[c]
            su, fu = run_stats[c, S_LOG], run_stats[c, S_FLUSH]
            if run_stop[c] >= 0:
                i = run_stop[c]
                row = plan.ck_base[c] + (i + 1) // stride - 1
                corr = su - ref_cum[row, S_LOG]
                carried = alpha * math.exp(min(-corr, 700.0))
                eps = eps + delta + carried * (1.0 + delta)
                a_t = (1.0 + eps) * fu + carried * ref_cum[row, S_FLUSH] + run_stats[c, S_REST]
                log_g = (n - 1 - i) * log_growth + ref_cum[row, S_TOP] - first_stats[c, S_TOP]
                alpha = first_stats[c, S_FLUSH] + a_t * math.exp(min(log_g, 700.0))
                s += first_stats[c, S_LOG] + corr
                vec = first_vec[c]
            else:
                # the history's flushed mass through the guess's chart, or propagated directly
                carried = alpha * math.exp(min(first_stats[c, S_LOG] - su, 700.0)) * (P + first_stats[c, S_FLUSH])
                direct = alpha * math.exp(min(n * log_growth - run_stats[c, S_TOP], 700.0))
                alpha = (1.0 + eps) * fu + min(carried, direct)
                s += su
                vec = run_vec[c]
        if bad:
            continue
        with np.errstate(divide="ignore"):
            lz = np.log(vec) + end2_pairs
        m = lz.max()
        if not np.isfinite(m):
            continue
        z = m + math.log(np.exp(lz - m).sum())
        ll[b] = s + z
        err = eps + alpha * math.exp(min(max(end2_pairs.max(), -700.0) - z, 700.0))
        bound[b] = err
        ok[b] = np.isfinite(ll[b]) and err < MAX_ERROR
    clock.append(time.perf_counter())
    info = {
        "seconds": {"first pass": clock[1] - clock[0], "re-runs": clock[2] - clock[1], "assembly": clock[3] - clock[2]},
        "chunk_frames": plan.t_hi[: plan.n] - plan.t_lo[: plan.n],
        "bound": bound,
        "rounds": rounds,
        "rerun_frames": np.concatenate(lengths_run) if lengths_run else np.zeros(0, np.int64),
        "starts": exact_start,
    }
    return ll, ok, info


# ---------------------------------------------------------------------------------------
# Long posteriors: exact boundary messages from both sides, then the lane forward-backward
# over the chunks, each lane started from its chunk's exact start chart and ended on its
# exact end backward message.

ABS_AGREE = 1e-100  # backward re-runs: entries this far below the chart's maximum may differ
CONSISTENT = 1e-12  # l1 distance allowed between the two sides' pair posteriors at a boundary


@_jit
def chunk_backward_lanes(
    log_obs,
    seq,
    t_lo,
    t_hi,
    tail,
    start,
    ck_base,
    stride,
    compare,
    delta,
    ref_vec,
    end2_pairs,
    pair_j,
    dst,
    a_src,
    src_ptr,
    out_vec,
    bad,
    stop_at,
):
    """One backward pass over chunk lanes (tables as ``chunk_forward_lanes``; no head lanes).
    Lane c runs frames t = t_hi - 1 down to t_lo: beta_{t-1}(i, j) = sum_k a(i, j, k)
    b_k(x_t) beta_t(j, k), from the end weights where ``tail[c]`` (the sequence's last chunk)
    and else from start[c] (P,) as beta of frame t_hi - 1. The chart is a mantissa
    renormalised by its maximum every frame, entries below 1e-300 flushed. Local step i
    (giving beta of frame t_hi - 2 - i) is a checkpoint when (i + 1) % stride == 0. Without
    ``compare`` every lane runs to its end and writes its checkpoints into ref_vec; with it a
    non-tail lane stops at the first checkpoint where every entry is within relative
    ``delta`` (or ``ABS_AGREE`` absolute) of ref_vec; stop_at[c] that step, -1 when it ran to
    the end. Writes out_vec (C, P) the chart where the lane stopped (beta of frame t_lo - 1
    at the end) and bad[c] True where the chart's maximum fell below TINY_TOP or to zero."""
    w = LANES
    C = seq.shape[0]
    P = pair_j.shape[0]
    n_groups = C // w
    for g in _prange(n_groups):
        c0 = g * w
        n_max = 0
        for l in range(w):
            c = c0 + l
            n_max = max(n_max, t_hi[c] - t_lo[c])
        if n_max <= 0:
            continue
        bet = np.zeros((P, w))
        wq = np.empty((P, w))
        bn = np.empty((P, w))
        pr = np.empty((log_obs.shape[2], w))
        top = np.empty(w)
        active = np.zeros(w, dtype=np.bool_)
        e2 = np.empty(P)
        m = NEG_INF
        for p in range(P):
            m = max(m, end2_pairs[p])
        for p in range(P):
            e2[p] = math.exp(end2_pairs[p] - m) if math.isfinite(m) else 0.0
        for l in range(w):
            c = c0 + l
            stop_at[c] = -1
            bad[c] = False
            if t_hi[c] <= t_lo[c]:
                continue
            active[l] = True
            for p in range(P):
                bet[p, l] = e2[p] if tail[c] else start[c, p]
        for i in range(n_max):
            for l in range(w):
                c = c0 + l
                live = active[l] and i < t_hi[c] - t_lo[c]
                if not live:
                    for k in range(pr.shape[0]):
                        pr[k, l] = 0.0
                    continue
                t = t_hi[c] - 1 - i
                b = seq[c]
                mx = NEG_INF
                for k in range(pr.shape[0]):
                    mx = max(mx, log_obs[b, t, k])
                mx = mx if math.isfinite(mx) else 0.0
                for k in range(pr.shape[0]):
                    pr[k, l] = _exp_nonpos(log_obs[b, t, k] - mx)
            for q in range(P):
                k = pair_j[q]
                for l in range(w):
                    wq[q, l] = pr[k, l] * bet[q, l]
            for l in range(w):
                top[l] = 0.0
            for p in range(P):
                for l in range(w):
                    bn[p, l] = 0.0
                for r in range(src_ptr[p], src_ptr[p + 1]):
                    q = dst[r]
                    a = a_src[r]
                    for l in range(w):
                        bn[p, l] += a * wq[q, l]
                for l in range(w):
                    top[l] = bn[p, l] if bn[p, l] > top[l] else top[l]
            for l in range(w):
                c = c0 + l
                if not (active[l] and i < t_hi[c] - t_lo[c]):
                    top[l] = 0.0
                    continue
                if not top[l] >= TINY_TOP:
                    bad[c] = True
                    active[l] = False
                    top[l] = 0.0
                    continue
                top[l] = 1.0 / top[l]
            for p in range(P):
                for l in range(w):
                    v = bn[p, l] * top[l]
                    bet[p, l] = 0.0 if v <= 1e-300 else v
            for l in range(w):
                c = c0 + l
                if not active[l]:
                    continue
                n = t_hi[c] - t_lo[c]
                if i >= n:
                    continue
                last = i == n - 1
                if (i + 1) % stride == 0:
                    row = ck_base[c] + (i + 1) // stride - 1
                    if not compare:
                        for p in range(P):
                            ref_vec[row, p] = bet[p, l]
                    elif not tail[c]:
                        ok = True
                        for p in range(P):
                            ref = ref_vec[row, p]
                            if abs(bet[p, l] - ref) > delta * ref + ABS_AGREE:
                                ok = False
                                break
                        if ok:
                            stop_at[c] = i
                            last = True
                if last:
                    for p in range(P):
                        out_vec[c, p] = bet[p, l]
                    active[l] = False
            any_active = False
            for l in range(w):
                any_active = any_active or active[l]
            if not any_active:
                break


def chunked_backward(
    obs, plan: _Plan, end2_pairs, pair_j, dst, a_src, src_ptr, launch, delta=DELTA, stride=STRIDE, max_rounds=MAX_ROUNDS
):
    """Exact backward boundary messages of the chunks of ``plan``: ends (plan.n, P), each
    chunk's beta of its last frame t_hi - 1 (max 1; the sequence's last chunk gets the end
    weights), ok (B,) False for a sequence whose chart collapsed or whose re-runs kept
    running to their chunks' ends for ``max_rounds`` rounds, and diagnostics (seconds of the
    first pass and the re-runs, rounds, the frames each re-run took). The mirror image of the
    forward's boundaries: a first pass runs every non-head chunk back from a guessed all-ones
    message (a sequence's last chunk from its end weights, exact), then each chunk is re-run
    from the exact message of the chunk after it until it agrees with the first pass."""
    P = pair_j.shape[0]
    K = dst.shape[0]
    n = plan.n
    head = plan.head[:n]
    succ = np.full(n, -1, dtype=np.int64)
    for ch in plan.chunks:
        succ[ch[:-1]] = ch[1:]
    tail = succ < 0
    ends = np.zeros((n, P))
    m = end2_pairs.max() if P else 0.0
    ends[:] = np.exp(end2_pairs - m) if np.isfinite(m) else 0.0
    seq_bad = np.zeros(len(plan.chunks), dtype=np.bool_)
    body = np.flatnonzero(~head)  # chunks whose backward gives the end of the chunk before
    clock = [time.perf_counter()]
    info = {"rounds": 0, "rerun_frames": np.zeros(0, np.int64)}
    if body.size == 0:
        info["seconds"] = {"backward first pass": 0.0, "backward re-runs": 0.0}
        return ends, ~seq_bad, info
    ref_vec = np.zeros((max(plan.n_ck, 1), P))

    def run(idx, starts, compare):
        sub = plan.subset(idx)
        Cs = sub["seq"].shape[0]
        st = np.ones((Cs, P))
        st[: idx.size] = starts
        tl = np.zeros(Cs, dtype=np.bool_)
        tl[: idx.size] = tail[idx]
        vec, bad, stop = np.zeros((Cs, P)), np.zeros(Cs, dtype=np.bool_), np.zeros(Cs, dtype=np.int64)
        frames = sub["t_hi"] - sub["t_lo"]
        kern = launch(chunk_backward_lanes, float(frames.sum()) * K, Cs // LANES)
        kern(
            obs, sub["seq"], sub["t_lo"], sub["t_hi"], tl, st, sub["ck_base"], stride, compare, delta, ref_vec,
            end2_pairs, pair_j, dst, a_src, src_ptr, vec, bad, stop,
        )  # fmt: skip
        k = idx.size
        ran = np.where(stop[:k] >= 0, stop[:k] + 1, frames[:k])
        return vec[:k], bad[:k], stop[:k], ran

    first_vec, first_bad, _, _ = run(body, np.ones((body.size, P)), False)
    clock.append(time.perf_counter())
    out = np.zeros((n, P))
    bad = np.zeros(n, dtype=np.bool_)
    out[body], bad[body] = first_vec, first_bad
    pred = np.full(n, -1, dtype=np.int64)
    pred[succ[succ >= 0]] = np.flatnonzero(succ >= 0)
    # a chunk's exact backward end: the next chunk's output, where that one is exact
    exact = np.zeros(n, dtype=np.bool_)
    exact[body] = tail[body]  # a last chunk ran from the true end weights
    # round 1: every non-tail body chunk re-runs from the first pass's output of its successor
    todo = body[~tail[body]]
    starts = np.zeros((n, P))
    starts[todo] = out[succ[todo]]
    used = np.zeros((n, P))  # the start message of each chunk's last run
    chains = [ch[1:][::-1] for ch in plan.chunks]  # body chunks, the last (exact) first
    rounds, lengths_run = 0, []
    while todo.size:
        rounds += 1
        used[todo] = starts[todo]
        vec, b_bad, stop, ran = run(todo, starts[todo], True)
        lengths_run.append(ran)
        bad[todo] |= b_bad
        agreed = stop >= 0
        exact[todo[agreed & ~b_bad]] = True  # the first pass's output stands
        ran_out = todo[~agreed & ~b_bad]
        out[ran_out] = vec[~agreed & ~b_bad]
        exact[ran_out] = True
        # the chunk before one that ran to its end starts from that exact output, next round
        nxt = pred[ran_out]
        nxt = nxt[(nxt >= 0) & ~head[np.maximum(nxt, 0)]]
        starts[nxt] = out[succ[nxt]]
        exact[nxt] = False
        settled = ~bad
        settled[nxt] = False
        stale = _stale_starts(chains, out, used, settled)
        starts[stale] = used[stale]
        exact[stale] = False
        todo = np.union1d(nxt, stale)
        if rounds >= max_rounds and todo.size:
            exact[todo] = False
            break
    clock.append(time.perf_counter())
    for b, ch in enumerate(plan.chunks):
        body_b = ch[1:]
        if body_b.size and (bad[body_b].any() or not exact[body_b].all()):
            seq_bad[b] = True
    # chunk c's end message is the output of the chunk after it
    has_next = succ >= 0
    ends[has_next] = out[succ[has_next]]
    info["seconds"] = {"backward first pass": clock[1] - clock[0], "backward re-runs": clock[2] - clock[1]}
    info["rounds"] = rounds
    info["rerun_frames"] = np.concatenate(lengths_run) if lengths_run else np.zeros(0, np.int64)
    return ends, ~seq_bad, info


@_jit
def chunk_posteriors_lanes(
    obs_c,
    lengths,
    order,
    start_vec,
    has_start,
    end_vec,
    end_log,
    has_end,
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
    pair_out,
    tri_out,
    first_c,
    last_c,
):
    """``kernels.posteriors_lanes`` (per-lane triples) over chunk lanes with boundary
    messages: lane b reads obs_c[b] (C, Tm, N) (a chunk's frames, two frames before it for a
    chunk with a start chart), ``order`` the identity; a lane with ``has_start[b]`` starts from
    start_vec[b] at its frame 1, one with ``has_end[b]`` ends on end_vec[b] (mantissa) /
    end_log[b] (its log) instead of the end weights. Outputs per lane as there: log_lik (the
    log of the lane's last chart against its end message), lossy, gamma_out and pair_out
    (C, Tm, .), tri_out (C, K), first_c / last_c (C // LANES, P, LANES)."""
    w = LANES
    n_groups = lengths.shape[0] // w
    Tm = obs_c.shape[1]
    P = pair_i.shape[0]
    K = dst.shape[0]
    for j in _prange(n_groups):
        c = _alternate(j, n_groups)
        b0, l_max = _group_span(c, lengths)
        if l_max == 0:
            continue
        lo_c, pr_c, sh_c = _group_layout(obs_c, order, b0, l_max)
        fwd, rescale, back_at = _group_charts(l_max, P)
        _lanes_forward_chunk_at(
            lo_c, pr_c, sh_c, lengths, b0, log_start, log_end1, t1_pairs, end2_pairs, pair_i, pair_j,
            src_by_dst, a_by_dst, dst_ptr, growth, tiny, log_lik, lossy, True, fwd, rescale, back_at,
            start_vec, has_start, end_log, has_end,
        )  # fmt: skip
        live = np.zeros(w, dtype=np.bool_)
        for l in range(w):
            b = b0 + l
            live[l] = lengths[b] >= 2 and math.isfinite(log_lik[b]) and not lossy[b]
        tri_c = np.zeros((K, w))
        for attempt in range(2):  # a lane flagged by the backward: drop it, redo
            bad = _lanes_backward_chunk_at(
                lo_c, pr_c, sh_c, lengths, b0, order, end2_pairs, pair_i, pair_j, dst, a_src, src_ptr, tiny,
                fwd, rescale, back_at, live, True, gamma_out, pair_out, tri_c, first_c[c], last_c[c],
                end_vec, has_end,
            )  # fmt: skip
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
                gamma_out[order[b0 + l], :, :] = 0.0
                if pair_out.shape[1] == Tm:
                    pair_out[order[b0 + l], :, :] = 0.0
        for l in range(w):
            if live[l]:
                for r in range(K):
                    tri_out[b0 + l, r] = tri_c[r, l]


def chunked_posteriors(
    obs,
    lengths,
    cuts,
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
    launch,
    keep_pairs=True,
    delta=DELTA,
    stride=STRIDE,
    max_rounds=MAX_ROUNDS,
):
    """Posteriors of the sequences of obs (B, T, N) (each at least two frames) cut at ``cuts``:
    the exact boundary charts of ``chunked_forward`` and backward messages of
    ``chunked_backward``, then ``chunk_posteriors_lanes`` over the chunks. Returns a dict:
    log_lik (B,), ok (B,) (False: recompute that sequence exactly), gamma (B, T, N), pairs
    (B, T, P) (with ``keep_pairs``), tri (B, K), first / last (B, P) the pair posteriors of
    frame 1 and of each sequence's last frame, and ``info`` (seconds per part, re-run frames,
    rounds). When ``launch`` picks the serial twins (small work) the backward boundaries run on
    a second thread beside the forward ones. A sequence is certified when its forward bound is below MAX_ERROR, its backward
    boundaries were reached, no lane was flagged, and at every chunk boundary the pair
    posteriors of the chunk before (at its last frame) and of the chunk after (at the frame
    before its first, from its start chart) agree within ``CONSISTENT`` in l1: the boundary
    frame's posteriors weigh a boundary message's error by the paths it can affect, and no
    frame inside the chunk sees more of it than that."""
    B, T, N = obs.shape
    P, K = pair_i.shape[0], dst.shape[0]
    plan = _Plan(lengths, cuts, stride)
    clock = [time.perf_counter()]

    def backward():
        out = chunked_backward(
            obs, plan, end2_pairs, pair_j, dst, a_src, src_ptr, launch, delta=delta, stride=stride,
            max_rounds=max_rounds,
        )  # fmt: skip
        return out, time.perf_counter()

    # serial boundary passes (small work): the backward on a second thread beside the forward
    # (the kernels release the GIL; no parallel region runs, so no thread pool is shared)
    work = float((plan.t_hi - plan.t_lo).sum()) * dst_ptr[-1]
    side = None
    if num_threads() >= 2 and launch(chunk_forward_lanes, work, plan.seq.shape[0] // LANES) is not chunk_forward_lanes:
        side = ThreadPoolExecutor(max_workers=1)
        pending = side.submit(backward)
    ll, ok_f, finfo = chunked_forward(
        obs, lengths, cuts, log_start, t1_pairs, end2_pairs, pair_i, pair_j, src_by_dst, a_by_dst, dst_ptr,
        growth, tiny, launch, delta=delta, stride=stride, max_rounds=max_rounds,
    )  # fmt: skip
    clock.append(time.perf_counter())
    if side is not None:
        (ends, ok_b, binfo), t_b = pending.result()
        side.shutdown()
        clock.append(max(t_b, clock[-1]))
    else:
        (ends, ok_b, binfo), t_b = backward()
        clock.append(t_b)
    n = plan.n
    head = plan.head[:n]
    seq, t_lo, t_hi = plan.seq[:n], plan.t_lo[:n], plan.t_hi[:n]
    tail = np.zeros(n, dtype=np.bool_)
    tail[[ch[-1] for ch in plan.chunks]] = True
    off = np.where(head, 0, 2)  # a chunk with a start chart reads two frames before it
    lens_c = (t_hi - t_lo) + off
    Tm = int(lens_c.max())
    C = -(-n // LANES) * LANES
    obs_c = np.zeros((C, Tm, N), dtype=obs.dtype)
    for c in range(n):
        obs_c[c, : lens_c[c]] = obs[seq[c], t_lo[c] - off[c] : t_hi[c]]
    lengths_c = np.zeros(C, dtype=np.int64)
    lengths_c[:n] = lens_c
    start_vec = np.zeros((C, P))
    start_vec[:n] = finfo["starts"]
    has_start = np.zeros(C, dtype=np.bool_)
    has_start[:n] = ~head
    end_vec = np.zeros((C, P))
    end_vec[:n] = ends
    has_end = np.zeros(C, dtype=np.bool_)
    has_end[:n] = ~tail
    with np.errstate(divide="ignore"):
        end_log = np.log(end_vec)
    lossy_c = np.zeros(C, dtype=np.bool_)
    ll_c = np.full(C, NEG_INF)
    gamma_c = np.zeros((C, Tm, N))
    pairs_c = np.zeros((C, Tm, P)) if keep_pairs else np.zeros((1, 1, 1))
    tri_c = np.zeros((C, K))
    first_c = np.zeros((C // LANES, P, LANES))
    last_c = np.zeros((C // LANES, P, LANES))
    fb = launch(chunk_posteriors_lanes, 3.0 * float(lengths_c.sum()) * K, C // LANES)
    fb(
        obs_c, lengths_c, np.arange(C, dtype=np.int64), start_vec, has_start, end_vec, end_log, has_end,
        log_start, log_end1, t1_pairs, end2_pairs, pair_i, pair_j, src_by_dst, a_by_dst, dst_ptr, dst, a_src,
        src_ptr, growth, tiny, ll_c, lossy_c, gamma_c, pairs_c, tri_c, first_c, last_c,
    )  # fmt: skip
    clock.append(time.perf_counter())
    first_l = np.moveaxis(first_c, -1, 1).reshape(C, P)
    last_l = np.moveaxis(last_c, -1, 1).reshape(C, P)
    gamma = np.zeros((B, T, N))
    pairs = np.zeros((B, T, P)) if keep_pairs else None
    tri = np.zeros((B, K))
    first = np.zeros((B, P))
    last = np.zeros((B, P))
    ok = ok_f & ok_b
    gap = np.zeros(B)
    for b, ch in enumerate(plan.chunks):
        if not ok[b]:
            continue
        if lossy_c[ch].any() or not np.isfinite(ll_c[ch]).all():
            ok[b] = False
            continue
        if ch.size > 1:
            gap[b] = np.abs(last_l[ch[:-1]] - first_l[ch[1:]]).sum(1).max()
            if not gap[b] <= CONSISTENT:
                ok[b] = False
                continue
        for c in ch:
            o, m = off[c], t_hi[c] - t_lo[c]
            gamma[b, t_lo[c] : t_hi[c]] = gamma_c[c, o : o + m]
            if keep_pairs:
                pairs[b, t_lo[c] : t_hi[c]] = pairs_c[c, o : o + m]
        tri[b] = tri_c[ch].sum(0)
        first[b] = first_l[ch[0]]
        last[b] = last_l[ch[-1]]
    clock.append(time.perf_counter())
    info = {
        "seconds": {
            "forward boundaries": clock[1] - clock[0],
            "backward boundaries": clock[2] - clock[1],  # beyond the forward's when concurrent
            "lane posteriors": clock[3] - clock[2],
            "assembly": clock[4] - clock[3],
        },
        "forward": finfo,
        "forward_ok": ok_f,
        "concurrent": side is not None,
        "backward": binfo,
        "gap": gap,
    }
    return {
        "log_lik": ll,
        "ok": ok,
        "gamma": gamma,
        "pairs": pairs,
        "tri": tri,
        "first": first,
        "last": last,
        "info": info,
    }
