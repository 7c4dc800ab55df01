"""HMM2 inference as pure functions of tensors.

All functions take an ``HMM2Params`` (log-space parameters on a ``PairStructure``), the
emission log-likelihoods ``log_obs (B, T, N)`` of a padded batch and its ``lengths (B,)``.
Time indices below are 0-based: frame 0 uses the start probabilities, frame 1 the first-step
transitions, frames >= 2 the second-order ones.

Two backends compute the same quantities: ``"torch"`` (per-frame torch ops through a
semiring contraction; any device, differentiable by autograd through every frame) and
``"numba"`` (fused CPU time loops in ``hmm2torch.kernels``; results carry no gradient).
``backend="auto"`` takes numba for CPU tensors unless a gradient is being recorded through
the parameters or ``log_obs``. The log-likelihood (``forward`` / ``log_likelihood``) is
differentiable on every backend but ``"torch"`` through ``FusedLogLikelihood``: one fused
forward-backward without gradient (numba lanes on the CPU, the torch recursion elsewhere),
whose posteriors are the gradient.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from . import kernels, kernels_long
from .semiring import LogSemiring, MaxSemiring, finite_or_zero, logsumexp
from .structure import PairStructure
from .validation import NonFiniteError

NEG_INF = float("-inf")


class HMM2Params(NamedTuple):
    """Log-space parameters. ``log_trans2`` holds the values on ``structure.triples``."""

    log_start: torch.Tensor  # (N,)
    log_trans1: torch.Tensor  # (N, N)
    log_trans2: torch.Tensor  # (K,)
    log_end1: torch.Tensor  # (N,)   end weight after a 1-frame sequence
    log_end2: torch.Tensor  # (N, N) end weight of the last pair (q_{T-1}, q_T)
    structure: PairStructure


class TransitionProbs(NamedTuple):
    """Transition probabilities on a structure (zeros at structural zeros), as EM re-estimates
    them."""

    start: torch.Tensor  # (N,)
    trans1: torch.Tensor  # (N, N)
    trans2: torch.Tensor  # (K,) on structure.triples
    exit1: torch.Tensor  # (N,)  zeros without explicit exits
    exit2: torch.Tensor  # (P,) on structure.pairs, zeros without explicit exits


class ForwardResult(NamedTuple):
    log_lik: torch.Tensor  # (B,)
    alpha0: torch.Tensor  # (B, N)    log alpha at frame 0
    alpha: torch.Tensor | None  # (B, T, P) log alpha over pairs at frames >= 1


class Posteriors(NamedTuple):
    log_lik: torch.Tensor  # (B,)
    state_posteriors: torch.Tensor  # (B, T, N)  gamma_t(i); zero at padding
    pair_posteriors: torch.Tensor  # (B, T, P)  P(q_{t-1}, q_t | x); zero at t = 0, padding
    triple_counts: torch.Tensor  # (B, K)     sum_t eta_t(i, j, k) on structure triples
    start_counts: torch.Tensor  # (B, N)
    trans1_counts: torch.Tensor  # (B, N, N)
    end1_counts: torch.Tensor  # (B, N)
    end2_counts: torch.Tensor  # (B, N, N)
    structure: PairStructure

    @property
    def trans2_counts(self) -> torch.Tensor:
        """(B, N, N, N) expected second-order transition counts."""
        return self.structure.dense_triples(self.triple_counts)

    def pair_posteriors_dense(self) -> torch.Tensor:
        """(B, T, N, N) pair posteriors."""
        return self.structure.dense_pairs(self.pair_posteriors)


class ViterbiResult(NamedTuple):
    states: torch.Tensor  # (B, T) long, -1 at padding (and for impossible sequences)
    log_prob: torch.Tensor  # (B,)


# ----------------------------------------------------------------------------------------
# backend choice


def _needs_grad(params: HMM2Params, log_obs: torch.Tensor) -> bool:
    if not torch.is_grad_enabled():
        return False
    return log_obs.requires_grad or any(
        t.requires_grad
        for t in (params.log_start, params.log_trans1, params.log_trans2, params.log_end1, params.log_end2)
    )


def resolve_backend(backend: str, params: HMM2Params, log_obs: torch.Tensor) -> str:
    if backend not in ("auto", "torch", "numba"):
        raise ValueError(f"backend: unknown {backend!r} (use 'auto', 'torch' or 'numba')")
    if backend == "auto":
        ok = kernels.HAVE_NUMBA and log_obs.device.type == "cpu" and not _needs_grad(params, log_obs)
        return "numba" if ok else "torch"
    if backend == "numba":
        if not kernels.HAVE_NUMBA:
            raise ValueError("backend: 'numba' requested but numba is not installed")
        if log_obs.device.type != "cpu":
            raise ValueError(f"backend: 'numba' runs on CPU tensors, got {log_obs.device}")
    return backend


def _np(t: torch.Tensor, dtype=np.float64) -> np.ndarray:
    return np.ascontiguousarray(t.detach().cpu().numpy().astype(dtype, copy=False))


class _NumbaTables(NamedTuple):
    pair_i: np.ndarray
    pair_j: np.ndarray
    t1_pairs: np.ndarray
    end2_pairs: np.ndarray
    log_start: np.ndarray
    log_end1: np.ndarray
    log_a: np.ndarray
    a_src: np.ndarray  # exp(log_a), triples in source order
    dst: np.ndarray
    src_ptr: np.ndarray
    src_by_dst: np.ndarray
    a_by_dst: np.ndarray
    log_a_by_dst: np.ndarray
    dst_ptr: np.ndarray
    growth: float  # max(1, largest row sum of the second-order transitions)

    def log_space(self) -> tuple:
        """The tables every log-space recursion kernel takes after its inputs, in order: start and
        one-frame end weights, first-step and last-pair weights, the pairs' states, the incoming
        triples of each destination pair (sources, log weights) and their offsets."""
        return (
            self.log_start,
            self.log_end1,
            self.t1_pairs,
            self.end2_pairs,
            self.pair_i,
            self.pair_j,
            self.src_by_dst,
            self.log_a_by_dst,
            self.dst_ptr,
        )

    def lane_space(self) -> tuple:
        """``log_space`` with the triples' weights as probabilities (the lane kernels)."""
        return (*self.log_space()[:7], self.a_by_dst, self.dst_ptr)


def _tables(params: HMM2Params) -> _NumbaTables:
    s = params.structure.to("cpu")
    pi, pj = s.pairs[:, 0], s.pairs[:, 1]
    log_trans1 = params.log_trans1.detach().cpu()
    log_end2 = params.log_end2.detach().cpu()
    log_a = _np(params.log_trans2)
    by_dst = s.by_dst.numpy()
    return _NumbaTables(
        pair_i=pi.numpy(),
        pair_j=pj.numpy(),
        t1_pairs=_np(log_trans1[pi, pj]),
        end2_pairs=_np(log_end2[pi, pj]),
        log_start=_np(params.log_start),
        log_end1=_np(params.log_end1),
        log_a=log_a,
        a_src=np.exp(log_a),
        dst=s.dst.numpy(),
        src_ptr=s.src_ptr.numpy(),
        src_by_dst=np.ascontiguousarray(s.src.numpy()[by_dst]),
        a_by_dst=np.ascontiguousarray(np.exp(log_a)[by_dst]),
        log_a_by_dst=np.ascontiguousarray(log_a[by_dst]),
        dst_ptr=s.dst_ptr.numpy(),
        growth=float(max(1.0, np.bincount(s.src.numpy(), weights=np.exp(log_a), minlength=1).max(initial=0.0)))
        * (1 + 1e-9),
    )


# ----------------------------------------------------------------------------------------
# the torch recursion


def _pair_ids(params: HMM2Params, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    pairs = params.structure.pairs.to(device)
    return pairs[:, 0], pairs[:, 1]


def _contract(params: HMM2Params, chart: torch.Tensor, semiring) -> tuple[torch.Tensor, torch.Tensor | None]:
    """One time step of the recursion without emissions: chart (B, P) -> (B, P), and for the
    max semiring the source pair of each destination pair (B, P)."""
    s = params.structure
    n = s.n_states
    B = chart.shape[0]
    if s.dense:
        out = semiring.contract_dense(chart.reshape(B, n, n), params.log_trans2.reshape(n, n, n))
        if semiring is MaxSemiring:
            vals, arg_i = out  # (B, j, k)
            j = torch.arange(n, device=chart.device)[None, :, None]
            return vals.reshape(B, n * n), (arg_i * n + j).reshape(B, n * n)
        return out.reshape(B, n * n), None
    src, dst = s.src.to(chart.device), s.dst.to(chart.device)
    out = semiring.contract_sparse(chart, params.log_trans2, src, dst, s.n_pairs)
    if semiring is MaxSemiring:
        vals, arg = out
        return vals, src[arg.clamp(min=0)]
    return out, None


def _contract_backward(params: HMM2Params, v: torch.Tensor) -> torch.Tensor:
    """out[b, (i, j)] = logsumexp_k log_trans2[i, j, k] + v[b, (j, k)]."""
    s = params.structure
    n = s.n_states
    B = v.shape[0]
    if s.dense:
        a = params.log_trans2.reshape(n, n, n).permute(2, 1, 0)
        out = LogSemiring.contract_dense(v.reshape(B, n, n).transpose(1, 2), a)  # (B, j, i)
        return out.transpose(1, 2).reshape(B, n * n)
    src, dst = s.src.to(v.device), s.dst.to(v.device)
    return LogSemiring.contract_sparse(v, params.log_trans2, dst, src, s.n_pairs)


def _normalise(chart: torch.Tensor, offset: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Subtract each sequence's (detached) max from its chart and add it to the float64
    offset, so charts stay O(1) in float32 over any number of frames (the gradient is
    unchanged: the shift is a constant)."""
    m = finite_or_zero(chart.detach().amax(1))
    return chart - m[:, None], offset + m.double()


def _frame_shift(log_obs_t: torch.Tensor) -> torch.Tensor:
    """(B,) each frame's best log-density (detached; 0 where none is finite): emissions
    enter the recursions relative to it, so huge log-densities keep their relative
    precision (the shift goes into the float64 offsets)."""
    return finite_or_zero(log_obs_t.detach().amax(-1))


def _torch_forward(params: HMM2Params, log_obs: torch.Tensor, lengths: torch.Tensor, semiring, store: bool):
    """Returns (log_lik (B,) float64, alpha0 (B, N), charts, offsets, extra): with ``store``,
    charts (B, T, P) normalised per frame and offsets (B, T) float64 with
    alpha_t = charts[:, t] + offsets[:, t]; ``extra`` holds the back-pointers and the final
    scores for the max semiring."""
    B, T, N = log_obs.shape
    pi, pj = _pair_ids(params, log_obs.device)
    alpha0 = params.log_start + log_obs[:, 0]
    end2_pairs = params.log_end2[pi, pj]
    m0 = _frame_shift(log_obs[:, 0])
    a0 = params.log_start + (log_obs[:, 0] - m0[:, None])
    ll1 = semiring.reduce(a0 + params.log_end1, 1).double() + m0.double()
    if T == 1:
        return ll1, alpha0, None, None, ([], None)
    m1 = _frame_shift(log_obs[:, 1])
    offset = (m0 + m1).double()
    chart, offset = _normalise(a0[:, pi] + params.log_trans1[pi, pj] + (log_obs[:, 1] - m1[:, None])[:, pj], offset)
    charts, offsets = ([chart], [offset]) if store else (None, None)
    backptrs = []
    for t in range(2, T):
        new, bp = _contract(params, chart, semiring)
        m = _frame_shift(log_obs[:, t])
        new, new_offset = _normalise(new + (log_obs[:, t] - m[:, None])[:, pj], offset + m.double())
        active = t < lengths
        chart = torch.where(active[:, None], new, chart)
        offset = torch.where(active, new_offset, offset)
        if store:
            charts.append(chart)
            offsets.append(offset)
        if bp is not None:
            backptrs.append(bp)
    final = chart + end2_pairs
    ll2 = semiring.reduce(final, 1).double() + offset
    log_lik = torch.where(lengths == 1, ll1, ll2)
    if store:
        charts = torch.stack([torch.full_like(charts[0], NEG_INF)] + charts, 1)
        offsets = torch.stack([torch.zeros_like(offsets[0])] + offsets, 1)
    return log_lik, alpha0, charts, offsets, (backptrs, final)


# ----------------------------------------------------------------------------------------
# public functions


def _obs(log_obs: torch.Tensor) -> np.ndarray:
    """log_obs as a contiguous numpy array of its own dtype (the kernels read float32 or
    float64 and compute in float64)."""
    return np.ascontiguousarray(log_obs.detach().cpu().numpy())


def _shifted_exp(log_obs: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """(exp(log_obs - shift) float64 (B, T, N), shift (B, T)) with shift each frame's best
    emission (vectorised exps, done once outside the time loop)."""
    lo = log_obs.detach().double()
    shift = lo.amax(-1)
    shift = torch.where(torch.isfinite(shift), shift, torch.zeros_like(shift))
    prob = torch.exp(lo - shift[..., None])
    return prob.numpy(), shift.numpy()


def _length_order(lengths: torch.Tensor) -> tuple[torch.Tensor, np.ndarray]:
    """Sequences sorted by length (so each lane chunk holds similar lengths) and the sorted
    lengths padded with zeros to a multiple of ``kernels.LANES``."""
    lens = lengths.detach().cpu().long()
    order = torch.argsort(lens, stable=True)
    B = lens.shape[0]
    padded = np.zeros(-(-B // kernels.LANES) * kernels.LANES, dtype=np.int64)
    padded[:B] = lens[order].numpy()
    return order, padded


def _numba_forward(
    tb: _NumbaTables, log_obs: torch.Tensor, lens: np.ndarray, store: bool, todo: np.ndarray | None = None
):
    """The exact kernel; float64 numpy out: (log_lik (B,), alpha0 (B, N), alpha (B, T, P)
    and offset (B, T) or dummies), for the sequences in ``todo`` (all by default). The stored
    chart is shifted per frame: log alpha_t = alpha[:, t] + offset[:, t, None]."""
    B, T, _ = log_obs.shape
    P = tb.pair_i.shape[0]
    alpha = np.full((B, T, P), -np.inf) if store else np.empty((1, 1, 1))
    offset = np.zeros((B, T)) if store else np.empty((1, 1))
    todo = np.ones(B, dtype=np.bool_) if todo is None else todo
    fwd = kernels.launch(kernels.forward_exact, float(lens[todo].sum()) * tb.dst.shape[0], int(todo.sum()))
    ll, a0 = fwd(
        _obs(log_obs),
        lens,
        todo,
        *tb.log_space(),
        alpha,
        offset,
        store,
    )
    return ll, a0, alpha, offset


def _single_ok(tb: _NumbaTables) -> bool:
    """The single-sequence kernels take every finite log transition >= ``kernels.MIN_LOG_A``."""
    la = tb.log_a[np.isfinite(tb.log_a)]
    return la.size == 0 or float(la.min()) >= kernels.MIN_LOG_A


def _single_forward(tb: _NumbaTables, log_obs: torch.Tensor, lens: np.ndarray) -> np.ndarray:
    """log_lik (B,) float64 of few sequences through ``kernels.forward_single`` (one sequence
    per thread); the sequences it flags are redone by the exact kernel."""
    B = lens.shape[0]
    lossy = np.zeros(B, dtype=np.bool_)
    fwd = kernels.launch(kernels.forward_single, float(lens.sum()) * tb.dst.shape[0], B)
    ll = fwd(_obs(log_obs), lens, *tb.log_space()[:8], tb.a_by_dst, tb.dst_ptr, lossy)
    if lossy.any():
        exact, _, _, _ = _numba_forward(tb, log_obs, lens, False, lossy)
        ll[lossy] = exact[lossy]
    return ll


LONG_RUN = 4096  # fewer than LANES // 4 sequences, the longest at least this long: time-chunked lanes


def _long_forward(tb: _NumbaTables, log_obs: torch.Tensor, lens: np.ndarray, cuts: list | None = None) -> np.ndarray:
    """log_lik (B,) float64 of few long sequences through ``kernels_long.chunked_forward``
    (time chunks of each sequence in the lanes, boundaries made exact by re-runs); sequences of
    fewer than two frames, and those whose bound may matter, go to ``_single_forward`` (or the
    exact kernel)."""
    obs = _obs(log_obs)
    long = lens >= 2
    ll = np.full(lens.shape[0], NEG_INF)
    if long.any():
        idx = np.flatnonzero(long)
        sub_cuts = kernels_long.default_cuts(lens[idx]) if cuts is None else [cuts[i] for i in idx]
        ll_c, ok, _ = kernels_long.chunked_forward(
            obs[idx], lens[idx], sub_cuts, *_long_tables(tb), kernels.LAYOUT_TINY, kernels.launch
        )
        ll[idx] = ll_c
        long[idx] = ok
    redo = ~long
    if redo.any():
        idx = np.flatnonzero(redo)
        sub = log_obs[torch.from_numpy(idx)]
        if _single_ok(tb):
            ll[idx] = _single_forward(tb, sub, lens[idx])
        else:
            ll[idx] = _numba_forward(tb, sub, lens[idx], False)[0]
    return ll


def _long_tables(tb: _NumbaTables) -> tuple:
    """The tables ``kernels_long.chunked_forward`` takes after the chunks, up to ``tiny``."""
    return (
        tb.log_start,
        tb.t1_pairs,
        tb.end2_pairs,
        tb.pair_i,
        tb.pair_j,
        tb.src_by_dst,
        tb.a_by_dst,
        tb.dst_ptr,
        tb.growth,
    )


def forward(
    params: HMM2Params, log_obs: torch.Tensor, lengths: torch.Tensor, store: bool = False, backend: str = "auto"
) -> ForwardResult:
    """Log-space forward recursion. Returns ``log_lik (B,)`` and, with ``store``, the pair
    charts ``alpha (B, T, P)`` (frame 0 lies in ``alpha0 (B, N)``). When a gradient is being
    recorded (and no charts are stored), ``"auto"`` and ``"numba"`` compute ``log_lik``
    through ``FusedLogLikelihood`` (one fused forward-backward, the gradient from its
    posteriors); ``"torch"`` records autograd through the recursion."""
    if not store and backend in ("auto", "numba") and _needs_grad(params, log_obs):
        if backend == "numba":
            resolve_backend(backend, params, log_obs)
        ll = _differentiable_log_likelihood(params, log_obs, lengths, kernel=backend)
        return ForwardResult(ll, params.log_start + log_obs[:, 0], None)
    backend = resolve_backend(backend, params, log_obs)
    if backend == "numba" and not store and log_obs.shape[0] >= kernels.LANES // 4:
        tb = _tables(params)
        order, lens = _length_order(lengths)
        lossy_sorted = np.zeros(lens.shape[0], dtype=np.bool_)
        fwd_lanes = kernels.launch(
            kernels.forward_log_lanes, float(lens.sum()) * tb.dst.shape[0], lens.shape[0] // kernels.LANES
        )
        ll_sorted = fwd_lanes(
            _obs(log_obs),
            lens,
            order.numpy().astype(np.int64),
            *tb.lane_space(),
            tb.growth,
            kernels.LAYOUT_TINY,
            lossy_sorted,
        )
        B = order.shape[0]
        ll = np.empty(B)
        ll[order.numpy()] = ll_sorted[:B]
        lossy = np.zeros(B, dtype=np.bool_)
        lossy[order.numpy()] = lossy_sorted[:B]
        if lossy.any():  # a live entry was flushed: redo those sequences exactly
            exact, _, _, _ = _numba_forward(tb, log_obs, _np(lengths, np.int64), False, lossy)
            ll[lossy] = exact[lossy]
        a0 = params.log_start.detach() + log_obs[:, 0].detach()
        return ForwardResult(torch.from_numpy(ll).to(log_obs.dtype), a0, None)
    if backend == "numba" and not store:
        tb = _tables(params)
        lens = _np(lengths, np.int64)
        if lens.size and int(lens.max()) >= LONG_RUN and log_obs.shape[1] >= 2:
            ll = _long_forward(tb, log_obs, lens)  # few long sequences: time chunks in the lanes
            a0 = params.log_start.detach() + log_obs[:, 0].detach()
            return ForwardResult(torch.from_numpy(ll).to(log_obs.dtype), a0, None)
        if _single_ok(tb):  # few sequences: a mantissa chart over the live pairs, one per thread
            ll = _single_forward(tb, log_obs, lens)
            a0 = params.log_start.detach() + log_obs[:, 0].detach()
            return ForwardResult(torch.from_numpy(ll).to(log_obs.dtype), a0, None)
    if backend == "numba":
        ll, a0, alpha, offset = _numba_forward(_tables(params), log_obs, _np(lengths, np.int64), store)
        cast = dict(dtype=log_obs.dtype)
        if store:
            alpha = torch.from_numpy(alpha + offset[..., None]).to(**cast)
        return ForwardResult(torch.from_numpy(ll).to(**cast), torch.from_numpy(a0).to(**cast), alpha if store else None)
    ll, a0, charts, offsets, _ = _torch_forward(params, log_obs, lengths, LogSemiring, store)
    alpha = (charts.double() + offsets[..., None]).to(log_obs.dtype) if store else None
    return ForwardResult(ll.to(log_obs.dtype), a0, alpha)


def log_likelihood(
    params: HMM2Params, log_obs: torch.Tensor, lengths: torch.Tensor, method: str = "log", backend: str = "auto"
) -> torch.Tensor:
    """(B,) log p(x_b). ``method="log"`` runs the log-space recursion, ``"scaled"`` the
    scaled-probability one (numba backend only; faster, less robust to extreme emissions)."""
    if method == "log":
        return forward(params, log_obs, lengths, backend=backend).log_lik
    if method != "scaled":
        raise ValueError(f"method: unknown {method!r} (use 'log' or 'scaled')")
    if backend == "auto" and log_obs.device.type == "cpu" and kernels.HAVE_NUMBA:
        backend = "numba"  # the scaled path carries no gradient
    if resolve_backend(backend, params, log_obs) != "numba":
        raise ValueError("method: 'scaled' is implemented by the numba (CPU) backend only")
    tb = _tables(params)
    obs_prob, shift = _shifted_exp(log_obs)
    lens = _np(lengths, np.int64)
    scaled = kernels.launch(kernels.forward_scaled, float(lens.sum()) * tb.dst.shape[0], lens.shape[0])
    ll = scaled(
        obs_prob,
        shift,
        lens,
        np.exp(tb.log_start),
        np.exp(tb.log_end1),
        np.exp(tb.t1_pairs),
        np.exp(tb.end2_pairs),
        tb.pair_i,
        tb.pair_j,
        tb.src_by_dst,
        tb.a_by_dst,
        tb.dst_ptr,
    )
    return torch.from_numpy(ll).to(log_obs.dtype)


def _derived_counts(params: HMM2Params, lengths: torch.Tensor, log_lik, gamma, pair_post, tri):
    s = params.structure
    B = lengths.shape[0]
    one = (lengths == 1)[:, None]
    start_counts = gamma[:, 0]
    end1_counts = torch.where(one, gamma[:, 0], torch.zeros_like(gamma[:, 0]))
    if pair_post.shape[1] >= 2:
        trans1_counts = s.dense_pairs(pair_post[:, 1])
        last = pair_post[torch.arange(B, device=lengths.device), (lengths - 1).clamp(min=0)]
        end2_counts = s.dense_pairs(last)
    else:
        n = s.n_states
        trans1_counts = gamma.new_zeros(B, n, n)
        end2_counts = gamma.new_zeros(B, n, n)
    return Posteriors(log_lik, gamma, pair_post, tri, start_counts, trans1_counts, end1_counts, end2_counts, s)


def _one_frame_posteriors(log_obs0: np.ndarray, log_start: np.ndarray, log_end1: np.ndarray) -> np.ndarray:
    """gamma_0 (B1, N) of one-frame sequences of finite likelihood: the normalised
    start x emission x end weights, shifted by each frame's best emission first so that
    huge log-densities keep their relative precision."""
    lo = log_obs0.astype(np.float64)
    m = lo.max(1, keepdims=True)
    v = log_start[None] + (lo - np.where(np.isfinite(m), m, 0.0)) + log_end1[None]
    v = v - v.max(1, keepdims=True)
    e = np.exp(v)
    return e / e.sum(1, keepdims=True)


class _NumbaFB(NamedTuple):
    """Numba forward-backward results (numpy, original sequence order; float64 except the
    lane kernel's gamma and pairs, in log_obs's dtype)."""

    log_lik: np.ndarray  # (B,)
    gamma: np.ndarray  # (B, T, N)
    pairs: np.ndarray | None  # (B, T, P) when asked for
    tri: np.ndarray  # (B, K) per sequence, or (K,) summed over good sequences
    first: np.ndarray  # (B, P) pair posteriors of frame 1
    last: np.ndarray  # (B, P) pair posteriors of each sequence's last frame
    redone: np.ndarray  # (B,) bool: the lane kernel's bound sent it to the exact one


def _exact_fb(tb: _NumbaTables, log_obs: torch.Tensor, lens: np.ndarray) -> _NumbaFB:
    """The exact per-sequence kernels (one sequence per thread)."""
    obs = _obs(log_obs)
    B, T, N = obs.shape
    P, K = tb.pair_i.shape[0], tb.dst.shape[0]
    ll, _, alpha, _ = _numba_forward(tb, log_obs, lens, store=True)
    gamma = np.zeros((B, T, N))
    pair_post = np.zeros((B, T, P))
    tri = np.zeros((B, K))
    post_log = kernels.launch(kernels.posteriors_log, 2.0 * float(lens.sum()) * K, B)
    post_log(
        obs, lens, ll, alpha, tb.end2_pairs, tb.pair_i, tb.pair_j, tb.dst, tb.log_a, tb.src_ptr, gamma, pair_post, tri
    )
    one = (lens == 1) & np.isfinite(ll)
    if one.any():
        gamma[one, 0] = _one_frame_posteriors(obs[one, 0], tb.log_start, tb.log_end1)
    rows = np.arange(B)
    first = pair_post[:, 1] if T >= 2 else np.zeros((B, P))
    last = pair_post[rows, np.maximum(lens - 1, 0)] * (lens >= 2)[:, None]
    return _NumbaFB(ll, gamma, pair_post, tri, first, last, np.zeros(B, dtype=np.bool_))


def _split_fb(tb: _NumbaTables, log_obs: torch.Tensor, lens: np.ndarray) -> _NumbaFB:
    """The exact forward and backward of few sequences as two concurrent tasks
    (``kernels.forward_backward_tasks``), then their posteriors in time blocks over the
    threads (``kernels.combine_blocks``): the same results as ``_exact_fb``."""
    obs = _obs(log_obs)
    B, T, N = obs.shape
    P, K = tb.pair_i.shape[0], tb.dst.shape[0]
    todo = np.ones(B, dtype=np.bool_)
    alpha = np.full((B, T, P), -np.inf)
    offset = np.zeros((B, T))
    beta = np.full((B, T, P), -np.inf)
    bshift = np.zeros((B, T))
    ll = np.full(B, -np.inf)
    kernels.forward_backward_tasks(
        obs, lens, todo, *tb.log_space(), tb.dst, tb.log_a, tb.src_ptr, alpha, offset, beta, bshift, ll
    )
    n_blocks = 4
    block = max(1, -(-max(T - 1, 1) // n_blocks))
    gamma = np.zeros((B, T, N))
    pair_post = np.zeros((B, T, P))
    tri_b = np.zeros((B * n_blocks, K))
    kernels.combine_blocks(
        obs,
        lens,
        ll,
        alpha,
        beta,
        bshift,
        tb.pair_i,
        tb.pair_j,
        tb.dst,
        tb.log_a,
        tb.src_ptr,
        block,
        gamma,
        pair_post,
        tri_b,
    )
    tri = tri_b.reshape(B, n_blocks, K).sum(1)
    one = (lens == 1) & np.isfinite(ll)
    if one.any():
        gamma[one, 0] = _one_frame_posteriors(obs[one, 0], tb.log_start, tb.log_end1)
    rows = np.arange(B)
    first = pair_post[:, 1] if T >= 2 else np.zeros((B, P))
    last = pair_post[rows, np.maximum(lens - 1, 0)] * (lens >= 2)[:, None]
    return _NumbaFB(ll, gamma, pair_post, tri, first, last, np.zeros(B, dtype=np.bool_))


def _lanes_fb(
    tb: _NumbaTables, log_obs: torch.Tensor, lengths: torch.Tensor, keep_pairs: bool, per_sequence: bool = False
) -> _NumbaFB:
    """Lane forward-backward (``kernels.posteriors_lanes``); sequences it flags are redone by
    the exact kernels. Without ``keep_pairs`` no (B, T, P) array is formed and the triple
    counts come back summed over the sequences of finite log-likelihood, unless
    ``per_sequence`` asks for them per sequence (B, K) (per-lane accumulators, still no
    (B, T, P) array)."""
    per_sequence = per_sequence or keep_pairs
    B, T, N = log_obs.shape
    P, K = tb.pair_i.shape[0], tb.dst.shape[0]
    W = kernels.LANES
    order, lens_sorted = _length_order(lengths)
    obs = _obs(log_obs)
    C = lens_sorted.shape[0] // W
    o = order.numpy().astype(np.int64)
    out_dt = obs.dtype
    ll_s = np.full(C * W, -np.inf)
    lossy_s = np.zeros(C * W, dtype=np.bool_)
    gamma = np.zeros((B, T, N), dtype=out_dt)
    pairs = np.zeros((B, T, P), dtype=out_dt) if keep_pairs else np.zeros((1, 1, 1), out_dt)
    tri = np.zeros((B, K)) if per_sequence else np.zeros((C, K))
    first_c = np.zeros((C, P, W))
    last_c = np.zeros((C, P, W))
    fb = kernels.launch(kernels.posteriors_lanes, 3.0 * float(lens_sorted.sum()) * K, C)
    fb(
        obs,
        lens_sorted,
        o,
        *tb.lane_space(),
        tb.dst,
        tb.a_src,
        tb.src_ptr,
        tb.growth,
        kernels.LAYOUT_TINY,
        per_sequence,
        ll_s,
        lossy_s,
        gamma,
        pairs,
        tri,
        first_c,
        last_c,
    )

    def unsort(a_c):  # (C, ..., W) lanes -> (B, ...) in the original order
        lanes = np.moveaxis(a_c, -1, 1).reshape(C * W, *a_c.shape[1:-1])[:B]
        out = np.empty_like(lanes)
        out[o] = lanes
        return out

    ll, lossy = np.empty(B), np.zeros(B, dtype=np.bool_)
    ll[o], lossy[o] = ll_s[:B], lossy_s[:B]
    first, last = unsort(first_c), unsort(last_c)
    if not keep_pairs:
        pairs = None
    if not per_sequence:
        tri = tri.sum(0)
    lens = _np(lengths, np.int64)
    one = (lens == 1) & np.isfinite(ll)
    if one.any():
        obs0 = log_obs[torch.from_numpy(one), 0].detach().cpu().numpy()
        gamma[one, 0] = _one_frame_posteriors(obs0, tb.log_start, tb.log_end1)
    if lossy.any():  # the bound may matter: these sequences through the exact kernels
        idx = np.flatnonzero(lossy)
        ex = _exact_fb(tb, log_obs[torch.from_numpy(idx)], lens[idx])
        ll[idx], gamma[idx], first[idx], last[idx] = ex.log_lik, ex.gamma, ex.first, ex.last
        if keep_pairs:
            pairs[idx] = ex.pairs
        if per_sequence:
            tri[idx] = ex.tri
        else:
            tri = tri + ex.tri[np.isfinite(ex.log_lik)].sum(0)
    return _NumbaFB(ll, gamma, pairs, tri, first, last, lossy)


def _long_fb(tb: _NumbaTables, log_obs: torch.Tensor, lens: np.ndarray, keep_pairs: bool, cuts: list | None = None):
    """Forward-backward of few long sequences through ``kernels_long.chunked_posteriors``
    (time chunks in the lanes between exact boundary messages from both sides); sequences of
    fewer than two frames and those it does not certify go to the exact kernels. Triples per
    sequence (B, K); pairs (B, T, P) with ``keep_pairs``."""
    obs = _obs(log_obs)
    B, T, N = obs.shape
    P, K = tb.pair_i.shape[0], tb.dst.shape[0]
    ll = np.full(B, NEG_INF)
    gamma = np.zeros((B, T, N))
    pairs = np.zeros((B, T, P)) if keep_pairs else None
    tri = np.zeros((B, K))
    first, last = np.zeros((B, P)), np.zeros((B, P))
    done = np.zeros(B, dtype=np.bool_)
    idx = np.flatnonzero(lens >= 2)
    if idx.size:
        sub_cuts = kernels_long.default_cuts(lens[idx]) if cuts is None else [cuts[i] for i in idx]
        r = kernels_long.chunked_posteriors(
            obs[idx],
            lens[idx],
            sub_cuts,
            tb.log_start,
            tb.log_end1,
            tb.t1_pairs,
            tb.end2_pairs,
            tb.pair_i,
            tb.pair_j,
            tb.src_by_dst,
            tb.a_by_dst,
            tb.dst_ptr,
            tb.dst,
            tb.a_src,
            tb.src_ptr,
            tb.growth,
            kernels.LAYOUT_TINY,
            kernels.launch,
            keep_pairs=keep_pairs,
        )
        ok = r["ok"]
        if idx.size == B and ok.all():  # every sequence certified: no copies
            fields = ("log_lik", "gamma", "pairs", "tri", "first", "last")
            return _NumbaFB(*(r[k] for k in fields), np.zeros(B, dtype=np.bool_))
        good = idx[ok]
        ll[good], gamma[good], tri[good] = r["log_lik"][ok], r["gamma"][ok], r["tri"][ok]
        first[good], last[good] = r["first"][ok], r["last"][ok]
        if keep_pairs:
            pairs[good] = r["pairs"][ok]
        done[good] = True
    redo = np.flatnonzero(~done)
    if redo.size:
        sub, sub_lens = log_obs[torch.from_numpy(redo)], lens[redo]
        work = 2.0 * float(sub_lens.sum()) * K
        if kernels.launch(kernels.forward_backward_tasks, work, 2) is kernels.forward_backward_tasks:
            ex = _split_fb(tb, sub, sub_lens)
        else:
            ex = _exact_fb(tb, sub, sub_lens)
        ll[redo], gamma[redo], tri[redo], first[redo], last[redo] = ex.log_lik, ex.gamma, ex.tri, ex.first, ex.last
        if keep_pairs:
            pairs[redo] = ex.pairs
    return _NumbaFB(ll, gamma, pairs, tri, first, last, ~done)


def _numba_fb(
    params: HMM2Params, log_obs: torch.Tensor, lengths: torch.Tensor, keep_pairs: bool, per_sequence: bool = False
) -> _NumbaFB:
    """Numba forward-backward: lanes for batches of at least ``LANES // 4`` sequences, the
    exact per-sequence kernels for fewer (mostly empty lanes would cost more): time chunks of
    each sequence in the lanes when the longest has at least ``LONG_RUN`` frames (``_long_fb``),
    else the forward and the backward as two concurrent tasks when the work is large enough for
    the threads, else the fused one-thread kernels. Triple counts per sequence (B, K) with ``keep_pairs`` or
    ``per_sequence``, else summed (K,)."""
    tb = _tables(params)
    if log_obs.shape[0] >= kernels.LANES // 4 and log_obs.shape[1] >= 2:
        return _lanes_fb(tb, log_obs, lengths, keep_pairs, per_sequence)
    lens = _np(lengths, np.int64)
    work = 2.0 * float(lens.sum()) * tb.dst.shape[0]
    if lens.size and int(lens.max()) >= LONG_RUN and log_obs.shape[1] >= 2:
        ex = _long_fb(tb, log_obs, lens, keep_pairs)  # few long sequences: time chunks in the lanes
    elif kernels.launch(kernels.forward_backward_tasks, work, 2) is kernels.forward_backward_tasks:
        ex = _split_fb(tb, log_obs, lens)  # the forward and the backward on two cores
    else:
        ex = _exact_fb(tb, log_obs, lens)
    if keep_pairs:
        return ex
    if per_sequence:
        return ex._replace(pairs=None)
    tri = ex.tri[np.isfinite(ex.log_lik)].sum(0)
    return ex._replace(pairs=None, tri=tri)


def posteriors(params: HMM2Params, log_obs: torch.Tensor, lengths: torch.Tensor, backend: str = "auto") -> Posteriors:
    """Forward-backward: state, pair and expected triple counts, without ever materialising
    (B, T, N, N, N). Sequences of zero probability get zero posteriors and log_lik -inf."""
    backend = resolve_backend(backend, params, log_obs)
    if backend == "numba":
        fb = _numba_fb(params, log_obs, lengths, keep_pairs=True)
        cast = dict(dtype=log_obs.dtype)
        return _derived_counts(
            params,
            lengths,
            torch.from_numpy(fb.log_lik).to(**cast),
            torch.from_numpy(fb.gamma).to(**cast),
            torch.from_numpy(fb.pairs).to(**cast),
            torch.from_numpy(fb.tri).to(**cast),
        )
    return _torch_posteriors(params, log_obs, lengths)


class _Backward(NamedTuple):
    log_lik: torch.Tensor  # (B,)
    state_posteriors: torch.Tensor  # (B, T, N)
    pair_posteriors: torch.Tensor | None  # (B, T, P) when kept
    triple_counts: torch.Tensor  # (B, K)
    first_pairs: torch.Tensor  # (B, P) pair posteriors at frame 1
    last_pairs: torch.Tensor  # (B, P) pair posteriors at each sequence's last frame
    one_frame: torch.Tensor  # (B, N) gamma_0 of one-frame sequences (else 0)


def _torch_backward(params: HMM2Params, log_obs: torch.Tensor, lengths: torch.Tensor, keep_pairs: bool) -> _Backward:
    """Forward charts, then the backward pass with every frame's pair (and triple) posteriors
    normalised by their own sum, which equals p(x) in exact arithmetic: this cancels the
    rounding the recursions accumulate over long sequences and wide dynamic ranges. Runs on
    log_obs's device without host synchronisation."""
    B, T, N = log_obs.shape
    s = params.structure
    dev = log_obs.device
    pi, pj = _pair_ids(params, dev)
    ll, _, charts, _, _ = _torch_forward(params, log_obs, lengths, LogSemiring, store=True)
    ok = torch.isfinite(ll)
    zero = log_obs.new_zeros(())
    w1 = params.log_start + (log_obs[:, 0] - _frame_shift(log_obs[:, 0])[:, None]) + params.log_end1
    one_frame = torch.where(ok[:, None] & (lengths == 1)[:, None], torch.exp(w1 - logsumexp(w1, 1)[:, None]), zero)
    no_pairs = log_obs.new_zeros(B, s.n_pairs)
    if T == 1:
        return _Backward(
            ll,
            one_frame[:, None],
            log_obs.new_zeros(B, 1, s.n_pairs) if keep_pairs else None,
            log_obs.new_zeros(B, s.n_triples),
            no_pairs,
            no_pairs,
            one_frame,
        )
    end2_pairs = params.log_end2[pi, pj].expand(B, -1)
    src, dst = s.src.to(dev), s.dst.to(dev)
    beta = end2_pairs  # beta_t, shifted to max 0 every frame
    zero_offset = torch.zeros(B, dtype=torch.float64, device=dev)
    gammas: list[torch.Tensor] = [None] * T  # type: ignore[list-item]
    pair_post: list[torch.Tensor] = [None] * T  # type: ignore[list-item]
    tri = log_obs.new_zeros(B, s.n_triples)
    last = no_pairs
    first = no_pairs
    for t in range(T - 1, 0, -1):
        valid = (ok & (t < lengths))[:, None]
        joint = charts[:, t] + beta
        pp = torch.where(valid, torch.exp(joint - logsumexp(joint, 1)[:, None]), zero)
        gammas[t] = log_obs.new_zeros(B, N).index_add(1, pj, pp)
        last = torch.where((t == lengths - 1)[:, None], pp, last)
        if keep_pairs:
            pair_post[t] = pp
        if t == 1:
            first = pp
        if t >= 2:
            m = _frame_shift(log_obs[:, t])
            v = (log_obs[:, t] - m[:, None])[:, pj] + beta  # (B, P) over dst pairs
            eta = charts[:, t - 1][:, src] + params.log_trans2 + v[:, dst]
            eta = eta - logsumexp(eta, 1)[:, None]
            tri = tri + torch.where(valid, torch.exp(eta), zero)
            rec, _ = _normalise(_contract_backward(params, v), zero_offset)
            beta = torch.where((t - 1 >= lengths - 1)[:, None], end2_pairs, rec)
    gamma0 = log_obs.new_zeros(B, N).index_add(1, pi, first)
    gammas[0] = torch.where((lengths == 1)[:, None], one_frame, gamma0)
    pairs = None
    if keep_pairs:
        pair_post[0] = torch.zeros_like(first)
        pairs = torch.stack(pair_post, 1)  # (B, T, P)
    return _Backward(ll, torch.stack(gammas, 1), pairs, tri, first, last, one_frame)


# ----------------------------------------------------------------------------------------
# the differentiable log-likelihood: one fused forward-backward, gradients from its posteriors


class SequenceCounts(NamedTuple):
    """Per-sequence posteriors that make up the gradient of log p(x_b) (on log_obs's device):
    d log p / d log_obs[b, t, j] = state_posteriors[b, t, j], d / d log_start = gamma_0,
    d / d log_trans1 = first_pairs, d / d log_trans2 = triple_counts, d / d log_end1 = gamma_0
    of one-frame sequences, d / d log_end2 = last_pairs. Zero for sequences of log-likelihood
    -inf and at padding."""

    log_lik: torch.Tensor  # (B,) float64
    state_posteriors: torch.Tensor  # (B, T, N) gamma_t(j)
    first_pairs: torch.Tensor  # (B, P) P(q_0 = i, q_1 = j | x) on structure.pairs (0 if L = 1)
    triple_counts: torch.Tensor  # (B, K) sum_t eta_t(i, j, k) on structure.triples
    last_pairs: torch.Tensor  # (B, P) P(q_{L-2} = i, q_{L-1} = j | x) (0 if L = 1)


def sequence_counts(
    params: HMM2Params, log_obs: torch.Tensor, lengths: torch.Tensor, kernel: str = "auto"
) -> SequenceCounts:
    """One forward-backward pass without gradient, reduced to per-sequence counts: O(B T N +
    B K) memory out, never the (B, T, P) pair posteriors. ``kernel``: ``"numba"`` (the lane
    kernels, CPU), ``"torch"`` (the torch recursion, any device, nothing leaves it) or
    ``"auto"`` (numba for CPU tensors when it is installed)."""
    if kernel not in ("auto", "numba", "torch"):
        raise ValueError(f"kernel: unknown {kernel!r} (use 'auto', 'numba' or 'torch')")
    if kernel == "auto":
        kernel = "numba" if kernels.HAVE_NUMBA and log_obs.device.type == "cpu" else "torch"
    elif kernel == "numba":
        resolve_backend("numba", params, log_obs)  # the same errors as the backend
    with torch.no_grad():
        if kernel == "numba":
            fb = _numba_fb(params, log_obs, lengths, keep_pairs=False, per_sequence=True)
            np_dt = torch.empty(0, dtype=log_obs.dtype).numpy().dtype

            def cast(a: np.ndarray) -> torch.Tensor:  # numpy's cast: no torch dispatch
                return torch.from_numpy(np.ascontiguousarray(a, dtype=np_dt))

            return SequenceCounts(
                torch.from_numpy(fb.log_lik), cast(fb.gamma), cast(fb.first), cast(fb.tri), cast(fb.last)
            )
        bw = _torch_backward(params, log_obs, lengths, keep_pairs=False)
        return SequenceCounts(bw.log_lik, bw.state_posteriors, bw.first_pairs, bw.triple_counts, bw.last_pairs)


_DOUBLE_BACKWARD = (
    "log_likelihood: double backward (a gradient of the gradient, create_graph=True) through the "
    "fused forward-backward is not supported; use backend='torch' (autograd through the "
    "recursion) for higher-order derivatives"
)


def _first_order_only(backward):
    """Run ``backward`` without recording; raise ``_DOUBLE_BACKWARD`` when a graph of the
    backward is requested (create_graph=True: grad mode is on inside the backward), since the
    saved posteriors carry no dependence on the inputs and a second derivative through them
    would be silently wrong."""

    def wrapper(ctx, *grads):
        if torch.is_grad_enabled():
            raise RuntimeError(_DOUBLE_BACKWARD)
        with torch.no_grad():
            return backward(ctx, *grads)

    wrapper.__doc__ = backward.__doc__
    return wrapper


class FusedLogLikelihood(torch.autograd.Function):
    """log p(x_b) (B,) of an HMM2 as one autograd node.

    ``FusedLogLikelihood.apply(log_obs (B, T, N), log_start (N,), log_trans1 (N, N),
    log_trans2 (K,), log_end1 (N,), log_end2 (N, N), lengths (B,), structure, kernel)``.
    The forward runs one fused forward-backward without gradient (``sequence_counts``: the
    numba lane kernels on the CPU, the torch recursion on any other device) and saves only
    the state posteriors (B, T, N) and the per-sequence pair and triple counts (B, P), (B, K);
    the backward scales them by each sequence's incoming gradient and scatters them onto the
    parameter shapes (the gradient of a log-likelihood is a posterior). Sequences of
    log-likelihood -inf get zero gradient when their incoming gradient is zero and raise
    ``NonFiniteError`` otherwise. Gradients of the gradient are not available (a clear error
    when asked for)."""

    @staticmethod
    def forward(ctx, log_obs, log_start, log_trans1, log_trans2, log_end1, log_end2, lengths, structure, kernel):
        params = HMM2Params(log_start, log_trans1, log_trans2, log_end1, log_end2, structure)
        counts = sequence_counts(params, log_obs, lengths, kernel)
        ctx.structure = structure
        ctx.dtypes = [t.dtype for t in (log_obs, log_start, log_trans1, log_trans2, log_end1, log_end2)]
        ctx.shapes = [t.shape for t in (log_start, log_trans1, log_trans2, log_end1, log_end2)]
        ctx.save_for_backward(
            counts.log_lik.to(log_obs.device),
            counts.state_posteriors.to(log_obs.device),
            counts.first_pairs.to(log_obs.device),
            counts.triple_counts.to(log_obs.device),
            counts.last_pairs.to(log_obs.device),
            lengths,
        )
        return counts.log_lik.to(device=log_obs.device, dtype=log_obs.dtype)

    @staticmethod
    @_first_order_only
    def backward(ctx, grad_ll):
        log_lik, gamma, first, tri, last, lengths = ctx.saved_tensors
        s = ctx.structure
        need = ctx.needs_input_grad
        dev = gamma.device
        if dev.type == "cpu":
            return _fused_backward_cpu(ctx, grad_ll, log_lik, gamma, first, tri, last, lengths)
        finite = torch.isfinite(log_lik)
        if dev.type != "meta":  # a shape-only run has no values to check
            _refuse_impossible(~finite & (grad_ll != 0))
        g = torch.where(finite, grad_ll, torch.zeros_like(grad_ll)).to(gamma.dtype)
        dt_obs, dt_start, dt_t1, dt_t2, dt_e1, dt_e2 = ctx.dtypes
        N = s.n_states
        grads: list[torch.Tensor | None] = [None] * 9
        if need[0]:
            grads[0] = _scaled_posteriors(gamma, g).to(dt_obs)
        gamma0 = gamma[:, 0]
        if need[1]:
            grads[1] = (g @ gamma0).to(dt_start)
        if need[4]:
            grads[4] = (torch.where(lengths == 1, g, torch.zeros_like(g)) @ gamma0).to(dt_e1)
        if need[3]:
            grads[3] = (g @ tri.to(g.dtype)).to(dt_t2)
        if need[2] or need[5]:
            key = (s.pairs[:, 0] * N + s.pairs[:, 1]).to(dev)

            def on_pairs(per_pair: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
                out = per_pair.new_zeros(N * N).index_add(0, key, per_pair)
                return out.reshape(N, N).to(dtype)

            if need[2]:
                grads[2] = on_pairs(g @ first.to(g.dtype), dt_t1)
            if need[5]:
                grads[5] = on_pairs(g @ last.to(g.dtype), dt_e2)
        return tuple(grads)


def _refuse_impossible(bad) -> None:
    """``NonFiniteError`` naming the sequences of log-likelihood -inf that receive a nonzero
    gradient weight (``bad (B,)`` bool, a tensor or numpy array)."""
    if bool(bad.any()):
        idx = [int(i) for i in np.flatnonzero(np.asarray(bad.tolist() if torch.is_tensor(bad) else bad))]
        raise NonFiniteError(
            "gradient training: objective became non-finite: log-likelihood -inf (the model "
            f"cannot generate the sequence) at sequence(s) {idx[:10]}{' ...' if len(idx) > 10 else ''} "
            "with a nonzero gradient weight; leave such sequences out"
        )


def _fused_backward_cpu(ctx, grad_ll, log_lik, gamma, first, tri, last, lengths) -> tuple:
    """``FusedLogLikelihood.backward`` on the CPU in numpy: the same products as the torch
    path, on one thread (each torch op here would be a dispatch, and a matrix product may enter
    a parallel region, which a loaded machine makes cost milliseconds)."""
    s = ctx.structure
    need = ctx.needs_input_grad
    dt_obs, dt_start, dt_t1, dt_t2, dt_e1, dt_e2 = ctx.dtypes
    ll = log_lik.numpy()
    gl = grad_ll.detach().numpy()
    finite = np.isfinite(ll)
    _refuse_impossible(~finite & (gl != 0))
    gam = gamma.numpy()
    g = np.where(finite, gl, 0).astype(gam.dtype)
    weights = g[:, None]
    N = s.n_states
    grads: list[torch.Tensor | None] = [None] * 9

    def out(a: np.ndarray, dtype: torch.dtype) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a)).to(dtype)

    if need[0]:
        grads[0] = _scaled_posteriors(gamma, torch.from_numpy(g)).to(dt_obs)
    gamma0 = gam[:, 0]
    if need[1]:
        grads[1] = out((weights * gamma0).sum(0), dt_start)
    if need[4]:
        one = (lengths.numpy() == 1)[:, None]
        grads[4] = out(np.where(one, weights * gamma0, 0).sum(0), dt_e1)
    if need[3]:
        grads[3] = out((weights * tri.numpy().astype(g.dtype)).sum(0), dt_t2)
    if need[2] or need[5]:
        pairs = s.pairs.cpu().numpy()
        key = pairs[:, 0] * N + pairs[:, 1]  # distinct pairs: distinct keys

        def on_pairs(per_pair: np.ndarray, dtype: torch.dtype) -> torch.Tensor:
            dense = np.zeros(N * N, dtype=per_pair.dtype)
            dense[key] = per_pair
            return out(dense.reshape(N, N), dtype)

        if need[2]:
            grads[2] = on_pairs((weights * first.numpy().astype(g.dtype)).sum(0), dt_t1)
        if need[5]:
            grads[5] = on_pairs((weights * last.numpy().astype(g.dtype)).sum(0), dt_e2)
    return tuple(grads)


def _scaled_posteriors(gamma: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """gamma (B, T, N) scaled by each sequence's incoming gradient g (B,): gamma itself when
    every g is 1 (a summed log-likelihood: exact, no copy), on the CPU a numpy product (one
    thread: a torch elementwise op enters a parallel region, which a loaded machine makes
    cost milliseconds), else torch's."""
    if gamma.device.type == "cpu":
        g_np = g.numpy()
        if bool((g_np == 1).all()):
            return gamma
        return torch.from_numpy(gamma.numpy() * g_np.astype(gamma.numpy().dtype)[:, None, None])
    return gamma * g[:, None, None]


def _differentiable_log_likelihood(
    params: HMM2Params, log_obs: torch.Tensor, lengths: torch.Tensor, kernel: str = "auto"
) -> torch.Tensor:
    """(B,) log p(x_b) through ``FusedLogLikelihood`` (differentiable in log_obs and the five
    log-parameter tensors)."""
    return FusedLogLikelihood.apply(
        log_obs,
        params.log_start,
        params.log_trans1,
        params.log_trans2,
        params.log_end1,
        params.log_end2,
        lengths,
        params.structure,
        kernel,
    )


def _torch_posteriors(params: HMM2Params, log_obs: torch.Tensor, lengths: torch.Tensor) -> Posteriors:
    bw = _torch_backward(params, log_obs, lengths, keep_pairs=True)
    return _derived_counts(
        params, lengths, bw.log_lik.to(log_obs.dtype), bw.state_posteriors, bw.pair_posteriors, bw.triple_counts
    )


class ExpectedCounts(NamedTuple):
    """E-step sufficient statistics of a batch: per-sequence log-likelihoods and state
    posteriors, and the transition counts summed (float64) over the sequences of finite
    log-likelihood (impossible sequences contribute nothing). Counts live on the structure:
    no dense (N, N, N) tensor is formed."""

    log_lik: torch.Tensor  # (B,) -inf for sequences the model cannot generate
    state_posteriors: torch.Tensor  # (B, T, N) gamma_t(i); zero at padding, impossible seqs
    start_counts: torch.Tensor  # (N,)  sum_b gamma_0(i)
    trans1_counts: torch.Tensor  # (P,)  sum_b P(q_0 = i, q_1 = j | x) on structure.pairs
    triple_counts: torch.Tensor  # (K,)  sum_b sum_t eta_t(i, j, k) on structure.triples
    end1_counts: torch.Tensor  # (N,)  sum over one-frame sequences of gamma_0(i)
    end2_counts: torch.Tensor  # (P,)  sum_b P(q_{L-2} = i, q_{L-1} = j | x), L >= 2
    structure: PairStructure


def expected_counts(
    params: HMM2Params, log_obs: torch.Tensor, lengths: torch.Tensor, backend: str = "auto"
) -> ExpectedCounts:
    """Forward-backward reduced to the sufficient statistics of EM, without materialising the
    (B, T, P) pair posteriors. The torch backend keeps every tensor on log_obs's device."""
    backend = resolve_backend(backend, params, log_obs)
    if backend == "numba":
        fb = _numba_fb(params, log_obs, lengths, keep_pairs=False)
        good = np.isfinite(fb.log_lik)
        lens = _np(lengths, np.int64)
        g0 = fb.gamma[:, 0][good]
        f64 = dict(dtype=torch.float64)
        return ExpectedCounts(
            torch.from_numpy(fb.log_lik).to(log_obs.dtype),
            torch.from_numpy(fb.gamma).to(log_obs.dtype),
            torch.from_numpy(g0.sum(0)).to(**f64),
            torch.from_numpy(fb.first[good].sum(0)).to(**f64),
            torch.from_numpy(fb.tri).to(**f64),
            torch.from_numpy(g0[lens[good] == 1].sum(0)).to(**f64),
            torch.from_numpy(fb.last[good].sum(0)).to(**f64),
            params.structure,
        )
    bw = _torch_backward(params, log_obs, lengths, keep_pairs=False)
    f64 = torch.float64
    return ExpectedCounts(
        bw.log_lik.to(log_obs.dtype),
        bw.state_posteriors,
        bw.state_posteriors[:, 0].to(f64).sum(0),
        bw.first_pairs.to(f64).sum(0),
        bw.triple_counts.to(f64).sum(0),
        bw.one_frame.to(f64).sum(0),
        bw.last_pairs.to(f64).sum(0),
        params.structure,
    )


def viterbi(params: HMM2Params, log_obs: torch.Tensor, lengths: torch.Tensor, backend: str = "auto") -> ViterbiResult:
    """Most likely state path per sequence: states (B, T) padded with -1, log_prob (B,)."""
    backend = resolve_backend(backend, params, log_obs)
    B, T, N = log_obs.shape
    if backend == "numba":
        tb = _tables(params)
        if B < kernels.LANES // 4:  # few sequences: one per thread beats mostly empty lanes
            states = np.full((B, T), -1, dtype=np.int64)
            lens = _np(lengths, np.int64)
            vit = kernels.launch(kernels.viterbi, float(lens.sum()) * tb.dst.shape[0], B)
            score = vit(
                _obs(log_obs),
                lens,
                *tb.log_space(),
                states,
            )
            st, sc = torch.from_numpy(states), torch.from_numpy(score).to(log_obs.dtype)
            st[~torch.isfinite(sc)] = -1
            return ViterbiResult(st, sc)
        order, lens = _length_order(lengths)
        states = np.full((B, T), -1, dtype=np.int64)
        vit = kernels.launch(kernels.viterbi_lanes, float(lens.sum()) * tb.dst.shape[0], lens.shape[0] // kernels.LANES)
        score = vit(
            _obs(log_obs),
            lens,
            order.numpy().astype(np.int64),
            *tb.log_space(),
            states,
        )
        st, sc = torch.from_numpy(states), torch.from_numpy(score).to(log_obs.dtype)
        st[~torch.isfinite(sc)] = -1
        return ViterbiResult(st, sc)
    with torch.no_grad():
        return _torch_viterbi(params, log_obs, lengths)


def _torch_viterbi(params: HMM2Params, log_obs, lengths) -> ViterbiResult:
    B, T, N = log_obs.shape
    dev = log_obs.device
    pi, pj = _pair_ids(params, dev)
    ll, alpha0, _, _, extra = _torch_forward(params, log_obs, lengths, MaxSemiring, store=False)
    ll = ll.to(log_obs.dtype)
    states = torch.full((B, T), -1, dtype=torch.long, device=dev)
    rows = torch.arange(B, device=dev)
    first = (alpha0 + params.log_end1).argmax(1)
    states[:, 0] = first
    if T >= 2:
        backptrs, final = extra
        cur = final.argmax(1)  # (B,) best last pair
        last = (lengths - 1).clamp(min=1)
        multi = lengths >= 2
        states[rows[multi], last[multi]] = pj[cur][multi]
        states[rows[multi], last[multi] - 1] = pi[cur][multi]
        for t in range(T - 1, 1, -1):
            active = multi & (t <= lengths - 1)
            prev = backptrs[t - 2].gather(1, cur[:, None]).squeeze(1)
            cur = torch.where(active, prev, cur)
            states[:, t - 2] = torch.where(active, pi[cur], states[:, t - 2])
    pad = torch.arange(T, device=dev)[None, :] >= lengths[:, None]
    states[pad] = -1
    states[~torch.isfinite(ll)] = -1
    return ViterbiResult(states, ll)


# ----------------------------------------------------------------------------------------
# normalised log-parameters as one autograd node (the gradient path of HMM2.log_params)


def _np64(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().numpy().astype(np.float64, copy=False)


def _group_lse(vals: np.ndarray, group: np.ndarray, n_groups: int, extra: np.ndarray | None) -> np.ndarray:
    """(n_groups,) log sum exp of ``vals`` per ``group`` (and of ``extra (n_groups,)``), 0 where a
    group holds no finite value."""
    top = np.full(n_groups, NEG_INF)
    np.maximum.at(top, group, vals)
    if extra is not None:
        top = np.maximum(top, extra)
    top = np.where(np.isfinite(top), top, 0.0)
    tot = np.zeros(n_groups)
    np.add.at(tot, group, np.exp(vals - top[group]))
    if extra is not None:
        tot += np.exp(extra - top)
    with np.errstate(divide="ignore"):
        return np.where(tot > 0, np.log(np.where(tot > 0, tot, 1.0)) + top, 0.0)


class _LogParamsPlan(NamedTuple):
    n: int
    src: np.ndarray  # (K,) source pair of each triple
    key: np.ndarray  # (P,) i * N + j of each pair
    end: str
    masks: tuple  # start (N,), trans1 (N, N), trans2 (K,), exit1 (N,) | None, exit2 (P,) | None: bool arrays
    final: np.ndarray | None  # (N,) bool for end="final"


class NormalisedLogParams(torch.autograd.Function):
    """The normalised log-parameters of an HMM2 from its logits as one autograd node (CPU):
    ``apply(start (N,), trans1 (N, N), trans2 (K,), exit1 (N,), exit2 (P,), plan)`` ->
    ``(log_start, log_trans1, log_trans2, log_end1, log_end2 (N, N))``; each allowed logit
    group (the start, a row of trans1 with its exit1, the triples of a source pair with its
    exit2) is log-softmax normalised, disallowed entries are -inf. The backward is the
    log-softmax's, group by group: g_i - p_i * (sum of the group's incoming gradients),
    zero on disallowed entries and on empty groups. ``end`` other than ``"exit"``: exit logits
    are ignored and the ends are constants."""

    @staticmethod
    def forward(ctx, start, trans1, trans2, exit1, exit2, plan: _LogParamsPlan):
        N, src, key = plan.n, plan.src, plan.key
        m_s, m_t1, m_t2, m_e1, m_e2 = plan.masks
        s = np.where(m_s, _np64(start), NEG_INF)
        t1 = np.where(m_t1, _np64(trans1), NEG_INF)
        t2 = np.where(m_t2, _np64(trans2), NEG_INF)
        P = key.shape[0]
        exit_ = plan.end == "exit"
        e1 = np.where(m_e1, _np64(exit1), NEG_INF) if exit_ else None
        e2 = np.where(m_e2, _np64(exit2), NEG_INF) if exit_ else None
        zs = _group_lse(s, np.zeros(N, np.int64), 1, None)[0] if np.isfinite(s).any() else NEG_INF
        rows = np.repeat(np.arange(N), N)
        z1 = _group_lse(t1.reshape(-1), rows, N, e1)
        z2 = _group_lse(t2, src, P, e2)
        with np.errstate(invalid="ignore"):
            log_start = s - zs
        log_t1 = t1 - z1[:, None]
        log_t2 = t2 - z2[src]
        if exit_:
            log_e1 = e1 - z1
            log_e2 = np.full(N * N, NEG_INF)
            log_e2[key] = e2 - z2
            log_e2 = log_e2.reshape(N, N)
        elif plan.end == "final":
            log_e1 = np.where(plan.final, 0.0, NEG_INF)
            log_e2 = np.broadcast_to(log_e1[None, :], (N, N)).copy()
        else:
            log_e1, log_e2 = np.zeros(N), np.zeros((N, N))
        ctx.plan = plan
        ctx.dtypes = [None if t is None else t.dtype for t in (start, trans1, trans2, exit1, exit2)]
        ctx.device = start.device
        ctx.probs = (np.exp(log_start), np.exp(log_t1), np.exp(log_t2))
        ctx.exit_probs = (np.exp(log_e1), np.exp(e2 - z2)) if exit_ else None
        dt, dev = start.dtype, start.device
        out = [
            torch.from_numpy(np.ascontiguousarray(a)).to(device=dev, dtype=dt)
            for a in (log_start, log_t1, log_t2, log_e1, log_e2)
        ]
        if not exit_:
            for t in out[3:]:
                ctx.mark_non_differentiable(t)
        return tuple(out)

    @staticmethod
    def backward(ctx, g_s, g_t1, g_t2, g_e1, g_e2):
        if torch.is_grad_enabled():
            raise RuntimeError("log_params: double backward through NormalisedLogParams is not supported")
        plan = ctx.plan
        N, src, key = plan.n, plan.src, plan.key
        m_s, m_t1, m_t2, m_e1, m_e2 = plan.masks
        p_s, p_t1, p_t2 = ctx.probs

        def arr(g, shape):
            return np.zeros(shape) if g is None else _np64(g).reshape(shape)

        gs, gt1, gt2 = arr(g_s, (N,)), arr(g_t1, (N, N)), arr(g_t2, (src.shape[0],))
        P = key.shape[0]
        grad_s = np.where(m_s, gs - p_s * gs.sum(), 0.0)
        G1 = gt1.sum(1)
        G2 = np.zeros(P)
        np.add.at(G2, src, gt2)
        grads_e = [None, None]
        if plan.end == "exit":
            ge1 = arr(g_e1, (N,))
            ge2 = arr(g_e2, (N * N,))[key]
            G1 = G1 + ge1
            G2 = G2 + ge2
            p_e1, p_e2 = ctx.exit_probs
            grads_e = [np.where(m_e1, ge1 - p_e1 * G1, 0.0), np.where(m_e2, ge2 - p_e2 * G2, 0.0)]
        grad_t1 = np.where(m_t1, gt1 - p_t1 * G1[:, None], 0.0)
        grad_t2 = np.where(m_t2, gt2 - p_t2 * G2[src], 0.0)
        dev = ctx.device

        def back(a, dtype):
            return None if a is None else torch.from_numpy(np.ascontiguousarray(a)).to(device=dev, dtype=dtype)

        d = ctx.dtypes
        return (
            back(grad_s, d[0]),
            back(grad_t1, d[1]),
            back(grad_t2, d[2]),
            back(grads_e[0], d[3]),
            back(grads_e[1], d[4]),
            None,
        )


def log_params_plan(
    structure: PairStructure, end: str, masks: tuple, final_mask: torch.Tensor | None
) -> _LogParamsPlan:
    """The constant part of :class:`NormalisedLogParams` for a structure, an ending and the
    allowed-entry masks (start, trans1, trans2, exit1, exit2; the exit masks None unless
    ``end="exit"``)."""
    N = structure.n_states
    key = (structure.pairs[:, 0] * N + structure.pairs[:, 1]).cpu().numpy()
    m = tuple(None if t is None else t.detach().cpu().numpy().astype(bool) for t in masks)
    fin = None if final_mask is None else final_mask.detach().cpu().numpy().astype(bool)
    return _LogParamsPlan(N, structure.src.cpu().numpy().astype(np.int64), key.astype(np.int64), end, m, fin)
