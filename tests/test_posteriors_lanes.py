"""The lane forward-backward kernel (numba backend of ``posteriors`` and ``expected_counts``
for batches of >= LANES / 4 sequences) against brute-force enumeration, the torch recursion
and the exact per-sequence kernels, including sequences its bound sends to the exact kernel."""

import zlib

import numpy as np
import pytest
import torch

from hmm2torch import inference as inf

from oracles import STRUCTURE_CASES, brute_force, case_model, ragged_batch, random_model


@pytest.mark.parametrize("topo,end,sparse", STRUCTURE_CASES)
def test_lanes_brute_force(topo, end, sparse):
    rng = np.random.default_rng(zlib.crc32(repr(("lanes", topo, end, sparse)).encode()))
    model = case_model(rng, topo, end, sparse)
    B, T = 12, 6
    x, lengths = ragged_batch(rng, B, T)
    with torch.no_grad():
        p, lo = model.log_params(), model.emission.log_prob(x)
    fb = inf._lanes_fb(inf._tables(p), lo, lengths, keep_pairs=True)
    assert not fb.redone.any()
    post = model.posteriors(x, lengths, backend="numba")
    ec = inf.expected_counts(p, lo, lengths, backend="numba")
    sums = {k: 0.0 for k in ("start", "t1", "tri", "end1", "end2")}
    for b in range(B):
        L = int(lengths[b])
        bf = brute_force(model, x[b, :L])
        np.testing.assert_allclose(fb.log_lik[b], bf["log_lik"], atol=1e-9)
        if not np.isfinite(bf["log_lik"]):
            assert float(post.state_posteriors[b].abs().sum()) == 0
            continue
        np.testing.assert_allclose(post.state_posteriors[b, :L], bf["gamma"], atol=1e-9)
        assert float(post.state_posteriors[b, L:].abs().sum()) == 0
        np.testing.assert_allclose(post.pair_posteriors_dense()[b, 1:L], bf["pair"][1:], atol=1e-9)
        np.testing.assert_allclose(post.trans2_counts[b], bf["tri"], atol=1e-9)
        sums["start"] = sums["start"] + bf["gamma"][0]
        sums["tri"] = sums["tri"] + bf["tri"]
        if L >= 2:
            np.testing.assert_allclose(post.end2_counts[b], bf["pair"][L - 1], atol=1e-9)
            sums["t1"] = sums["t1"] + bf["pair"][1]
            sums["end2"] = sums["end2"] + bf["pair"][L - 1]
        else:
            sums["end1"] = sums["end1"] + bf["gamma"][0]
    s = model.structure
    np.testing.assert_allclose(ec.state_posteriors, post.state_posteriors, atol=1e-12)
    np.testing.assert_allclose(ec.start_counts, sums["start"], atol=1e-9)
    np.testing.assert_allclose(ec.end1_counts, sums["end1"], atol=1e-9)
    np.testing.assert_allclose(s.dense_triples(ec.triple_counts), sums["tri"], atol=1e-9)
    np.testing.assert_allclose(s.dense_pairs(ec.trans1_counts), sums["t1"], atol=1e-9)
    np.testing.assert_allclose(s.dense_pairs(ec.end2_counts), sums["end2"], atol=1e-9)


def _compare(a, b, fields, atol):
    for name in fields:
        np.testing.assert_allclose(
            getattr(a, name).double().numpy(), getattr(b, name).double().numpy(), atol=atol, err_msg=name
        )


POST_FIELDS = (
    "log_lik",
    "state_posteriors",
    "pair_posteriors",
    "triple_counts",
    "start_counts",
    "trans1_counts",
    "end1_counts",
    "end2_counts",
)
EC_FIELDS = ("state_posteriors", "start_counts", "trans1_counts", "triple_counts", "end1_counts", "end2_counts")


@pytest.mark.parametrize("topology,N,sparse", [("ergodic", 5, False), ("left_right", 6, True), ("ergodic", 7, True)])
def test_lanes_equal_torch_on_sampled_data(topology, N, sparse):
    """Long sampled sequences of mixed lengths (several chunks, unequal lanes): lane kernel
    = torch recursion; nothing is sent to the exact kernel."""
    rng = np.random.default_rng(zlib.crc32(repr((topology, N)).encode()))
    model = random_model(rng, N, n_features=2, topology=topology, sparse=sparse)
    B, T = 70, 400
    x, _ = model.sample(B, T, generator=torch.Generator().manual_seed(N))
    lengths = torch.tensor(rng.integers(1, T + 1, B))
    with torch.no_grad():
        p, lo = model.log_params(), model.emission.log_prob(x)
        fb = inf._lanes_fb(inf._tables(p), lo, lengths, keep_pairs=False)
        assert not fb.redone.any()
        _compare(
            inf.posteriors(p, lo, lengths, backend="numba"),
            inf.posteriors(p, lo, lengths, backend="torch"),
            POST_FIELDS,
            1e-9,
        )
        ec_t = inf.expected_counts(p, lo, lengths, backend="torch")
        ec_n = inf.expected_counts(p, lo, lengths, backend="numba")
    _compare(ec_n, ec_t, EC_FIELDS, 1e-8)
    np.testing.assert_allclose(ec_n.log_lik.numpy(), ec_t.log_lik.numpy(), rtol=1e-12)


def test_lanes_fall_back_where_the_bound_trips():
    """Data far from a left-right model's means (a forced alignment whose chart spans far
    more than the float range): the lane kernel's bound sends sequences to the exact kernel,
    and every result still equals the exact per-sequence kernels and the torch recursion."""
    rng = np.random.default_rng(5)
    model = random_model(rng, 4, topology="left_right")
    B, T = 24, 300
    x, _ = model.sample(B, T, generator=torch.Generator().manual_seed(2))
    lengths = torch.tensor(rng.integers(2, T + 1, B))
    with torch.no_grad():
        p, lo = model.log_params(), model.emission.log_prob(x * 1e3)
    tb = inf._tables(p)
    fb = inf._lanes_fb(tb, lo, lengths, keep_pairs=True)
    assert fb.redone.any()
    ex = inf._exact_fb(tb, lo, lengths.numpy())
    for name in ("log_lik", "gamma", "pairs", "tri", "first", "last"):
        np.testing.assert_allclose(getattr(fb, name), getattr(ex, name), atol=1e-9, rtol=1e-12, err_msg=name)
    with torch.no_grad():
        _compare(
            inf.expected_counts(p, lo, lengths, backend="numba"),
            inf.expected_counts(p, lo, lengths, backend="torch"),
            EC_FIELDS,
            1e-8,
        )


def test_lanes_float32_log_obs():
    """float32 log-densities: statistics in float64, posteriors returned in float32."""
    rng = np.random.default_rng(9)
    model = random_model(rng, 4, dtype=torch.float32)
    x, _ = model.sample(20, 150, generator=torch.Generator().manual_seed(3))
    lengths = torch.full((20,), 150)
    with torch.no_grad():
        p, lo = model.log_params(), model.emission.log_prob(x)
        ec = inf.expected_counts(p, lo, lengths, backend="numba")
        ref = inf.expected_counts(
            p.__class__(*[t.double() if torch.is_tensor(t) else t for t in p]), lo.double(), lengths, backend="numba"
        )
    assert ec.state_posteriors.dtype == torch.float32
    assert ec.triple_counts.dtype == torch.float64
    _compare(ec, ref, EC_FIELDS, 1e-5)
