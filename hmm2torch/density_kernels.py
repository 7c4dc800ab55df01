"""Fused Gaussian-mixture log-densities on the CPU (numba), full, diagonal and spherical.

One pass over the frames gives, for every state ``n`` of an ``N``-state, ``M``-component
mixture, the log-density ``log b_n(x) = logsumexp_m (log c_nm + log N(x; mu_nm, Sigma_nm))``
and, when asked, the component responsibilities ``softmax_m`` of the same terms (what the
E-step accumulates), without the (F, N, M) component densities ever going through memory.

Layout of the kernels: frames are taken in blocks of ``BLOCK``, each block copied once,
transposed (dimension-major) and centred, so that every inner loop runs over the block's
frames (the SIMD axis). A full covariance's whitened residual ``z = L^-1 (x - mu)`` is formed
four rows at a time from four columns at a time: the four frame values and the sixteen factor
entries of a tile sit in registers, each loaded frame value feeds four fused multiply-adds, and
each row's running sum passes through an L1-resident block buffer once per four columns.
Squares are summed on the fly. The mixture's logsumexp and softmax use an exponential and a
logarithm written out in arithmetic (``_exp_nonpos``, ``_log_sum``) that LLVM vectorises like
the rest. Parallel kernels take groups of blocks per thread and have serial twins
(``launch_robust`` picks one by the amount of work and, when the machine's cores are all
busy, takes the serial one).

Levels:

- ``gaussian_full_mixture`` / ``gaussian_diag_mixture``: the numba kernels, on whitening
  factors, means, log-normalisers (arrays in, arrays written).
- ``full_mixture_factors`` / ``diag_mixture_factors``: those factors from log weights, means
  and covariance factors (float64 numpy).
- ``mixture_moments`` / ``mixture_statistics``: the weighted sufficient statistics of frames
  under state weights and component responsibilities (E-step accumulation, the densities'
  gradient), in one pass over the frames as stored.
- ``mixture_log_densities``: the torch-level entry (tensors in, tensors out, no gradient);
  ``mixture_log_densities_many``: several mixtures, each on its own frames, in one kernel call
  (``gaussian_full_mixture_groups`` / ``gaussian_diag_mixture_groups``).

The single-Gaussian kernels ``gaussian_quad``, ``gaussian_full_lanes`` and
``gaussian_diag_logprob`` (per component, no mixture reduction) are kept for their callers.
"""

from __future__ import annotations

import math
import os

import numpy as np
import torch

from .constants import LOG_2PI
from .numba_jit import HAVE_NUMBA, jit, jit_serial, launch, prange

COVARIANCE_TYPES = ("full", "diag", "spherical")
# The statistics kernel goes parallel from this many multiply-adds (a parallel region's
# wake-up and end barrier cost far more than the threads gain on smaller calls).
MOMENTS_PARALLEL_WORK = 20_000_000
_CPU_COUNT = os.cpu_count() or 1  # read once (the call reads /sys: a fraction of a millisecond)
BLOCK = 64  # frames per block: the SIMD axis of every inner loop
GROUP = 8  # blocks per parallel work item (buffers are allocated once per group)
EXP_FLUSH = -708.0  # _exp_nonpos returns 0 below this (exp(-708) ~ 3e-308, the normal range)

if HAVE_NUMBA:
    from llvmlite import ir
    from numba import types as nbtypes
    from numba.extending import intrinsic

    @intrinsic
    def _float_bits(typingctx, value):
        """The IEEE-754 bits of a float64 as an int64 (a register reinterpretation)."""
        if value != nbtypes.float64:
            return None

        def codegen(context, builder, signature, args):
            return builder.bitcast(args[0], ir.IntType(64))

        return nbtypes.int64(nbtypes.float64), codegen

    @intrinsic
    def _bits_float(typingctx, bits):
        """The float64 whose IEEE-754 bits are the int64 ``bits``."""
        if bits != nbtypes.int64:
            return None

        def codegen(context, builder, signature, args):
            return builder.bitcast(args[0], ir.DoubleType())

        return nbtypes.float64(nbtypes.int64), codegen

else:  # pragma: no cover

    def _float_bits(value):
        return int(np.array(value, dtype=np.float64).view(np.int64))

    def _bits_float(bits):
        return float(np.array(bits, dtype=np.int64).view(np.float64))


_MAGIC = 6755399441055744.0  # 1.5 * 2^52: adding it rounds a float64 of size < 2^51 to an integer
_MAGIC_BITS = 0x4338000000000000  # its bits: bits(_MAGIC + k) - _MAGIC_BITS = k
_LOG2E = 1.4426950408889634
_LN2_HI = 0.6931471803691238  # ln 2 in two parts (Cody-Waite): k * _LN2_HI is exact for |k| < 2^21
_LN2_LO = 1.9082149292705877e-10
_SQRT2 = 1.4142135623730951
_MANTISSA = 0x000FFFFFFFFFFFFF
_ONE_BITS = 0x3FF0000000000000


@jit_serial(fastmath={"contract"}, inline="always")
def _exp_nonpos(d):
    """exp(d) for d <= 0 (float64, a few ulp), 0 below EXP_FLUSH and for -inf; branch-free,
    so that loops over it vectorise. Inlined, it takes its caller's fastmath flags: call it (and
    ``_log_sum``) only from kernels compiled with ``{"contract"}`` at most, since reassociation
    removes the rounding trick (``_MAGIC``) and the result is wrong by far more than an ulp."""
    dc = d if d > EXP_FLUSH else EXP_FLUSH
    y = dc * _LOG2E + _MAGIC
    kf = y - _MAGIC
    k = _float_bits(y) - _MAGIC_BITS
    r = (dc - kf * _LN2_HI) - kf * _LN2_LO  # |r| <= ln2 / 2
    p = 1.0 / 6227020800.0  # Taylor series of exp to r^13 (the next term is below 1e-17)
    p = p * r + 1.0 / 479001600.0
    p = p * r + 1.0 / 39916800.0
    p = p * r + 1.0 / 3628800.0
    p = p * r + 1.0 / 362880.0
    p = p * r + 1.0 / 40320.0
    p = p * r + 1.0 / 5040.0
    p = p * r + 1.0 / 720.0
    p = p * r + 1.0 / 120.0
    p = p * r + 1.0 / 24.0
    p = p * r + 1.0 / 6.0
    p = p * r + 0.5
    p = p * r + 1.0
    p = p * r + 1.0
    scaled = p * _bits_float((k + 1023) << 52)  # 2^k: k >= -1022, a normal number
    return scaled if d > EXP_FLUSH else 0.0


@jit_serial(fastmath={"contract"}, inline="always")
def _log_sum(s):
    """log(s) for s >= 1 or s = 0 (-inf): the log of a sum of exponentials whose largest
    term is 1. A polynomial start (error < 1e-8) and one Newton step on exp; branch-free and
    without division, so that loops over it vectorise."""
    sc = s if s >= 1.0 else 1.0
    b = _float_bits(sc)
    # the biased exponent as a float without an int -> float conversion (none in AVX2)
    jf = (_bits_float(_MAGIC_BITS + (b >> 52)) - _MAGIC) - 1023.0
    r = _bits_float((b & _MANTISSA) | _ONE_BITS)  # s = r 2^jf, r in [1, 2)
    big = r > _SQRT2
    r = 0.5 * r if big else r  # r in [sqrt(1/2), sqrt(2))
    jf = jf + 1.0 if big else jf
    u = r - 1.0
    p = 0.0849038348362087  # least-squares fit of log1p(u) / u on that range
    p = p * u - 0.1447757851293139
    p = p * u + 0.15102671366501408
    p = p * u - 0.16551157706979547
    p = p * u + 0.19936632658498268
    p = p * u - 0.2500224897286343
    p = p * u + 0.33335078031873433
    p = p * u - 0.4999999024453277
    p = p * u + 0.9999998711894745
    y = jf * _LN2_HI + (u * p + jf * _LN2_LO)
    y = y + (sc * _exp_nonpos(-y) - 1.0)  # Newton: the error squares (to below 1e-16)
    return y if s > 0.0 else -math.inf


# ---------------------------------------------------------------------------------------
# block pieces (serial, called per block inside the kernels)


@jit_serial(inline="always")
def _load_block(x, rows, center, f0, n, xb):
    """xb[e, i] = x[row(f0 + i), e] - center[e] for the block's n frames, 0 past them."""
    D = x.shape[1]
    all_rows = rows.shape[0] == 0
    for i in range(n):
        r = f0 + i if all_rows else rows[f0 + i]
        for e in range(D):
            xb[e, i] = x[r, e] - center[e]
    for e in range(D):
        for i in range(n, xb.shape[1]):
            xb[e, i] = 0.0


@jit_serial(fastmath={"contract"}, inline="always")
def _full_quad_block(xb, U, um, t0, t1, t2, t3, acc):
    """acc[i] = |U xb[:, i] - um|^2 for a lower-triangular U (D, D): rows four at a time,
    columns four at a time (a 4 x 4 register tile per frame vector)."""
    D = xb.shape[0]
    W = BLOCK
    for i in range(W):
        acc[i] = 0.0
    d = 0
    while d + 3 < D:
        u0 = -um[d]
        u1 = -um[d + 1]
        u2 = -um[d + 2]
        u3 = -um[d + 3]
        for i in range(W):
            t0[i] = u0
            t1[i] = u1
            t2[i] = u2
            t3[i] = u3
        e = 0
        while e + 3 <= d:  # columns e..e+3, below the diagonal of all four rows
            a00, a01, a02, a03 = U[d, e], U[d, e + 1], U[d, e + 2], U[d, e + 3]
            a10, a11, a12, a13 = U[d + 1, e], U[d + 1, e + 1], U[d + 1, e + 2], U[d + 1, e + 3]
            a20, a21, a22, a23 = U[d + 2, e], U[d + 2, e + 1], U[d + 2, e + 2], U[d + 2, e + 3]
            a30, a31, a32, a33 = U[d + 3, e], U[d + 3, e + 1], U[d + 3, e + 2], U[d + 3, e + 3]
            for i in range(W):
                x0 = xb[e, i]
                x1 = xb[e + 1, i]
                x2 = xb[e + 2, i]
                x3 = xb[e + 3, i]
                t0[i] += a00 * x0 + a01 * x1 + a02 * x2 + a03 * x3
                t1[i] += a10 * x0 + a11 * x1 + a12 * x2 + a13 * x3
                t2[i] += a20 * x0 + a21 * x1 + a22 * x2 + a23 * x3
                t3[i] += a30 * x0 + a31 * x1 + a32 * x2 + a33 * x3
            e += 4
        while e <= d:
            a0, a1, a2, a3 = U[d, e], U[d + 1, e], U[d + 2, e], U[d + 3, e]
            for i in range(W):
                xv = xb[e, i]
                t0[i] += a0 * xv
                t1[i] += a1 * xv
                t2[i] += a2 * xv
                t3[i] += a3 * xv
            e += 1
        # the triangle of columns d+1..d+3
        b1, b2, b3 = U[d + 1, d + 1], U[d + 2, d + 1], U[d + 3, d + 1]
        c2, c3 = U[d + 2, d + 2], U[d + 3, d + 2]
        g3 = U[d + 3, d + 3]
        for i in range(W):
            x1 = xb[d + 1, i]
            x2 = xb[d + 2, i]
            x3 = xb[d + 3, i]
            v0 = t0[i]
            v1 = t1[i] + b1 * x1
            v2 = t2[i] + b2 * x1 + c2 * x2
            v3 = t3[i] + b3 * x1 + c3 * x2 + g3 * x3
            acc[i] += v0 * v0 + v1 * v1 + v2 * v2 + v3 * v3
        d += 4
    while d < D:  # the last D % 4 rows one at a time, columns still four at a time
        u0 = -um[d]
        for i in range(W):
            t0[i] = u0
        e = 0
        while e + 3 <= d:
            a0, a1, a2, a3 = U[d, e], U[d, e + 1], U[d, e + 2], U[d, e + 3]
            for i in range(W):
                t0[i] += a0 * xb[e, i] + a1 * xb[e + 1, i] + a2 * xb[e + 2, i] + a3 * xb[e + 3, i]
            e += 4
        while e <= d:
            a0 = U[d, e]
            for i in range(W):
                t0[i] += a0 * xb[e, i]
            e += 1
        for i in range(W):
            acc[i] += t0[i] * t0[i]
        d += 1


@jit_serial(fastmath={"contract"}, inline="always")
def _diag_quad_block(xb, mu, prec, acc):
    """acc[i] = sum_d (xb[d, i] - mu[d])^2 prec[d], four dimensions at a time."""
    D = xb.shape[0]
    W = BLOCK
    for i in range(W):
        acc[i] = 0.0
    d = 0
    while d + 3 < D:
        m0, m1, m2, m3 = mu[d], mu[d + 1], mu[d + 2], mu[d + 3]
        p0, p1, p2, p3 = prec[d], prec[d + 1], prec[d + 2], prec[d + 3]
        for i in range(W):
            v0 = xb[d, i] - m0
            v1 = xb[d + 1, i] - m1
            v2 = xb[d + 2, i] - m2
            v3 = xb[d + 3, i] - m3
            acc[i] += p0 * v0 * v0 + p1 * v1 * v1 + p2 * v2 * v2 + p3 * v3 * v3
        d += 4
    while d < D:
        m0, p0 = mu[d], prec[d]
        for i in range(W):
            v0 = xb[d, i] - m0
            acc[i] += p0 * v0 * v0
        d += 1


@jit_serial(fastmath={"contract"}, inline="always")
def _mixture_block(lp, n_components, ob, rb, tot, want_resp):
    """From component log-densities lp (N*M, W) (log weights included): ob[s] = logsumexp
    over state s's M components, rb[s*M + m] = their softmax (0 where every component is
    -inf; only when ``want_resp``); ob, rb and the scratch row tot (W,) are float64."""
    M = n_components
    N = ob.shape[0]
    W = BLOCK
    if M == 1:
        for s in range(N):
            for i in range(W):
                ob[s, i] = lp[s, i]
                rb[s, i] = 1.0
        return
    for s in range(N):
        base = s * M
        for i in range(W):
            ob[s, i] = lp[base, i]
        for k in range(1, M):
            for i in range(W):
                v = float(lp[base + k, i])
                ob[s, i] = v if v > ob[s, i] else ob[s, i]
        for i in range(W):  # the shift: the largest term, 0 when none is finite
            m = ob[s, i]
            ob[s, i] = m if m > -math.inf else 0.0
            tot[i] = 0.0
        for k in range(M):
            for i in range(W):
                ex = _exp_nonpos(lp[base + k, i] - ob[s, i])
                rb[base + k, i] = ex
                tot[i] += ex
        for i in range(W):
            ob[s, i] += _log_sum(tot[i])
            tot[i] = 1.0 / tot[i] if tot[i] > 0.0 else 0.0
        if want_resp:
            for k in range(M):
                for i in range(W):
                    rb[base + k, i] *= tot[i]


@jit_serial(inline="always")
def _store_block(ob, rb, rows, f0, n, out, resp, want_resp):
    """Write the block's log-densities ob (N, W) and responsibilities rb (N*M, W) into the
    frame-major outputs out (F, N) and resp (F, N, M) at the block's rows."""
    N = ob.shape[0]
    M = rb.shape[0] // N
    all_rows = rows.shape[0] == 0
    for i in range(n):
        r = f0 + i if all_rows else rows[f0 + i]
        for s in range(N):
            out[r, s] = ob[s, i]
        if want_resp:
            for s in range(N):
                for k in range(M):
                    resp[r, s, k] = rb[s * M + k, i]


@jit_serial(inline="always")
def _store_single(acc, offset, c, rows, f0, n, out):
    """out[row(f0 + i), c] = offset - acc[i] / 2 for the block's n frames (one-component
    mixtures without responsibilities: the log-density is the component's)."""
    all_rows = rows.shape[0] == 0
    for i in range(n):
        r = f0 + i if all_rows else rows[f0 + i]
        out[r, c] = offset - 0.5 * acc[i]


# ---------------------------------------------------------------------------------------
# kernels


@jit(fastmath={"contract"})
def gaussian_full_mixture(x, rows, center, inv_chol, inv_chol_mean, offset, n_components, out, resp):
    """Full-covariance mixture log-densities and responsibilities in one pass.

    x (F, D) frames; rows (R,) int64: the frames to evaluate (and the output rows written),
    or empty for all F; center (D,) float64, subtracted from every frame; inv_chol (C, D, D)
    lower-triangular L^-1 of each component (C = N*M, state-major) and inv_chol_mean (C, D)
    = L^-1 (mu - center), both in the arithmetic's dtype (x's); offset (C,) float64 = log
    weight - log|L| - D/2 log(2 pi). Writes out (F, N) = log b_n(x) (logsumexp over the
    state's components) and, unless resp has no rows, resp (F, N, M) = the components'
    softmax (0 for a state whose every component is -inf)."""
    F = x.shape[0] if rows.shape[0] == 0 else rows.shape[0]
    D = x.shape[1]
    C = offset.shape[0]
    M = n_components
    N = C // M
    want_resp = resp.shape[0] > 0
    direct = M == 1 and not want_resp  # single Gaussians: log-densities straight to out
    n_blocks = (F + BLOCK - 1) // BLOCK
    n_groups = (n_blocks + GROUP - 1) // GROUP
    for g in prange(n_groups):
        xb = np.empty((D, BLOCK), dtype=inv_chol.dtype)
        t0 = np.empty(BLOCK, dtype=inv_chol.dtype)
        t1 = np.empty(BLOCK, dtype=inv_chol.dtype)
        t2 = np.empty(BLOCK, dtype=inv_chol.dtype)
        t3 = np.empty(BLOCK, dtype=inv_chol.dtype)
        acc = np.empty(BLOCK, dtype=inv_chol.dtype)
        lp = np.empty((C, BLOCK), dtype=np.float64)
        ob = np.empty((N, BLOCK), dtype=np.float64)
        rb = np.empty((C, BLOCK), dtype=np.float64)
        tot = np.empty(BLOCK, dtype=np.float64)
        for blk in range(g * GROUP, min(n_blocks, (g + 1) * GROUP)):
            f0 = blk * BLOCK
            n = min(F, f0 + BLOCK) - f0
            _load_block(x, rows, center, f0, n, xb)
            for c in range(C):
                _full_quad_block(xb, inv_chol[c], inv_chol_mean[c], t0, t1, t2, t3, acc)
                if direct:
                    _store_single(acc, offset[c], c, rows, f0, n, out)
                else:
                    o = offset[c]
                    for i in range(BLOCK):
                        lp[c, i] = o - 0.5 * acc[i]
            if not direct:
                _mixture_block(lp, M, ob, rb, tot, want_resp)
                _store_block(ob, rb, rows, f0, n, out, resp, want_resp)


@jit(fastmath={"contract"})
def gaussian_diag_mixture(x, rows, center, means, precisions, offset, n_components, out, resp):
    """Diagonal (or spherical, precisions repeated over D) mixture log-densities and
    responsibilities in one pass: as ``gaussian_full_mixture`` with means (C, D) = mu -
    center and precisions (C, D) = 1 / variance, both in the arithmetic's dtype, and offset
    (C,) float64 = log weight - 1/2 sum log variance - D/2 log(2 pi)."""
    F = x.shape[0] if rows.shape[0] == 0 else rows.shape[0]
    D = x.shape[1]
    C = offset.shape[0]
    M = n_components
    N = C // M
    want_resp = resp.shape[0] > 0
    direct = M == 1 and not want_resp  # single Gaussians: log-densities straight to out
    n_blocks = (F + BLOCK - 1) // BLOCK
    n_groups = (n_blocks + GROUP - 1) // GROUP
    for g in prange(n_groups):
        xb = np.empty((D, BLOCK), dtype=precisions.dtype)
        acc = np.empty(BLOCK, dtype=precisions.dtype)
        lp = np.empty((C, BLOCK), dtype=np.float64)
        ob = np.empty((N, BLOCK), dtype=np.float64)
        rb = np.empty((C, BLOCK), dtype=np.float64)
        tot = np.empty(BLOCK, dtype=np.float64)
        for blk in range(g * GROUP, min(n_blocks, (g + 1) * GROUP)):
            f0 = blk * BLOCK
            n = min(F, f0 + BLOCK) - f0
            _load_block(x, rows, center, f0, n, xb)
            for c in range(C):
                _diag_quad_block(xb, means[c], precisions[c], acc)
                if direct:
                    _store_single(acc, offset[c], c, rows, f0, n, out)
                else:
                    o = offset[c]
                    for i in range(BLOCK):
                        lp[c, i] = o - 0.5 * acc[i]
            if not direct:
                _mixture_block(lp, M, ob, rb, tot, want_resp)
                _store_block(ob, rb, rows, f0, n, out, resp, want_resp)


@jit(fastmath={"contract"})
def gaussian_full_mixture_groups(
    x, center, inv_chol, inv_chol_mean, offset, frame_start, comp_start, items, n_components, out, resp
):
    """``gaussian_full_mixture`` of G mixtures on G sets of frames in one call: group g's
    frames are rows frame_start[g]:frame_start[g+1] of x (F, D), its components
    comp_start[g]:comp_start[g+1] of inv_chol (C, D, D), inv_chol_mean (C, D) and offset
    (C,), its center center[g] (G, D); items (I, 3) int64 = (group, first block, end block)
    are the parallel work items. Writes out[f, :N_g] (F, N_max) and, unless resp has no rows,
    resp[f, :N_g] (F, N_max, M)."""
    D = x.shape[1]
    M = n_components
    C_max = 0
    for g in range(comp_start.shape[0] - 1):
        C_max = max(C_max, comp_start[g + 1] - comp_start[g])
    want_resp = resp.shape[0] > 0
    direct = M == 1 and not want_resp
    no_rows = np.empty(0, dtype=np.int64)
    for it in prange(items.shape[0]):
        g = items[it, 0]
        c0 = comp_start[g]
        C = comp_start[g + 1] - c0
        N = C // M
        xb = np.empty((D, BLOCK), dtype=inv_chol.dtype)
        t0 = np.empty(BLOCK, dtype=inv_chol.dtype)
        t1 = np.empty(BLOCK, dtype=inv_chol.dtype)
        t2 = np.empty(BLOCK, dtype=inv_chol.dtype)
        t3 = np.empty(BLOCK, dtype=inv_chol.dtype)
        acc = np.empty(BLOCK, dtype=inv_chol.dtype)
        lp = np.empty((max(C_max, 1), BLOCK), dtype=np.float64)
        ob = np.empty((N, BLOCK), dtype=np.float64)
        rb = np.empty((C, BLOCK), dtype=np.float64)
        tot = np.empty(BLOCK, dtype=np.float64)
        end = frame_start[g + 1]
        for blk in range(items[it, 1], items[it, 2]):
            f0 = frame_start[g] + blk * BLOCK
            n = min(end, f0 + BLOCK) - f0
            _load_block(x, no_rows, center[g], f0, n, xb)
            for c in range(C):
                _full_quad_block(xb, inv_chol[c0 + c], inv_chol_mean[c0 + c], t0, t1, t2, t3, acc)
                if direct:
                    _store_single(acc, offset[c0 + c], c, no_rows, f0, n, out)
                else:
                    o = offset[c0 + c]
                    for i in range(BLOCK):
                        lp[c, i] = o - 0.5 * acc[i]
            if not direct:
                _mixture_block(lp[:C], M, ob, rb, tot, want_resp)
                _store_block(ob, rb, no_rows, f0, n, out, resp, want_resp)


@jit(fastmath={"contract"})
def gaussian_diag_mixture_groups(
    x, center, means, precisions, offset, frame_start, comp_start, items, n_components, out, resp
):
    """``gaussian_diag_mixture`` of G mixtures on G sets of frames in one call, laid out as
    ``gaussian_full_mixture_groups`` (means (C, D) = mu - the group's center, precisions
    (C, D))."""
    D = x.shape[1]
    M = n_components
    C_max = 0
    for g in range(comp_start.shape[0] - 1):
        C_max = max(C_max, comp_start[g + 1] - comp_start[g])
    want_resp = resp.shape[0] > 0
    direct = M == 1 and not want_resp
    no_rows = np.empty(0, dtype=np.int64)
    for it in prange(items.shape[0]):
        g = items[it, 0]
        c0 = comp_start[g]
        C = comp_start[g + 1] - c0
        N = C // M
        xb = np.empty((D, BLOCK), dtype=precisions.dtype)
        acc = np.empty(BLOCK, dtype=precisions.dtype)
        lp = np.empty((max(C_max, 1), BLOCK), dtype=np.float64)
        ob = np.empty((N, BLOCK), dtype=np.float64)
        rb = np.empty((C, BLOCK), dtype=np.float64)
        tot = np.empty(BLOCK, dtype=np.float64)
        end = frame_start[g + 1]
        for blk in range(items[it, 1], items[it, 2]):
            f0 = frame_start[g] + blk * BLOCK
            n = min(end, f0 + BLOCK) - f0
            _load_block(x, no_rows, center[g], f0, n, xb)
            for c in range(C):
                _diag_quad_block(xb, means[c0 + c], precisions[c0 + c], acc)
                if direct:
                    _store_single(acc, offset[c0 + c], c, no_rows, f0, n, out)
                else:
                    o = offset[c0 + c]
                    for i in range(BLOCK):
                        lp[c, i] = o - 0.5 * acc[i]
            if not direct:
                _mixture_block(lp[:C], M, ob, rb, tot, want_resp)
                _store_block(ob, rb, no_rows, f0, n, out, resp, want_resp)


@jit_serial
def _invert_lower(L):
    """Inverses (C, D, D) of lower-triangular matrices L (C, D, D) by forward substitution
    (float64; the strict upper triangle of L is not read)."""
    C, D, _ = L.shape
    U = np.zeros((C, D, D))
    for c in range(C):
        for j in range(D):
            U[c, j, j] = 1.0 / L[c, j, j]
            for i in range(j + 1, D):
                s = 0.0
                for k in range(j, i):
                    s += L[c, i, k] * U[c, k, j]
                U[c, i, j] = -s / L[c, i, i]
    return U


# ---------------------------------------------------------------------------------------
# factors


def full_mixture_factors(
    log_weights: np.ndarray, means: np.ndarray, scale_tril: np.ndarray, dtype, log_det: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Inputs of ``gaussian_full_mixture`` from float64 log weights (C,), means (C, D) and
    covariance Cholesky factors (C, D, D) (lower triangle read; ``log_det (C,)``, the sums of
    the log diagonals, when known): (center (D,) and L^-1 (C, D, D) and L^-1 (mu - center)
    (C, D) in ``dtype``, offset (C,) float64). The center is the mean of the means, against
    cancellation in float32."""
    D = means.shape[1]
    inv_chol = _invert_lower(np.ascontiguousarray(scale_tril, dtype=np.float64))
    center = means.mean(0)
    inv_chol_mean = np.einsum("cde,ce->cd", inv_chol, means - center)
    if log_det is None:
        log_det = np.log(np.diagonal(scale_tril, axis1=-2, axis2=-1)).sum(-1)
    offset = log_weights - log_det - 0.5 * D * LOG_2PI
    return (
        center.astype(dtype),
        inv_chol.astype(dtype),
        np.ascontiguousarray(inv_chol_mean, dtype=dtype),
        offset,
    )


def diag_mixture_factors(
    log_weights: np.ndarray, means: np.ndarray, log_variances: np.ndarray, dtype
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Inputs of ``gaussian_diag_mixture`` from float64 log weights (C,), means (C, D) and
    log-variances (C, D) or (C,) (spherical): (center (D,), mu - center and 1 / variance
    (C, D) in ``dtype``, offset (C,) float64)."""
    C, D = means.shape
    log_var = np.broadcast_to(log_variances[:, None], (C, D)) if log_variances.ndim == 1 else log_variances
    center = means.mean(0)
    offset = log_weights - 0.5 * log_var.sum(-1) - 0.5 * D * LOG_2PI
    return (
        center.astype(dtype),
        np.ascontiguousarray(means - center, dtype=dtype),
        np.ascontiguousarray(np.exp(-log_var), dtype=dtype),
        offset,
    )


def normalized_log_weights(log_weights: np.ndarray) -> np.ndarray:
    """log_softmax over the last axis (float64), -inf kept; a row without a finite entry
    stays as it is."""
    top = log_weights.max(-1, keepdims=True)
    live = np.isfinite(top)
    top = np.where(live, top, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        normalized = log_weights - top - np.log(np.exp(log_weights - top).sum(-1, keepdims=True))
    return np.where(live, normalized, log_weights)


# ---------------------------------------------------------------------------------------
# single-Gaussian kernels (per component, no mixture reduction)


@jit
def gaussian_quad(y, inv_chol_mean, offset, out):
    """out[f, c] = offset[c] - 0.5 * |y[f, c*D:(c+1)*D] - inv_chol_mean[c]|^2 (float64 sums).

    y (F, C*D) = x @ L^-T for every component (one BLAS matmul upstream); inv_chol_mean (C, D)
    = L^-1 mu; offset (C,) = log weight - log|L| - D/2 log(2 pi); out (F, C)."""
    F = y.shape[0]
    C, D = inv_chol_mean.shape
    for f in prange(F):
        for c in range(C):
            s = 0.0
            base = c * D
            for d in range(D):
                v = y[f, base + d] - inv_chol_mean[c, d]
                s += v * v
            out[f, c] = offset[c] - 0.5 * s


@jit(fastmath={"contract"})  # multiply-adds fused (FMA); no other fast-math
def gaussian_full_lanes(xt, inv_chol, inv_chol_mean, offset, out):
    """Frames as the SIMD axis: out[c, f] = offset[c] - 0.5 |inv_chol[c] x_f -
    inv_chol_mean[c]|^2 for xt (D, F) (centred frames, transposed), inv_chol (C, D, D) lower
    triangular, inv_chol_mean (C, D), offset (C,), out (C, F); arithmetic in xt's dtype.
    Each thread takes blocks of 256 frames, copied once into a block buffer; the whitened
    residuals are formed two rows at a time (each frame value loaded once for two
    multiply-adds) and squared on the fly, so nothing of size F x C x D goes through memory.
    Every inner loop runs over the block's frames, which LLVM vectorises."""
    D, F = xt.shape
    C = offset.shape[0]
    BS = 256
    n_blocks = (F + BS - 1) // BS
    for blk in prange(n_blocks):
        f0 = blk * BS
        n = min(F, f0 + BS) - f0
        xb = np.zeros((D, BS), dtype=xt.dtype)
        for e in range(D):
            for i in range(n):
                xb[e, i] = xt[e, f0 + i]
        t0 = np.empty(BS, dtype=xt.dtype)
        t1 = np.empty(BS, dtype=xt.dtype)
        acc = np.empty(BS, dtype=xt.dtype)
        for c in range(C):
            for i in range(BS):
                acc[i] = 0.0
            d = 0
            while d + 1 < D:
                u0 = -inv_chol_mean[c, d]
                u1 = -inv_chol_mean[c, d + 1]
                for i in range(BS):
                    t0[i] = u0
                    t1[i] = u1
                for e in range(d + 1):
                    a0 = inv_chol[c, d, e]
                    a1 = inv_chol[c, d + 1, e]
                    for i in range(BS):
                        x = xb[e, i]
                        t0[i] += a0 * x
                        t1[i] += a1 * x
                a1 = inv_chol[c, d + 1, d + 1]
                for i in range(BS):
                    v = t1[i] + a1 * xb[d + 1, i]
                    acc[i] += t0[i] * t0[i] + v * v
                d += 2
            if d < D:
                u0 = -inv_chol_mean[c, d]
                for i in range(BS):
                    t0[i] = u0
                for e in range(d + 1):
                    a0 = inv_chol[c, d, e]
                    for i in range(BS):
                        t0[i] += a0 * xb[e, i]
                for i in range(BS):
                    acc[i] += t0[i] * t0[i]
            o = offset[c]
            for i in range(n):
                out[c, f0 + i] = o - 0.5 * acc[i]


@jit
def gaussian_diag_logprob(x, means, inv_var, offset, out):
    """out[f, c] = offset[c] - 0.5 * sum_d (x[f, d] - means[c, d])^2 * inv_var[c, d]."""
    F, D = x.shape
    C = offset.shape[0]
    for f in prange(F):
        for c in range(C):
            s = 0.0
            for d in range(D):
                v = x[f, d] - means[c, d]
                s += v * v * inv_var[c, d]
            out[f, c] = offset[c] - 0.5 * s


# ---------------------------------------------------------------------------------------
# thread policy


def cores_busy() -> bool:
    """Whether the machine's 1-minute load average leaves no core idle for a second thread
    (load + extra threads > cores + 1/2). A parallel region then waits at its end for a thread
    the scheduler has put aside, which costs more than the threads gain: the serial twin is
    faster. False where the load average is not available."""
    try:
        load = os.getloadavg()[0]
    except (AttributeError, OSError):  # pragma: no cover - not on every platform
        return False
    from .numba_jit import num_threads

    return load + (num_threads() - 1) > _CPU_COUNT + 0.5


def launch_robust(kernel, work: float, parts: int, parallel_work: float | None = None):
    """``numba_jit.launch``, with the serial twin also when the cores are busy
    (``cores_busy``) or the call's ``work`` is below ``parallel_work`` (when given)."""
    if parallel_work is not None and work < parallel_work:
        return kernel.serial
    run = launch(kernel, work, parts)
    if run is not kernel.serial and cores_busy():
        return kernel.serial
    return run


def mixture_statistics(
    x: np.ndarray, state_weights: np.ndarray, resp: np.ndarray | None, full: bool, center: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(s0 (K,), s1 (K, D), s2 (K, D, D) full or (K, D, 1)) float64 of ``mixture_moments``:
    frames x (F, D), state weights (F, N), component responsibilities (F, N, M) or None (K =
    N), frames centred on ``center (D,)`` in its dtype (the arithmetic's)."""
    F, D = x.shape
    N = state_weights.shape[1]
    if resp is None:
        resp = np.zeros((0, N, 1), dtype=np.float64)
    K = N * resp.shape[2]
    s0, s1, s2 = np.zeros(K), np.zeros((K, D)), np.zeros((K, D, D if full else 1))
    if F == 0:
        return s0, s1, s2
    n_parts = max(1, min(16, F // 2048))
    work = float(F) * K * D * ((D + 1) / 2 if full else 1)
    run = launch_robust(mixture_moments, work, n_parts, MOMENTS_PARALLEL_WORK)
    run(
        np.ascontiguousarray(x),
        center,
        np.ascontiguousarray(state_weights),
        np.ascontiguousarray(resp),
        n_parts,
        full,
        s0,
        s1,
        s2,
    )
    return s0, s1, s2


# ---------------------------------------------------------------------------------------
# torch entry


def fused_available(*tensors: torch.Tensor) -> bool:
    """Whether ``mixture_log_densities`` serves these tensors: numba present, every tensor on
    the CPU, and no gradient to record (autograd needs torch's densities)."""
    if not HAVE_NUMBA or any(t.device.type != "cpu" for t in tensors):
        return False
    return not (torch.is_grad_enabled() and any(t.requires_grad for t in tensors))


def _as_float64(t: torch.Tensor, name: str, shape: tuple[int, ...]) -> np.ndarray:
    """A CPU tensor of the given shape as float64 numpy (numpy converts: no torch kernel,
    hence no parallel region, for these small parameter tensors)."""
    if not isinstance(t, torch.Tensor):
        raise ValueError(f"{name}: expected a tensor, got {type(t).__name__}")
    if tuple(t.shape) != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {tuple(t.shape)}")
    if t.device.type != "cpu":
        raise ValueError(f"{name}: the fused densities run on the CPU, got a tensor on {t.device}")
    return np.asarray(t.detach().numpy(), dtype=np.float64)


@torch.no_grad()
def mixture_log_densities(
    frames: torch.Tensor,
    log_weights: torch.Tensor,
    means: torch.Tensor,
    *,
    scale_tril: torch.Tensor | None = None,
    cholesky_log_diag: torch.Tensor | None = None,
    variances: torch.Tensor | None = None,
    log_variances: torch.Tensor | None = None,
    lengths: torch.Tensor | None = None,
    responsibilities: bool = False,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Per-state Gaussian-mixture log-densities, and optionally the component
    responsibilities, in one fused pass on the CPU (no gradient).

    frames (..., D) float32 or float64; log_weights (N, M): log mixture weights, normalised
    here over M (weight logits do as well; -inf for an empty component); means (N, M, D);
    exactly one covariance argument:

    - full: ``scale_tril (N, M, D, D)``, the covariances' Cholesky factors, or
      ``cholesky_log_diag``, the same factors with the log of their diagonal on the diagonal
      (the strict upper triangle is not read);
    - diagonal / spherical: ``variances`` or ``log_variances``, (N, M, D) or (N, M).

    ``lengths (B,)`` with frames (B, T, D): frames at t >= lengths[b] are not evaluated and
    get 0 in both outputs.

    Returns (log_densities (..., N) in frames' dtype, responsibilities (..., N, M) float64
    or None): log_densities[f, n] = logsumexp_m(log w_nm + log N(x_f; mu_nm, Sigma_nm)),
    responsibilities its softmax over m (0 for a state whose every term is -inf; a term
    more than 708 below its state's largest gets 0). The arithmetic is in frames' dtype up
    to the component log-densities, float64 after.
    """
    if not isinstance(frames, torch.Tensor) or frames.dim() < 1:
        raise ValueError("frames: expected a tensor of shape (..., D)")
    if frames.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"frames: expected float32 or float64, got {frames.dtype}")
    if frames.device.type != "cpu":
        raise ValueError(f"frames: the fused densities run on the CPU, got a tensor on {frames.device}")
    if not isinstance(log_weights, torch.Tensor) or log_weights.dim() != 2:
        raise ValueError("log_weights: expected a tensor of shape (N, M)")
    N, M = log_weights.shape
    D = frames.shape[-1]
    given = {
        "scale_tril": scale_tril,
        "cholesky_log_diag": cholesky_log_diag,
        "variances": variances,
        "log_variances": log_variances,
    }
    given = {k: v for k, v in given.items() if v is not None}
    if len(given) != 1:
        raise ValueError(
            f"scale_tril, cholesky_log_diag, variances, log_variances: give exactly one, got {sorted(given) or 'none'}"
        )
    ((cov_name, cov),) = given.items()
    C = N * M
    lw = normalized_log_weights(_as_float64(log_weights, "log_weights", (N, M))).reshape(C)
    mu = _as_float64(means, "means", (N, M, D)).reshape(C, D)
    if not np.isfinite(mu).all():
        raise ValueError("means: expected finite values")
    dt = np.float32 if frames.dtype == torch.float32 else np.float64
    if cov_name in ("scale_tril", "cholesky_log_diag"):
        L = _as_float64(cov, cov_name, (N, M, D, D)).reshape(C, D, D)
        L = np.tril(L)
        if not np.isfinite(L).all():
            raise ValueError(f"{cov_name}: expected finite values")
        diag = np.arange(D)
        if cov_name == "cholesky_log_diag":
            log_det = L[:, diag, diag].sum(-1)
            L[:, diag, diag] = np.exp(L[:, diag, diag])
        else:
            if not (L[:, diag, diag] > 0).all():
                raise ValueError("scale_tril: expected Cholesky factors with a positive diagonal")
            log_det = None
        center, first, second, offset = full_mixture_factors(lw, mu, L, dt, log_det)
        kernel, work = gaussian_full_mixture, 0.5 * C * D * (D + 1)
    else:
        spherical = cov.dim() == 2
        var = _as_float64(cov, cov_name, (N, M) if spherical else (N, M, D))
        if cov_name == "variances":
            if not (np.isfinite(var).all() and (var > 0).all()):
                raise ValueError("variances: expected finite positive variances")
            var = np.log(var)
        elif not np.isfinite(var).all():
            raise ValueError("log_variances: expected finite values")
        center, first, second, offset = diag_mixture_factors(
            lw, mu, var.reshape(C) if spherical else var.reshape(C, D), dt
        )
        kernel, work = gaussian_diag_mixture, float(C * D)
    lead = frames.shape[:-1]
    x = np.ascontiguousarray(frames.detach().reshape(-1, D).numpy())
    F = x.shape[0]
    if lengths is not None:
        if frames.dim() != 3 or tuple(lengths.shape) != (frames.shape[0],):
            raise ValueError(
                f"lengths: expected shape ({frames.shape[0]},) with frames (B, T, D), got {tuple(lengths.shape)}"
            )
        T = frames.shape[1]
        valid = np.arange(T)[None, :] < lengths.detach().cpu().numpy()[:, None]
        rows = np.flatnonzero(valid.reshape(-1)).astype(np.int64)
        out = np.zeros((F, N), dtype=dt)
    else:
        rows = np.empty(0, dtype=np.int64)
        out = np.empty((F, N), dtype=dt)
    n_eval = F if lengths is None else rows.shape[0]
    if responsibilities:
        resp = (np.zeros if lengths is not None else np.empty)((F, N, M), dtype=np.float64)
    else:
        resp = np.empty((0, N, M), dtype=np.float64)
    if n_eval > 0:
        n_groups = -(-n_eval // (BLOCK * GROUP))
        run = launch_robust(kernel, n_eval * work, n_groups)
        run(x, rows, center, first, second, offset, M, out, resp)
    log_densities = torch.from_numpy(out).reshape(*lead, N)
    return log_densities, (torch.from_numpy(resp).reshape(*lead, N, M) if responsibilities else None)


def _group_factors(
    log_weights: torch.Tensor, means: torch.Tensor, cov: torch.Tensor, full: bool, D: int, dt
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(center, first, second, offset) of one mixture for the grouped kernels from its weight
    logits (N, M), means (N, M, D) and Cholesky factors with log-diagonal (N, M, D, D) or
    log-variances (N, M, D) / (N, M)."""
    N, M = log_weights.shape
    C = N * M
    lw = normalized_log_weights(_as_float64(log_weights, "log_weights", (N, M))).reshape(C)
    mu = _as_float64(means, "means", (N, M, D)).reshape(C, D)
    if full:
        L = np.tril(_as_float64(cov, "cholesky_log_diag", (N, M, D, D)).reshape(C, D, D))
        diag = np.arange(D)
        log_det = L[:, diag, diag].sum(-1)
        L[:, diag, diag] = np.exp(L[:, diag, diag])
        return full_mixture_factors(lw, mu, L, dt, log_det)
    spherical = cov.dim() == 2
    lv = _as_float64(cov, "log_variances", (N, M) if spherical else (N, M, D))
    return diag_mixture_factors(lw, mu, lv.reshape(C) if spherical else lv.reshape(C, D), dt)


@torch.no_grad()
def mixture_log_densities_many(
    frames: list[torch.Tensor],
    log_weights: list[torch.Tensor],
    means: list[torch.Tensor],
    *,
    cholesky_log_diag: list[torch.Tensor] | None = None,
    log_variances: list[torch.Tensor] | None = None,
    responsibilities: bool = False,
) -> list[tuple[torch.Tensor, torch.Tensor | None]]:
    """``mixture_log_densities`` of G mixtures, each on its own frames, in one kernel call:
    frames[g] (..., D) (one dtype for all), log_weights[g] (N_g, M), means[g] (N_g, M, D) and
    one covariance list (``cholesky_log_diag[g] (N_g, M, D, D)`` or ``log_variances[g]``
    (N_g, M, D) or (N_g, M)); every mixture has the same M and D. Returns per mixture
    (log-densities (..., N_g), responsibilities (..., N_g, M) float64 or None), as
    ``mixture_log_densities`` (parameters assumed finite, Cholesky factors with a finite
    log-diagonal)."""
    G = len(frames)
    if not (G == len(log_weights) == len(means)) or G == 0:
        raise ValueError("frames, log_weights, means: expected lists of one nonzero length")
    if (cholesky_log_diag is None) == (log_variances is None):
        raise ValueError("cholesky_log_diag, log_variances: give exactly one")
    covs = cholesky_log_diag if cholesky_log_diag is not None else log_variances
    if len(covs) != G:
        raise ValueError(f"covariances: expected {G} tensors, got {len(covs)}")
    full = cholesky_log_diag is not None
    D = frames[0].shape[-1]
    M = log_weights[0].shape[1]
    dtype = frames[0].dtype
    for g in range(G):
        if frames[g].dtype != dtype or frames[g].shape[-1] != D or frames[g].device.type != "cpu":
            raise ValueError(f"frames[{g}]: expected a CPU tensor (..., {D}) of {dtype}")
        if log_weights[g].dim() != 2 or log_weights[g].shape[1] != M:
            raise ValueError(f"log_weights[{g}]: expected shape (N, {M})")
    if dtype not in (torch.float32, torch.float64):
        raise ValueError(f"frames: expected float32 or float64, got {dtype}")
    dt = np.float32 if dtype == torch.float32 else np.float64
    parts = [_group_factors(log_weights[g], means[g], covs[g], full, D, dt) for g in range(G)]
    center = np.ascontiguousarray(np.stack([p[0] for p in parts]))
    first = np.ascontiguousarray(np.concatenate([p[1] for p in parts]))
    second = np.ascontiguousarray(np.concatenate([p[2] for p in parts]))
    offset = np.ascontiguousarray(np.concatenate([p[3] for p in parts]))
    sizes = [int(np.prod(f.shape[:-1])) for f in frames]
    n_states = [int(w.shape[0]) for w in log_weights]
    frame_start = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    comp_start = np.concatenate([[0], np.cumsum([n * M for n in n_states])]).astype(np.int64)
    items = []
    for g, F in enumerate(sizes):
        n_blocks = -(-F // BLOCK)
        items += [(g, b, min(n_blocks, b + GROUP)) for b in range(0, n_blocks, GROUP)]
    F_total, N_max = int(frame_start[-1]), max(n_states)
    x = np.concatenate([np.asarray(f.detach().reshape(-1, D).numpy()) for f in frames]) if F_total else None
    out = np.empty((F_total, N_max), dtype=dt)
    resp = np.empty((F_total if responsibilities else 0, N_max, M), dtype=np.float64)
    if items:
        kernel = gaussian_full_mixture_groups if full else gaussian_diag_mixture_groups
        work = sum(F * n * M for F, n in zip(sizes, n_states)) * (0.5 * D * (D + 1) if full else D)
        run = launch_robust(kernel, work, len(items))
        run(
            np.ascontiguousarray(x),
            center,
            first,
            second,
            offset,
            frame_start,
            comp_start,
            np.asarray(items, dtype=np.int64),
            M,
            out,
            resp,
        )
    results = []
    for g in range(G):
        rows = slice(int(frame_start[g]), int(frame_start[g + 1]))
        lead = frames[g].shape[:-1]
        lp = torch.from_numpy(out[rows, : n_states[g]]).reshape(*lead, n_states[g])
        r = torch.from_numpy(resp[rows, : n_states[g]]).reshape(*lead, n_states[g], M) if responsibilities else None
        results.append((lp, r))
    return results


@jit(fastmath={"contract"})  # multiply-adds fused (FMA); no other fast-math
def weighted_moments(xt, wt, n_parts, full, s0, s1, s2):
    """Weighted sufficient statistics of frames ``xt (D, F)`` (transposed) under weights
    ``wt (K, F)`` (any sign, both of one dtype): adds s0 (K,) = sum_f w_kf, s1 (K, D) =
    sum_f w_kf x_f and s2 = sum_f w_kf x_f x_f^T, (K, D, D) with ``full`` else its diagonal
    as (K, D, 1). Frames go in blocks of 256, copied into zero-padded block buffers and summed
    into 8 partial sums per entry (in the inputs' dtype; the 8-wide inner loops vectorise
    without reassociation), the partial sums added in float64 per block; blocks are dealt
    round-robin to ``n_parts`` accumulators. A block where a component's weights are all zero
    (padding, unreachable states) is skipped for it."""
    D, F = xt.shape
    K = wt.shape[0]
    BS = 256
    V = 8
    n_blocks = (F + BS - 1) // BS
    E = D if full else 1
    a0 = np.zeros((n_parts, K))
    a1 = np.zeros((n_parts, K, D))
    a2 = np.zeros((n_parts, K, D, E))
    for p in prange(n_parts):
        xb = np.zeros((D, BS), dtype=xt.dtype)
        wb = np.zeros(BS, dtype=xt.dtype)
        v = np.zeros(BS, dtype=xt.dtype)
        acc = np.zeros(V, dtype=xt.dtype)
        for blk in range(p, n_blocks, n_parts):
            f0 = blk * BS
            n = min(BS, F - f0)
            for d in range(D):
                for f in range(n):
                    xb[d, f] = xt[d, f0 + f]
                for f in range(n, BS):
                    xb[d, f] = 0.0
            for k in range(K):
                live = False
                for f in range(n):
                    wb[f] = wt[k, f0 + f]
                    if wb[f] != 0.0:
                        live = True
                if not live:
                    continue
                for f in range(n, BS):
                    wb[f] = 0.0
                tot = 0.0
                for f in range(n):
                    tot += wb[f]
                a0[p, k] += tot
                for d in range(D):
                    for l in range(V):
                        acc[l] = 0.0
                    for f0v in range(0, BS, V):
                        for l in range(V):
                            x = wb[f0v + l] * xb[d, f0v + l]
                            v[f0v + l] = x
                            acc[l] += x
                    a1[p, k, d] += acc.sum()
                    for e in range(d + 1 if full else 1):
                        ee = e if full else d
                        for l in range(V):
                            acc[l] = 0.0
                        for f0v in range(0, BS, V):
                            for l in range(V):
                                acc[l] += v[f0v + l] * xb[ee, f0v + l]
                        a2[p, k, d, e] += acc.sum()
    for p in range(n_parts):
        for k in range(K):
            s0[k] += a0[p, k]
            for d in range(D):
                s1[k, d] += a1[p, k, d]
                if full:
                    for e in range(d + 1):
                        s2[k, d, e] += a2[p, k, d, e]
                        if e < d:
                            s2[k, e, d] += a2[p, k, d, e]
                else:
                    s2[k, d, 0] += a2[p, k, d, 0]


# reassociation lets LLVM vectorise the per-block sums over frames (partial sums in SIMD lanes)
@jit(fastmath={"contract", "reassoc"})
def mixture_moments(x, center, state_weights, resp, n_parts, full, s0, s1, s2):
    """Weighted sufficient statistics of the frames ``x (F, D)`` (row-major, as stored) under
    component weights ``state_weights[f, n] * resp[f, n, m]``, in one pass: no transposed,
    centred or weighted copy of the frames goes through memory.

    center (D,) is subtracted from every frame, in its dtype (the arithmetic's: float32 doubles
    the SIMD width; zeros give raw moments); state_weights (F, N) any sign; resp (F, N, M) the
    component responsibilities within each state, or no rows for weights of the states
    themselves (K = N, else K = N * M, state-major). Adds s0 (K,) = sum_f w_kf, s1 (K, D) =
    sum_f w_kf y_f and s2 = sum_f w_kf y_f y_f^T ((K, D, D) with ``full``, else the diagonal
    as (K, D, 1)), y_f = x_f - center.

    Frames go in blocks of ``BLOCK``, centred and transposed into a zero-padded buffer; per
    component the weighted rows v_d = w y_d are formed once, and s2 is summed in tiles of one
    row by four columns (four sums in registers, each loaded v value feeding four multiply-adds),
    over the block's frames in the arithmetic's dtype, the block sums added in float64. Blocks
    are dealt round-robin to ``n_parts`` accumulators, added in order at the end (the parallel
    kernel and its serial twin agree to rounding: the compiler may vectorise their block sums
    differently). A block where a component's weights are all
    zero (padding, unreachable states) is skipped for it."""
    F, D = x.shape
    N = state_weights.shape[1]
    has_resp = resp.shape[0] > 0
    M = resp.shape[2] if has_resp else 1
    K = N * M
    BS = BLOCK
    n_blocks = (F + BS - 1) // BS
    E = D if full else 1
    a0 = np.zeros((n_parts, K))
    a1 = np.zeros((n_parts, K, D))
    a2 = np.zeros((n_parts, K, D, E))
    for p in prange(n_parts):
        xb = np.zeros((D + 3, BS), dtype=center.dtype)  # 3 zero rows: a tile may run past D
        vb = np.zeros((D, BS), dtype=center.dtype)
        wb = np.zeros(BS, dtype=center.dtype)
        for blk in range(p, n_blocks, n_parts):
            f0 = blk * BS
            n = min(BS, F - f0)
            for f in range(n):
                for d in range(D):
                    xb[d, f] = x[f0 + f, d] - center[d]
            for d in range(D):
                for f in range(n, BS):
                    xb[d, f] = 0.0
            for k in range(K):
                st = k // M
                m = k - st * M
                live = False
                if has_resp:
                    for f in range(n):
                        wb[f] = state_weights[f0 + f, st] * resp[f0 + f, st, m]
                        live = live or wb[f] != 0.0
                else:
                    for f in range(n):
                        wb[f] = state_weights[f0 + f, st]
                        live = live or wb[f] != 0.0
                if not live:
                    continue
                for f in range(n, BS):
                    wb[f] = 0.0
                tot = 0.0
                for f in range(n):
                    tot += wb[f]
                a0[p, k] += tot
                for d in range(D):
                    sd = wb[0] * 0.0
                    for f in range(BS):
                        y = wb[f] * xb[d, f]
                        vb[d, f] = y
                        sd += y
                    a1[p, k, d] += sd
                if not full:
                    for d in range(D):
                        sd = wb[0] * 0.0
                        for f in range(BS):
                            sd += vb[d, f] * xb[d, f]
                        a2[p, k, d, 0] += sd
                    continue
                for d in range(D):
                    for e0 in range(0, d + 1, 4):
                        t0 = wb[0] * 0.0
                        t1 = t0
                        t2 = t0
                        t3 = t0
                        for f in range(BS):
                            vd = vb[d, f]
                            t0 += vd * xb[e0, f]
                            t1 += vd * xb[e0 + 1, f]
                            t2 += vd * xb[e0 + 2, f]
                            t3 += vd * xb[e0 + 3, f]
                        a2[p, k, d, e0] += t0
                        if e0 + 1 <= d:
                            a2[p, k, d, e0 + 1] += t1
                        if e0 + 2 <= d:
                            a2[p, k, d, e0 + 2] += t2
                        if e0 + 3 <= d:
                            a2[p, k, d, e0 + 3] += t3
    for p in range(n_parts):
        for k in range(K):
            s0[k] += a0[p, k]
            for d in range(D):
                s1[k, d] += a1[p, k, d]
                if full:
                    for e in range(d + 1):
                        s2[k, d, e] += a2[p, k, d, e]
                        if e < d:
                            s2[k, e, d] += a2[p, k, d, e]
                else:
                    s2[k, d, 0] += a2[p, k, d, 0]
