"""The single-sequence forward (``kernels.forward_single``, the numba ``forward`` of batches
below LANES / 4 sequences) against brute-force enumeration, the torch recursion and the exact
per-sequence kernel: every ending, dense and sparse structures, ragged small batches, long
runs whose pairs decay into the deep set, impossible sequences, and the sequences whose deep
bound sends them to the exact kernel."""

import zlib

import numpy as np
import pytest
import torch

from hmm2torch import inference as inf
from hmm2torch import kernels

from oracles import STRUCTURE_CASES, brute_force, case_model, random_model


def _single(p, lo, lengths):
    """The kernel itself (no fallback): log_lik and its lossy flags."""
    tb = inf._tables(p)
    assert inf._single_ok(tb)
    lens = lengths.numpy().astype(np.int64)
    lossy = np.zeros(lens.shape[0], dtype=np.bool_)
    ll = kernels.forward_single(inf._obs(lo), lens, *tb.log_space()[:8], tb.a_by_dst, tb.dst_ptr, lossy)
    return ll, lossy


@pytest.mark.parametrize("topo,end,sparse", STRUCTURE_CASES)
@pytest.mark.parametrize("B", [1, 2, 3, 7])
def test_single_forward_brute_force(topo, end, sparse, B):
    rng = np.random.default_rng(zlib.crc32(repr(("single", topo, end, sparse, B)).encode()))
    model = case_model(rng, topo, end, sparse)
    T = 6
    x = torch.tensor(rng.normal(0, 1.5, (B, T, 2)))
    lengths = torch.tensor(rng.integers(1, T + 1, B))
    lengths[: min(B, 3)] = torch.tensor([1, 2, T])[: min(B, 3)]
    with torch.no_grad():
        p, lo = model.log_params(), model.emission.log_prob(x)
        ll = inf.forward(p, lo, lengths, backend="numba").log_lik
        ref = inf.forward(p, lo, lengths, backend="torch").log_lik
    raw, lossy = _single(p, lo, lengths)
    assert not lossy.any()
    np.testing.assert_array_equal(raw, ll.numpy())
    for b in range(B):
        bf = brute_force(model, x[b, : int(lengths[b])])
        np.testing.assert_allclose(ll[b], bf["log_lik"], atol=1e-9)
    np.testing.assert_allclose(ll.numpy(), ref.numpy(), rtol=1e-12, atol=1e-10)


@pytest.mark.parametrize(
    "topology,N,sparse,scale",
    [
        ("left_right", 10, True, 1.0),
        ("left_right", 6, False, 3.0),
        ("ergodic", 8, False, 1.0),
        ("ergodic", 5, True, 4.0),
    ],
)
def test_single_forward_long_runs_equal_torch(topology, N, sparse, scale):
    """Long sampled runs (B = 1 and a ragged B = 3; scaled data spreads the chart far beyond
    the float range, so most pairs decay into the deep set): the kernel alone, without the
    exact fallback, equals the torch recursion and the exact kernel."""
    rng = np.random.default_rng(zlib.crc32(repr((topology, N, scale)).encode()))
    model = random_model(rng, N, n_features=2, topology=topology, sparse=sparse)
    for B, T in ((1, 3000), (3, 1500)):
        x, _ = model.sample(B, T, generator=torch.Generator().manual_seed(N + B))
        lengths = torch.tensor([T, T // 2, 7][:B])
        with torch.no_grad():
            p, lo = model.log_params(), model.emission.log_prob(x * scale)
            ref = inf.forward(p, lo, lengths, backend="torch").log_lik
        raw, lossy = _single(p, lo, lengths)
        assert not lossy.any()
        exact = inf._numba_forward(inf._tables(p), lo, lengths.numpy().astype(np.int64), False)[0]
        np.testing.assert_allclose(raw, ref.numpy(), rtol=1e-12)
        np.testing.assert_allclose(raw, exact, rtol=1e-13)


def test_single_forward_float32():
    """float32 log-densities: the float64 arithmetic of the kernel equals the torch float64
    recursion on the same inputs; the result comes back in float32."""
    rng = np.random.default_rng(11)
    model = random_model(rng, 6, topology="left_right", dtype=torch.float32)
    x, _ = model.sample(2, 2000, generator=torch.Generator().manual_seed(1))
    lengths = torch.tensor([2000, 1200])
    with torch.no_grad():
        p, lo = model.log_params(), model.emission.log_prob(x)
        ll = inf.forward(p, lo, lengths, backend="numba").log_lik
        p64 = p._replace(
            **{k: getattr(p, k).double() for k in ("log_start", "log_trans1", "log_trans2", "log_end1", "log_end2")}
        )
        ref = inf.forward(p64, lo.double(), lengths, backend="torch").log_lik
    assert ll.dtype == torch.float32
    np.testing.assert_allclose(ll.double().numpy(), ref.numpy(), rtol=1e-6)


def test_single_forward_impossible_and_blocked_frames():
    """-inf emissions: a frame no state can emit gives -inf, as does an end that no path
    reaches; frames that block some states leave the others exact."""
    rng = np.random.default_rng(4)
    model = random_model(rng, 4, topology="left_right", end="final")
    B, T = 3, 40
    x, _ = model.sample(B, T, generator=torch.Generator().manual_seed(0))
    lengths = torch.tensor([T, T, 3])
    with torch.no_grad():
        p, lo = model.log_params(), model.emission.log_prob(x).clone()
    lo[0, 20, :] = float("-inf")  # sequence 0: impossible
    lo[1, 10:30, 0] = float("-inf")  # sequence 1: state 0 blocked for a while
    lo[2, 1:, 3] = float("-inf")  # sequence 2: the final state never reached
    ll = inf.forward(p, lo, lengths, backend="numba").log_lik
    ref = inf.forward(p, lo, lengths, backend="torch").log_lik
    raw, lossy = _single(p, lo, lengths)
    assert not lossy.any()
    assert ll[0] == float("-inf") and ll[2] == float("-inf") and torch.isfinite(ll[1])
    np.testing.assert_allclose(ll.numpy(), ref.numpy(), rtol=1e-12)
    np.testing.assert_array_equal(raw, ll.numpy())


def test_single_forward_flags_a_deep_pair_that_takes_over():
    """A left-right run that passes state 0 early (state 0 decays far below the front, into
    the deep set), then meets frames only state 0 can emit: the true forward continues from
    the deep pair (0, 0). The kernel flags the sequence and the public call's exact fallback
    equals the torch recursion."""
    rng = np.random.default_rng(8)
    model = random_model(rng, 3, topology="left_right")
    T = 600
    x, _ = model.sample(1, T, generator=torch.Generator().manual_seed(3))
    lengths = torch.tensor([T])
    with torch.no_grad():
        p, lo = model.log_params(), model.emission.log_prob(x).clone()
    lo[0, :300, 0] -= 50.0  # state 0 decays by 50 nats a frame: deep after a few frames
    lo[0, 300:, 1:] = float("-inf")  # then only state 0 can emit
    raw, lossy = _single(p, lo, lengths)
    assert lossy[0]
    ll = inf.forward(p, lo, lengths, backend="numba").log_lik
    ref = inf.forward(p, lo, lengths, backend="torch").log_lik
    assert torch.isfinite(ref[0])
    np.testing.assert_allclose(ll.numpy(), ref.numpy(), rtol=1e-12)


def test_single_forward_serial_twin_and_small_transitions():
    """The serial twin equals the parallel kernel bit for bit; a model with a transition
    below exp(MIN_LOG_A) takes the exact kernel and still equals the torch recursion."""
    rng = np.random.default_rng(2)
    model = random_model(rng, 5, topology="ergodic")
    x, _ = model.sample(7, 300, generator=torch.Generator().manual_seed(5))
    lengths = torch.tensor(rng.integers(1, 301, 7))
    with torch.no_grad():
        p, lo = model.log_params(), model.emission.log_prob(x)
    tb = inf._tables(p)
    lens = lengths.numpy().astype(np.int64)
    args = (inf._obs(lo), lens, *tb.log_space()[:8], tb.a_by_dst, tb.dst_ptr)
    par = kernels.forward_single(*args, np.zeros(7, dtype=np.bool_))
    ser = kernels.forward_single.serial(*args, np.zeros(7, dtype=np.bool_))
    np.testing.assert_array_equal(par, ser)
    log_a = p.log_trans2.clone()
    log_a[0] = kernels.MIN_LOG_A - 5.0
    p_small = p._replace(log_trans2=log_a)
    assert not inf._single_ok(inf._tables(p_small))
    np.testing.assert_allclose(
        inf.forward(p_small, lo, lengths, backend="numba").log_lik.numpy(),
        inf.forward(p_small, lo, lengths, backend="torch").log_lik.numpy(),
        rtol=1e-12,
    )


FB_FIELDS = ("log_lik", "gamma", "pairs", "tri", "first", "last")


@pytest.mark.parametrize("topo,end,sparse", STRUCTURE_CASES)
def test_split_forward_backward_brute_force(topo, end, sparse):
    """The two-task forward-backward (forward and backward concurrently, posteriors in time
    blocks) of ragged batches of 1, 2, 3 and 7 sequences equals brute-force enumeration and
    the fused exact kernels, impossible sequences included."""
    rng = np.random.default_rng(zlib.crc32(repr(("split", topo, end, sparse)).encode()))
    model = case_model(rng, topo, end, sparse)
    T = 6
    for B in (1, 2, 3, 7):
        x = torch.tensor(rng.normal(0, 1.5, (B, T, 2)))
        lengths = torch.tensor(rng.integers(1, T + 1, B))
        lengths[: min(B, 3)] = torch.tensor([T, 2, 1])[: min(B, 3)]
        with torch.no_grad():
            p, lo = model.log_params(), model.emission.log_prob(x).clone()
        if B == 7:
            lo[6, 3, :] = float("-inf")
        tb = inf._tables(p)
        lens = lengths.numpy().astype(np.int64)
        sp, ex = inf._split_fb(tb, lo, lens), inf._exact_fb(tb, lo, lens)
        for name in FB_FIELDS:
            np.testing.assert_allclose(getattr(sp, name), getattr(ex, name), atol=1e-12, err_msg=name)
        for b in range(B):
            L = int(lengths[b])
            if B == 7 and b == 6 and L > 3:  # the blocked frame: impossible, no statistics
                assert sp.log_lik[b] == float("-inf") and not sp.gamma[b].any() and not sp.tri[b].any()
                continue
            bf = brute_force(model, x[b, :L])
            np.testing.assert_allclose(sp.log_lik[b], bf["log_lik"], atol=1e-9)
            if np.isfinite(bf["log_lik"]):
                np.testing.assert_allclose(sp.gamma[b, :L], bf["gamma"], atol=1e-9)
                np.testing.assert_allclose(
                    model.structure.dense_triples(torch.from_numpy(sp.tri[b])), bf["tri"], atol=1e-9
                )


def test_posteriors_of_a_long_run_take_the_two_task_path(monkeypatch):
    """A run long enough for the threads: with the time-chunked lanes out of the way (the
    exact path they hand uncertified sequences to), ``posteriors`` (numba) takes the two-task
    path when numba runs two threads, and equals the fused exact kernels and, on a shorter
    run, the torch recursion."""
    monkeypatch.setattr(inf, "LONG_RUN", 10**9)
    rng = np.random.default_rng(6)
    model = random_model(rng, 10, topology="left_right", sparse=True)
    x, _ = model.sample(1, 30_000, generator=torch.Generator().manual_seed(0))
    lengths = torch.tensor([30_000])
    with torch.no_grad():
        p, lo = model.log_params(), model.emission.log_prob(x)
    tb = inf._tables(p)
    lens = lengths.numpy().astype(np.int64)
    work = 2.0 * float(lens.sum()) * tb.dst.shape[0]
    if kernels.HAVE_NUMBA and kernels.launch(kernels.forward_backward_tasks, work, 2) is kernels.forward_backward_tasks:
        calls = []
        real = inf._split_fb
        try:
            inf._split_fb = lambda *a: calls.append(1) or real(*a)
            post = inf.posteriors(p, lo, lengths, backend="numba")
        finally:
            inf._split_fb = real
        assert calls
    else:
        post = inf.posteriors(p, lo, lengths, backend="numba")
    ex = inf._exact_fb(tb, lo, lens)
    np.testing.assert_allclose(post.log_lik.numpy(), ex.log_lik, rtol=1e-13)
    np.testing.assert_allclose(post.state_posteriors.numpy(), ex.gamma, atol=1e-12)
    np.testing.assert_allclose(post.triple_counts.numpy(), ex.tri, rtol=1e-10, atol=1e-9)
    short = torch.tensor([2_000])
    with torch.no_grad():
        sp = inf._split_fb(tb, lo[:, :2_000], short.numpy().astype(np.int64))
        ref = inf.posteriors(p, lo[:, :2_000], short, backend="torch")
    np.testing.assert_allclose(sp.log_lik, ref.log_lik.numpy(), rtol=1e-12)
    np.testing.assert_allclose(sp.gamma, ref.state_posteriors.numpy(), atol=1e-10)
    np.testing.assert_allclose(sp.tri, ref.triple_counts.numpy(), rtol=1e-10, atol=1e-8)
