"""The time-chunked lane forward of few long sequences (``kernels_long.chunked_forward``, the
numba ``forward`` of batches below LANES / 4 sequences with a run of at least ``LONG_RUN``
frames) against the exact per-sequence kernel and the torch recursion: every ending, dense
and sparse, left-right and ergodic structures, chunk boundaries at every position and chunks
of one frame, ragged small batches, impossible sequences, a dynamic range that must send a
sequence to the exact kernel, and a chain that never forgets its start (every re-run runs to
its chunk's end)."""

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


def _rng(*key):
    return np.random.default_rng(zlib.crc32(repr(key).encode()))


def _model(rng, topo, end, sparse, N=4, dtype=torch.float64):
    skip = topo == "left_right_skip"
    return random_model(
        rng, N, n_features=2, topology="left_right" if skip else topo, skip=skip, end=end, sparse=sparse, dtype=dtype
    )


def _chunked(p, lo, lengths, cuts, kernel_launch=kernels.launch, max_rounds=10_000):
    """The chunked kernel itself (no fallback): log_lik, ok flags and diagnostics."""
    tb = inf._tables(p)
    lens = np.asarray(lengths, dtype=np.int64)
    return kernels_long.chunked_forward(
        inf._obs(lo), lens, cuts, *inf._long_tables(tb), kernels.LAYOUT_TINY, kernel_launch, max_rounds=max_rounds
    )


def _exact(p, lo, lengths):
    return inf._numba_forward(inf._tables(p), lo, np.asarray(lengths, dtype=np.int64), False)[0]


def _inputs(model, B, T, seed, scale=1.0):
    x, _ = model.sample(B, T, generator=torch.Generator().manual_seed(seed))
    with torch.no_grad():
        return model.log_params(), model.emission.log_prob(x * scale)


@pytest.mark.parametrize("topo,end,sparse", CASES)
def test_chunked_forward_equals_exact(topo, end, sparse):
    """Ragged B = 3 runs cut into chunks of random lengths (a one-frame chunk and a two-frame
    head among them): the kernel alone certifies every sequence and equals the exact kernel
    and the torch recursion; the re-runs stop early (the boundaries agree)."""
    rng = _rng("chunks", topo, end, sparse)
    model = _model(rng, topo, end, sparse)
    T = 400
    p, lo = _inputs(model, 3, T, seed=1)
    lengths = np.array([T, 251, 90])
    cuts = []
    for L in lengths:
        inner = np.sort(rng.choice(np.arange(3, L), size=min(8, L - 3), replace=False))
        cuts.append(np.concatenate([[0, 2], inner]))  # head of two frames, then random chunks
    cuts[0] = np.concatenate([cuts[0], [T - 1]]) if cuts[0][-1] != T - 1 else cuts[0]  # a last one-frame chunk
    ll, ok, info = _chunked(p, lo, lengths, cuts)
    assert ok.all()
    exact = _exact(p, lo, lengths)
    ref = inf.forward(p, lo, torch.from_numpy(lengths), backend="torch").log_lik.numpy()
    np.testing.assert_allclose(ll, exact, rtol=1e-12, atol=1e-10)
    np.testing.assert_allclose(ll, ref, rtol=1e-12, atol=1e-10)
    chunk_frames = np.concatenate([np.diff(np.append(c, L))[1:] for c, L in zip(cuts, lengths)])
    if topo == "ergodic":  # the chain forgets its start: some re-runs stopped early
        assert (info["rerun_frames"][: chunk_frames.size] < chunk_frames).any()


@pytest.mark.parametrize("topo", ["ergodic", "left_right"])
def test_every_boundary_position_and_one_frame_chunks(topo):
    """One boundary at every position of a short run, and a run cut into one-frame chunks:
    the same log-likelihood as the exact kernel each time."""
    rng = _rng("positions", topo)
    model = _model(rng, topo, "final", False, N=3)
    T = 14
    p, lo = _inputs(model, 1, T, seed=2)
    exact = _exact(p, lo, [T])
    for cut in range(2, T):
        ll, ok, _ = _chunked(p, lo, [T], [np.array([0, cut])])
        assert ok.all()
        np.testing.assert_allclose(ll, exact, rtol=1e-12, atol=1e-10)
    ll, ok, info = _chunked(p, lo, [T], [np.concatenate([[0], np.arange(2, T)])])
    assert ok.all()
    np.testing.assert_allclose(ll, exact, rtol=1e-12, atol=1e-10)


@pytest.mark.parametrize("topology,N,sparse", [("left_right", 10, True), ("ergodic", 6, False)])
def test_dispatch_long_runs_equal_exact(topology, N, sparse):
    """``inference.forward`` of a B = 1 run and a ragged B = 3 batch (lengths T, T/2 and 1)
    above LONG_RUN takes the chunked path (a spy counts its calls) and equals the exact
    kernel and the torch recursion."""
    rng = _rng("dispatch", topology, N)
    model = random_model(rng, N, n_features=2, topology=topology, sparse=sparse)
    T = inf.LONG_RUN
    calls = []
    real = kernels_long.chunked_forward

    def spy(*a, **k):
        out = real(*a, **k)
        calls.append(out[1])
        return out

    kernels_long.chunked_forward = spy
    try:
        for B in (1, 3):
            p, lo = _inputs(model, B, T, seed=B)
            lengths = torch.tensor([T, T // 2, 1][:B])
            ll = inf.forward(p, lo, lengths, backend="numba").log_lik
            ref = inf.forward(p, lo, lengths, backend="torch").log_lik
            np.testing.assert_allclose(ll.numpy(), _exact(p, lo, lengths.numpy()), rtol=1e-12)
            np.testing.assert_allclose(ll.numpy(), ref.numpy(), rtol=1e-12)
    finally:
        kernels_long.chunked_forward = real
    assert len(calls) == 2 and all(ok.all() for ok in calls)


def test_extreme_dynamic_range_falls_back_exactly():
    """Densities scaled far beyond the float range (frame maxima collapse in the mantissa
    chart): the kernel flags the sequences and the public call's fallback equals the exact
    kernel."""
    rng = _rng("extreme")
    model = random_model(rng, 6, n_features=2, topology="left_right")
    T = 2000
    p, lo = _inputs(model, 2, T, seed=3, scale=40.0)
    lengths = torch.tensor([T, 1500])
    _, ok, _ = _chunked(p, lo, lengths.numpy(), kernels_long.default_cuts(lengths.numpy()))
    assert not ok.all()
    ll = inf.forward(p, lo, lengths, backend="numba").log_lik
    ref = inf.forward(p, lo, lengths, backend="torch").log_lik
    np.testing.assert_allclose(ll.numpy(), _exact(p, lo, lengths.numpy()), rtol=1e-12)
    np.testing.assert_allclose(ll.numpy(), ref.numpy(), rtol=1e-12)


def test_impossible_sequences_are_minus_inf():
    """A frame no state can emit, and an end no path reaches: -inf, as the torch recursion;
    a sequence that only blocks some states for a while stays exact."""
    rng = _rng("impossible")
    model = random_model(rng, 4, n_features=2, topology="left_right", end="final")
    T = 1500
    p, lo = _inputs(model, 3, T, seed=4)
    lo = lo.clone()
    lo[0, 700, :] = float("-inf")
    lo[1, 300:900, 0] = float("-inf")
    lo[2, 1:, 3] = float("-inf")  # the final state never reached
    lengths = torch.tensor([T, T, 1200])
    ll = inf.forward(p, lo, lengths, backend="numba").log_lik
    ref = inf.forward(p, lo, lengths, backend="torch").log_lik
    assert ll[0] == float("-inf") and ll[2] == float("-inf") and torch.isfinite(ll[1])
    np.testing.assert_allclose(ll.numpy(), ref.numpy(), rtol=1e-12)


def test_a_chain_that_never_forgets_its_start():
    """Second-order transitions that only stay (a left-right chain whose states never move):
    the true boundary message never agrees with the guessed one, so each re-run from a true
    message runs to its chunk's end, one chunk a round (the sequential cost), and the public
    call's result is still exact."""
    rng = _rng("never forgets")
    model = random_model(rng, 4, n_features=2, topology="left_right")
    T = 600
    p, lo = _inputs(model, 1, T, seed=5)
    s = p.structure
    stay = s.triples[:, 1] == s.triples[:, 2]
    p = p._replace(log_trans2=torch.where(stay, torch.zeros_like(p.log_trans2), torch.full_like(p.log_trans2, -np.inf)))
    cuts = [np.arange(0, T, 50)]
    ll, ok, info = _chunked(p, lo, [T], cuts)
    assert info["rounds"] == len(cuts[0]) - 1
    n = len(cuts[0]) - 1  # round 1 re-runs every chunk, each later round the next one only
    assert info["rerun_frames"][0] == 50
    np.testing.assert_array_equal(info["rerun_frames"][n:], 50)
    _, ok3, info3 = _chunked(p, lo, [T], cuts, max_rounds=3)  # the default: give up after 3 rounds
    assert info3["rounds"] == 3 and not ok3.any()
    exact = _exact(p, lo, [T])
    if ok.all():
        np.testing.assert_allclose(ll, exact, rtol=1e-12)
    lengths = torch.tensor([T])
    ref = inf.forward(p, lo, lengths, backend="torch").log_lik.numpy()
    np.testing.assert_allclose(inf._long_forward(inf._tables(p), lo, np.array([T]), cuts), exact, rtol=1e-12)
    np.testing.assert_allclose(exact, ref, rtol=1e-12)


def test_serial_twin_and_float32():
    """The serial twin gives bit-identical results to the parallel kernel; float32
    log-densities give the same result as their float64 cast."""
    rng = _rng("twin")
    model = random_model(rng, 5, n_features=2, topology="ergodic")
    T = 3000
    p, lo = _inputs(model, 2, T, seed=6)
    lengths = np.array([T, 2100])
    cuts = kernels_long.default_cuts(lengths, max_chunk=128)
    par = _chunked(p, lo, lengths, cuts, kernel_launch=lambda k, work, parts: k)
    ser = _chunked(p, lo, lengths, cuts, kernel_launch=lambda k, work, parts: k.serial)
    np.testing.assert_array_equal(par[0], ser[0])
    np.testing.assert_array_equal(par[1], ser[1])
    lo32 = lo.float()
    a = _chunked(p, lo32, lengths, cuts)
    b = _chunked(p, lo32.double(), lengths, cuts)
    np.testing.assert_array_equal(a[0], b[0])
    assert a[1].all()


def test_bad_cuts_are_refused():
    rng = _rng("cuts")
    model = random_model(rng, 3, n_features=2)
    p, lo = _inputs(model, 1, 20, seed=7)
    for cuts in ([np.array([0, 1])], [np.array([2, 5])], [np.array([0, 5, 5])], [np.array([0, 20])]):
        with pytest.raises(ValueError, match="cuts"):
            _chunked(p, lo, [20], cuts)


def test_stale_starts_never_takes_an_agreement_from_an_inexact_start():
    """The re-run bookkeeping: walking a chain from its exact first chunk, the first chunk
    whose last run started from anything but its predecessor's output (here one ulp off, as
    a run started from a guessed boundary that ran to its end) is queued again with the exact
    start, and the chunks after it are not judged; queued or failed chunks stop the walk; a
    chain of one chunk has nothing to check."""
    rng = np.random.default_rng(0)
    out = rng.uniform(0.1, 1.0, size=(7, 3))
    used = np.zeros((7, 3))
    used[1], used[3] = out[0], out[2]
    used[2] = np.nextafter(out[1], 2.0)  # started one ulp away from chunk 1's output
    used[5] = out[4]
    settled = np.ones(7, dtype=bool)
    chains = [np.array([0, 1, 2, 3]), np.array([4, 5]), np.array([6])]
    stale = kernels_long._stale_starts(chains, out, used, settled)
    assert stale.tolist() == [2]
    np.testing.assert_array_equal(used[2], out[1])
    assert kernels_long._stale_starts(chains, out, used, settled).tolist() == []  # now exact
    used[3] = out[1]  # chunk 3 started from the wrong message, but chunk 2 is queued: not judged
    settled[2] = False
    assert kernels_long._stale_starts(chains, out, used, settled).tolist() == []
    settled[2] = True
    assert kernels_long._stale_starts(chains, out, used, settled).tolist() == [3]
