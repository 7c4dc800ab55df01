"""Per-stage breakdown of hmm2torch's CPU inference calls (and of dynamax's) for the benchmark.

``hmm2torch_stages(model, x, lengths, op)`` returns the public call of ``op`` (``"forward"``,
``"posteriors"``, ``"viterbi"`` through the model API, or ``"E-step"``:
``inference.expected_counts`` on the emission's densities) together with each stage of the
path that call takes on a CPU batch of at least ``LANES // 4`` sequences, as callables on
inputs prepared beforehand, so that a benchmark can time them interleaved:

- ``checks``: the input checks of the model API (sequences, finite densities);
- ``log_params``: the normalised log-parameters;
- ``densities``: ``emission.log_prob``;
- ``tables``: the kernels' transition tables and the length order of the lanes;
- ``kernel``: the lane kernel (``forward_log_lanes``, ``posteriors_lanes`` or
  ``viterbi_lanes``) with its outputs allocated beforehand; ``layout`` (inside it): the
  lane-major copy of the densities (and their exps) alone, run chunk by chunk as the kernel
  runs it (same threads); the recursion is kernel minus layout; ``forward half`` (inside
  the forward-backward kernel): its layout and lane forward with stored charts alone, so that
  the backward with the posteriors and counts is kernel minus forward half;
- ``exact``: the exact recomputation of the sequences the lane kernel flags (absent when it
  flags none, ``meta["flagged"]`` counts them);
- ``outputs``: the output allocation and assembly (numpy to torch, reorder, derived counts).

What the stages leave of the public call's time (Python dispatch, small torch ops) is the
caller's "rest". ``run_stage("kernel")`` returns what the kernel returns, which a test checks
against the public call (the stages measure the path the call takes).

``dynamax_stages(model, exp, x)``: the emission log-likelihoods alone and the filter /
smoother / posterior-mode scans alone on precomputed log-likelihoods (``jax.jit(jax.vmap)``).
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import torch

from .. import inference, kernels
from ..emissions.missing import check_sequences_missing
from ..kernels import LANES, _alternate, _group_charts, _group_layout, _group_log_obs, _group_span, _lanes_forward_chunk
from ..numba_jit import jit, prange

OPS = ("forward", "posteriors", "viterbi", "E-step")
STAGES = ("checks", "log_params", "densities", "tables", "kernel", "layout", "forward half", "exact", "outputs")


@jit
def lanes_layout_all(log_obs, lengths, order, with_exp):
    """The lane kernels' per-chunk layout alone: for each chunk of LANES lanes (one chunk per
    thread, in the kernels' order), ``_lanes_layout`` (``with_exp``: densities, shifts and
    exps, as the forward and forward-backward read them) or ``_lanes_log_obs`` (densities
    only, as the Viterbi reads them). Returns a sum over the first entries (keeps the work)."""
    B, T, N = log_obs.shape
    w = LANES
    n_chunks = lengths.shape[0] // w
    keep = 0.0
    for j in prange(n_chunks):
        b0, l_max = _group_span(_alternate(j, n_chunks), lengths)
        if l_max == 0:
            continue
        if with_exp:
            lo_c, pr_c, sh_c = _group_layout(log_obs, order, b0, l_max)
            keep += pr_c[0, 0, 0]
        else:
            lo_c = _group_log_obs(log_obs, order, b0, l_max)
            keep += lo_c[0, 0, 0]
    return keep


@jit
def lanes_forward_stored_all(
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
):
    """The first half of ``posteriors_lanes`` alone: per chunk (one per thread, in its order)
    the layout and the lane forward storing every frame's mantissa chart, as the
    forward-backward runs them before its backward. Returns log_lik per lane."""
    B, T, N = log_obs.shape
    w = LANES
    n_chunks = lengths.shape[0] // w
    P = pair_i.shape[0]
    log_lik = np.full(n_chunks * w, -np.inf)
    lossy = np.zeros(n_chunks * w, dtype=np.bool_)
    for j in prange(n_chunks):
        b0, l_max = _group_span(_alternate(j, n_chunks), lengths)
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
    return log_lik


class Stages:
    """The public call (``total``), its stages (name -> callable, in ``STAGES`` order, those
    that apply) and ``meta`` (``flagged``: sequences the lane kernel sends to the exact path)."""

    def __init__(self, total: Callable, stages: dict[str, Callable], meta: dict):
        self.total, self.stages, self.meta = total, stages, meta


def hmm2torch_stages(model, x: torch.Tensor, lengths: torch.Tensor, op: str) -> Stages:
    """Stages of ``op`` on ``model`` (an ``HMM2`` on CPU) for x (B, T, D), lengths (B,)."""
    if op not in OPS:
        raise ValueError(f"op: unknown {op!r} (use one of {', '.join(OPS)})")
    if x.device.type != "cpu" or not kernels.HAVE_NUMBA:
        raise ValueError("x: the stage breakdown covers the numba (CPU) path only")
    B, T, _ = x.shape
    if B < LANES // 4 or T < 2:
        raise ValueError(f"x: the stage breakdown covers the lane kernels (B >= {LANES // 4}, T >= 2)")
    em = model.emission
    with torch.no_grad():
        params = model.log_params()
        lo = em.log_prob(x)
    tb = inference._tables(params)
    order, lens_sorted = inference._length_order(lengths)
    o = order.numpy().astype(np.int64)
    obs = inference._obs(lo)
    lens = inference._np(lengths, np.int64)
    C = lens_sorted.shape[0] // LANES
    P, K = tb.pair_i.shape[0], tb.dst.shape[0]

    def checks():
        check_sequences_missing(x, lengths, em.n_features, model.dtype, model.device, "error")
        first_bad = kernels.first_bad_frame(obs, lens)
        return first_bad

    def tables():
        return inference._tables(params), inference._length_order(lengths)

    def log_params():
        with torch.no_grad():
            return model.log_params()

    def densities():
        with torch.no_grad():
            return em.log_prob(x)

    stages = {"checks": checks, "log_params": log_params, "densities": densities, "tables": tables}
    meta = {"flagged": 0}
    nograd = torch.no_grad

    def layout_stage(kernel, work, with_exp):
        drv = lanes_layout_all if kernels.launch(kernel, work, C) is kernel else lanes_layout_all.serial
        return lambda: drv(obs, lens_sorted, o, with_exp)

    if op == "forward":
        work = float(lens_sorted.sum()) * K
        fwd = kernels.launch(kernels.forward_log_lanes, work, C)
        lossy_s = np.zeros(lens_sorted.shape[0], dtype=np.bool_)

        def kernel():
            lossy_s[:] = False
            return fwd(obs, lens_sorted, o, *tb.lane_space(), tb.growth, kernels.LAYOUT_TINY, lossy_s)

        ll_s = kernel()
        lossy = np.zeros(B, dtype=np.bool_)
        lossy[o] = lossy_s[:B]

        def outputs():
            ll = np.empty(B)
            ll[o] = ll_s[:B]
            a0 = params.log_start.detach() + lo[:, 0].detach()
            return torch.from_numpy(ll).to(lo.dtype), a0

        stages.update(kernel=kernel, layout=layout_stage(kernels.forward_log_lanes, work, True))
        if lossy.any():
            stages["exact"] = lambda: inference._numba_forward(tb, lo, lens, False, lossy)
        stages["outputs"] = outputs
        meta["flagged"] = int(lossy.sum())

        def total():
            with nograd():
                return model.log_likelihood(x, lengths)

        return Stages(total, stages, meta)

    if op == "viterbi":
        work = float(lens_sorted.sum()) * K
        vit = kernels.launch(kernels.viterbi_lanes, work, C)
        states = np.full((B, T), -1, dtype=np.int64)

        def kernel():
            return vit(obs, lens_sorted, o, *tb.log_space(), states)

        score = kernel()

        def outputs():
            st = np.full((B, T), -1, dtype=np.int64)
            st_t, sc = torch.from_numpy(st), torch.from_numpy(score).to(lo.dtype)
            st_t[~torch.isfinite(sc)] = -1
            return st_t, sc

        stages.update(kernel=kernel, layout=layout_stage(kernels.viterbi_lanes, work, False), outputs=outputs)

        def total():
            with nograd():
                return model.viterbi(x, lengths)

        return Stages(total, stages, meta)

    # posteriors (pair posteriors kept) and the E-step (summed counts): the lane forward-backward
    keep_pairs = op == "posteriors"
    work = 3.0 * float(lens_sorted.sum()) * K
    fb = kernels.launch(kernels.posteriors_lanes, work, C)
    out_dt = obs.dtype

    def allocate():
        return dict(
            ll_s=np.full(C * LANES, -np.inf),
            lossy_s=np.zeros(C * LANES, dtype=np.bool_),
            gamma=np.zeros((B, T, lo.shape[2]), dtype=out_dt),
            pairs=np.zeros((B, T, P), dtype=out_dt) if keep_pairs else np.zeros((1, 1, 1), out_dt),
            tri=np.zeros((B, K)) if keep_pairs else np.zeros((C, K)),
            first_c=np.zeros((C, P, LANES)),
            last_c=np.zeros((C, P, LANES)),
        )

    a = allocate()

    def kernel():
        a["lossy_s"][:] = False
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
            keep_pairs,
            a["ll_s"],
            a["lossy_s"],
            a["gamma"],
            a["pairs"],
            a["tri"],
            a["first_c"],
            a["last_c"],
        )
        return a

    kernel()
    lossy = np.zeros(B, dtype=np.bool_)
    lossy[o] = a["lossy_s"][:B]
    snapshot = {k: v.copy() for k, v in a.items()}

    def outputs():
        allocate()  # the kernel's zero-filled outputs
        s = snapshot

        def unsort(a_c):
            lanes = np.moveaxis(a_c, -1, 1).reshape(C * LANES, *a_c.shape[1:-1])[:B]
            out = np.empty_like(lanes)
            out[o] = lanes
            return out

        ll = np.empty(B)
        ll[o] = s["ll_s"][:B]
        first, last = unsort(s["first_c"]), unsort(s["last_c"])
        one = (lens == 1) & np.isfinite(ll)
        if one.any():
            obs0 = lo[torch.from_numpy(one), 0].numpy()
            s["gamma"][one, 0] = inference._one_frame_posteriors(obs0, tb.log_start, tb.log_end1)
        cast = dict(dtype=lo.dtype)
        if keep_pairs:
            return inference._derived_counts(
                params,
                lengths,
                torch.from_numpy(ll).to(**cast),
                torch.from_numpy(s["gamma"]).to(**cast),
                torch.from_numpy(s["pairs"]).to(**cast),
                torch.from_numpy(s["tri"]).to(**cast),
            )
        good = np.isfinite(ll)
        g0 = s["gamma"][:, 0][good]
        f64 = dict(dtype=torch.float64)
        return (
            torch.from_numpy(ll).to(**cast),
            torch.from_numpy(s["gamma"]).to(**cast),
            torch.from_numpy(g0.sum(0)).to(**f64),
            torch.from_numpy(first[good].sum(0)).to(**f64),
            torch.from_numpy(s["tri"].sum(0)).to(**f64),
            torch.from_numpy(g0[lens[good] == 1].sum(0)).to(**f64),
            torch.from_numpy(last[good].sum(0)).to(**f64),
        )

    stages.update(kernel=kernel, layout=layout_stage(kernels.posteriors_lanes, work, True))
    drv = lanes_forward_stored_all if fb is kernels.posteriors_lanes else lanes_forward_stored_all.serial
    stages["forward half"] = lambda: drv(obs, lens_sorted, o, *tb.lane_space(), tb.growth, kernels.LAYOUT_TINY)
    if lossy.any():
        idx = np.flatnonzero(lossy)
        sub = lo[torch.from_numpy(idx)]
        stages["exact"] = lambda: inference._exact_fb(tb, sub, lens[idx])
    stages["outputs"] = outputs
    meta["flagged"] = int(lossy.sum())
    if keep_pairs:

        def total():
            with nograd():
                return model.posteriors(x, lengths)

    else:
        del stages["checks"]  # the E-step is called on densities: no model-API checks

        def total():
            with nograd():
                return inference.expected_counts(model.log_params(), em.log_prob(x), lengths)

    return Stages(total, stages, meta)


def dynamax_stages(model, exp, x: np.ndarray) -> dict[str, Callable]:
    """dynamax's parts as the benchmark's peer runs them (``jax.jit(jax.vmap)``, float32):
    ``densities`` (the N Gaussians per frame gathered to the expanded states) and, on those
    precomputed, ``forward scan`` (``hmm_filter``), ``posteriors scan`` (``hmm_smoother``) and
    ``viterbi scan`` (``hmm_posterior_mode``). Each callable blocks on its result."""
    import jax
    import jax.numpy as jnp
    from dynamax.hidden_markov_model.inference import hmm_filter, hmm_posterior_mode, hmm_smoother

    from .peers import _precision_factor

    u, const = _precision_factor(model.means, model.covs)
    means = jnp.asarray(model.means, dtype=jnp.float32)
    u = jnp.asarray(u, dtype=jnp.float32)
    const = jnp.asarray(const, dtype=jnp.float32)
    emit = jnp.asarray(exp.emit)
    init = jnp.asarray(exp.startprob, dtype=jnp.float32)
    trans = jnp.asarray(exp.transmat, dtype=jnp.float32)

    def loglik(xs):  # (T, D) -> (T, S), as DynamaxPeer
        y = jnp.einsum("td,nde->tne", xs, u) - jnp.einsum("nd,nde->ne", means, u)
        return (const - 0.5 * jnp.sum(y * y, axis=-1))[:, emit]

    smoother = getattr(hmm_smoother, "__wrapped__", hmm_smoother)
    dens = jax.jit(jax.vmap(loglik))
    fwd = jax.jit(jax.vmap(lambda ll: hmm_filter(init, trans, ll).marginal_loglik))
    post = jax.jit(jax.vmap(lambda ll: smoother(init, trans, ll, compute_trans_probs=False).smoothed_probs))
    vit = jax.jit(jax.vmap(lambda ll: hmm_posterior_mode(init, trans, ll)))
    X = jax.device_put(jnp.asarray(x, dtype=jnp.float32))
    LL = dens(X).block_until_ready()
    return {
        "densities": lambda: dens(X).block_until_ready(),
        "forward scan": lambda: fwd(LL).block_until_ready(),
        "posteriors scan": lambda: post(LL).block_until_ready(),
        "viterbi scan": lambda: vit(LL).block_until_ready(),
    }
