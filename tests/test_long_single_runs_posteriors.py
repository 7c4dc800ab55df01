"""The time-chunked lane posteriors of few long sequences (``kernels_long.chunked_posteriors``,
the numba ``posteriors`` of batches below LANES / 4 sequences with a run of at least
``LONG_RUN`` frames) against the exact per-sequence kernels (``posteriors_log``) and the torch
recursion: state and pair posteriors, triple, start, first-step and end counts, for every
ending, dense and sparse, left-right and ergodic structures, chunk boundaries at every position
and chunks of one frame, ragged small batches, impossible sequences, a dynamic range that must
send a sequence to the exact kernels, and a chain that never forgets its start."""

import zlib

import numpy as np
import pytest
import torch

from hmm2torch import inference as inf
from hmm2torch import kernels, kernels_long

from oracles import random_model

CASES = [
    (topo, end, sparse)
    for topo in ("ergodic", "left_right", "left_right_skip")
    for end in ("free", "final", "exit")
    for sparse in (False, True)
]
TOL = dict(rtol=1e-10, atol=1e-10)


def _rng(*key):
    return np.random.default_rng(zlib.crc32(repr(key).encode()))


def _model(rng, topo, end, sparse, N=4):
    skip = topo == "left_right_skip"
    return random_model(
        rng, N, n_features=2, topology="left_right" if skip else topo, skip=skip, end=end, sparse=sparse
    )


def _inputs(model, B, T, seed, scale=1.0):
    x, _ = model.sample(B, T, generator=torch.Generator().manual_seed(seed))
    with torch.no_grad():
        return model.log_params(), model.emission.log_prob(x * scale)


def _chunked(p, lo, lengths, cuts, max_rounds=10_000, launch=kernels.launch):
    """The chunked kernels themselves (no fallback)."""
    tb = inf._tables(p)
    return kernels_long.chunked_posteriors(
        inf._obs(lo),
        np.asarray(lengths, dtype=np.int64),
        cuts,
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
        launch,
        max_rounds=max_rounds,
    )


def _exact(p, lo, lengths):
    return inf._exact_fb(inf._tables(p), lo, np.asarray(lengths, dtype=np.int64))


def _check(r, ex, rows, lengths):
    """The chunked results of sequences ``rows`` equal the exact kernels' (frames < length)."""
    for b in rows:
        L = int(lengths[b])
        np.testing.assert_allclose(r["log_lik"][b], ex.log_lik[b], rtol=1e-12, atol=1e-10)
        np.testing.assert_allclose(r["gamma"][b, :L], ex.gamma[b, :L], **TOL)
        np.testing.assert_allclose(r["pairs"][b, :L], ex.pairs[b, :L], **TOL)
        np.testing.assert_allclose(r["tri"][b], ex.tri[b], rtol=1e-10, atol=1e-9)
        np.testing.assert_allclose(r["first"][b], ex.first[b], **TOL)
        np.testing.assert_allclose(r["last"][b], ex.last[b], **TOL)


def _random_cuts(rng, L):
    """Chunk starts with a two-frame first chunk or a one-frame chunk among random lengths."""
    inner = np.sort(rng.choice(np.arange(3, L), size=min(6, L - 3), replace=False))
    return np.concatenate([[0, 2], inner]).astype(np.int64)


@pytest.mark.parametrize("topo,end,sparse", CASES)
def test_chunked_posteriors_equal_exact(topo, end, sparse):
    """Ragged B = 3 runs cut at random (a two-frame first chunk, one-frame chunks where the
    draw gives them, a run of one-frame chunks and a one-frame last chunk): every sequence
    whose forward is certified is certified and equal to the exact kernels."""
    rng = _rng("post", topo, end, sparse)
    model = _model(rng, topo, end, sparse)
    p, lo = _inputs(model, 3, 90, seed=int(rng.integers(1 << 30)))
    lengths = np.array([90, 61, 47])
    cuts = [_random_cuts(rng, int(L)) for L in lengths]
    cuts[1] = np.array([0, 5, 6, 7, 30, 60], dtype=np.int64)  # one-frame chunks, a one-frame last
    ex = _exact(p, lo, lengths)
    r = _chunked(p, lo, lengths, cuts)
    finite = np.isfinite(ex.log_lik)
    assert finite.any()
    # every sequence the forward certifies is certified (the forward's bound may exceed its
    # limit on chunks of a few frames) and equals the exact kernels
    forward_ok = r["info"]["forward_ok"]
    assert forward_ok.sum() >= 2
    np.testing.assert_array_equal(r["ok"], forward_ok & finite)
    _check(r, ex, np.flatnonzero(r["ok"]), lengths)


def test_boundary_at_every_position():
    """A 14-frame run cut once at every position 2..13, then into one-frame chunks."""
    rng = _rng("every")
    model = _model(rng, "ergodic", "exit", False, N=3)
    p, lo = _inputs(model, 1, 14, seed=3)
    ex = _exact(p, lo, [14])
    for k in range(2, 14):
        r = _chunked(p, lo, [14], [np.array([0, k], dtype=np.int64)])
        assert r["ok"][0], k
        _check(r, ex, [0], [14])
    r = _chunked(p, lo, [14], [np.array([0, *range(2, 14)], dtype=np.int64)])
    assert r["ok"][0]
    _check(r, ex, [0], [14])


@pytest.mark.parametrize("topo", ["left_right", "ergodic"])
def test_public_posteriors_take_the_chunked_path(topo, monkeypatch):
    """``inference.posteriors`` and ``inference.expected_counts`` at B = 1 and ragged B = 3
    (a one-frame sequence among them) above LONG_RUN go through the chunked kernels and equal
    the torch recursion (every field of ``Posteriors`` and ``ExpectedCounts``)."""
    rng = _rng("public", topo)
    model = _model(rng, topo, "final", False, N=3)
    monkeypatch.setattr(inf, "LONG_RUN", 150)
    calls = []
    real = kernels_long.chunked_posteriors
    monkeypatch.setattr(kernels_long, "chunked_posteriors", lambda *a, **k: calls.append(1) or real(*a, **k))
    for B, lengths in ((1, [300]), (3, [300, 200, 1])):
        p, lo = _inputs(model, B, 300, seed=B)
        lens = torch.tensor(lengths)
        got = inf.posteriors(p, lo, lens, backend="numba")
        ref = inf.posteriors(p, lo, lens, backend="torch")
        for name in ("log_lik", "state_posteriors", "pair_posteriors", "triple_counts", "start_counts"):
            np.testing.assert_allclose(getattr(got, name).numpy(), getattr(ref, name).numpy(), **TOL, err_msg=name)
        for name in ("trans1_counts", "end1_counts", "end2_counts"):
            np.testing.assert_allclose(getattr(got, name).numpy(), getattr(ref, name).numpy(), **TOL, err_msg=name)
        got_e = inf.expected_counts(p, lo, lens, backend="numba")  # the E-step's statistics
        ref_e = inf.expected_counts(p, lo, lens, backend="torch")
        for a, b in zip(got_e[:-1], ref_e[:-1]):
            np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=1e-10, atol=1e-9)
    assert len(calls) == 4


def test_extreme_range_is_flagged_and_public_call_exact():
    """Densities scaled far beyond the float range (frame maxima collapse in the mantissa
    charts): the chunked kernels flag the sequences, and the public path's fallback equals the
    exact kernels and the torch recursion."""
    rng = _rng("extreme")
    model = random_model(rng, 6, n_features=2, topology="left_right")
    p, lo = _inputs(model, 2, 400, seed=3, scale=40.0)
    lengths = np.array([400, 300])
    cuts = kernels_long.default_cuts(lengths)
    r = _chunked(p, lo, lengths, cuts)
    assert not r["ok"].all()
    ex = _exact(p, lo, lengths)
    got = inf._long_fb(inf._tables(p), lo, lengths, True, cuts=cuts)
    assert got.redone[~r["ok"]].all()
    for b in range(2):
        np.testing.assert_allclose(got.gamma[b], ex.gamma[b], **TOL)
        np.testing.assert_allclose(got.pairs[b], ex.pairs[b], **TOL)
        np.testing.assert_allclose(got.tri[b], ex.tri[b], rtol=1e-10, atol=1e-9)
    ref = inf.posteriors(p, lo, torch.from_numpy(lengths), backend="torch")
    np.testing.assert_allclose(got.log_lik, ref.log_lik.numpy(), rtol=1e-12)
    np.testing.assert_allclose(got.gamma, ref.state_posteriors.numpy(), **TOL)


def test_impossible_sequences():
    """-inf likelihoods (a frame no state emits; a final state never reached): no
    certification, and the public path gives zeros and -inf like the exact kernels."""
    rng = _rng("impossible")
    model = _model(rng, "left_right", "final", True, N=4)
    p, lo = _inputs(model, 2, 120, seed=9)
    lo = lo.clone()
    lo[0, 50] = float("-inf")
    cuts = [np.array([0, 40, 80], dtype=np.int64)] * 2
    r = _chunked(p, lo, [120, 3], cuts[:1] + [np.array([0], dtype=np.int64)])
    ex = _exact(p, lo, [120, 3])
    assert not np.isfinite(ex.log_lik).any()
    assert not r["ok"].any()
    got = inf._long_fb(inf._tables(p), lo, np.array([120, 3]), True, cuts=[cuts[0], np.array([0])])
    assert np.all(got.log_lik == -np.inf)
    assert np.all(got.gamma == 0.0) and np.all(got.tri == 0.0)


def test_chain_that_never_forgets_its_start():
    """Self-loops only (the state of frame 0 is kept forever): re-runs never agree early; with
    few rounds the sequence is handed over, with many it is certified; both exact."""
    N = 3
    model = _model(_rng("sticky"), "ergodic", "free", False, N=N)
    p, lo = _inputs(model, 1, 200, seed=2)
    eye = torch.eye(N, dtype=torch.bool)
    log_trans1 = torch.where(eye, 0.0, float("-inf")).double()
    tri = p.structure.triples
    keep = (tri[:, 0] == tri[:, 1]) & (tri[:, 1] == tri[:, 2])
    p = p._replace(log_trans1=log_trans1, log_trans2=torch.where(keep, 0.0, float("-inf")).double())
    cuts = [np.arange(0, 200, 25, dtype=np.int64)]
    ex = _exact(p, lo, [200])
    r = _chunked(p, lo, [200], cuts, max_rounds=2)
    assert not r["ok"][0]
    r = _chunked(p, lo, [200], cuts, max_rounds=100)
    assert r["ok"][0]
    _check(r, ex, [0], [200])
    got = inf._long_fb(inf._tables(p), lo, np.array([200]), True, cuts=cuts)
    np.testing.assert_allclose(got.gamma[0], ex.gamma[0], **TOL)


def test_serial_twin_is_bit_identical():
    rng = _rng("serial")
    model = _model(rng, "left_right", "exit", True, N=4)
    p, lo = _inputs(model, 2, 400, seed=4)
    cuts = [np.arange(0, 400, 37, dtype=np.int64), np.arange(0, 300, 50, dtype=np.int64)]
    par = _chunked(p, lo, [400, 300], cuts, launch=lambda k, w, n: k)
    ser = _chunked(p, lo, [400, 300], cuts, launch=lambda k, w, n: k.serial)
    for name in ("log_lik", "ok", "gamma", "pairs", "tri", "first", "last"):
        np.testing.assert_array_equal(par[name], ser[name], err_msg=name)


def test_boundary_consistency_bounds_the_error(monkeypatch):
    """A chain that forgets slowly, with the backward re-runs' agreement made loose (they stop at
    their first checkpoint, so the boundary messages are the first pass's, from the guess): the
    boundary pair posteriors of the two sides disagree, the sequence is not certified, the
    public path is exact; and, certified anyway, the posteriors' error per frame stays within
    the sum of the boundary gaps (the check measures what it should)."""
    N = 3
    model = _model(_rng("slow"), "ergodic", "free", False, N=N)
    p, lo = _inputs(model, 1, 240, seed=2)
    stay = p.structure.triples[:, 1] == p.structure.triples[:, 2]
    p = p._replace(log_trans2=torch.where(stay, np.log(0.995), np.log(0.0025)).double())
    cuts = [np.arange(0, 240, 30, dtype=np.int64)]
    ex = _exact(p, lo, [240])
    r = _chunked(p, lo, [240], cuts)
    assert r["ok"][0]  # exact boundaries: certified
    _check(r, ex, [0], [240])
    real = kernels_long.chunked_backward
    monkeypatch.setattr(kernels_long, "chunked_backward", lambda *a, **k: real(*a, **{**k, "delta": 0.5}))
    r = _chunked(p, lo, [240], cuts)
    assert r["info"]["forward_ok"][0] and not r["ok"][0]
    got = inf._long_fb(inf._tables(p), lo, np.array([240]), True, cuts=cuts)
    assert got.redone[0]
    np.testing.assert_allclose(got.gamma[0], ex.gamma[0], **TOL)
    monkeypatch.setattr(kernels_long, "CONSISTENT", np.inf)
    r = _chunked(p, lo, [240], cuts)
    assert r["ok"][0]
    gap_sum = (len(cuts[0]) - 1) * r["info"]["gap"][0]
    err = np.abs(r["pairs"][0] - ex.pairs[0]).sum(-1).max()
    assert 1e-10 < err <= gap_sum + 1e-13
