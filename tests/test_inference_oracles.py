"""HMM2 inference against brute-force enumeration of every state path."""

import zlib

import numpy as np
import pytest
import torch

from oracles import brute_force, random_model

CASES = [
    (topo, end, sparse)
    for topo in ("ergodic", "left_right", "left_right_skip")
    for end in ("free", "final", "exit")
    for sparse in (False, True)
]


def _model(rng, topo, end, sparse, N=3, cov="full", M=1):
    skip = topo == "left_right_skip"
    return random_model(
        rng,
        N,
        n_features=2,
        n_components=M,
        covariance_type=cov,
        topology="left_right" if skip else topo,
        skip=skip,
        end=end,
        sparse=sparse,
    )


@pytest.mark.parametrize("backend", ["torch", "numba"])
@pytest.mark.parametrize("topo,end,sparse", CASES)
def test_brute_force(topo, end, sparse, backend):
    rng = np.random.default_rng(zlib.crc32(repr((topo, end, sparse)).encode()))
    model = _model(rng, topo, end, sparse)
    T = 6
    x = torch.tensor(rng.normal(0, 1.5, (4, T, 2)))
    lengths = torch.tensor([6, 1, 2, 5])
    ll = model.log_likelihood(x, lengths, backend=backend).detach()
    post = model.posteriors(x, lengths, backend=backend)
    vit = model.viterbi(x, lengths, backend=backend)
    for b in range(4):
        L = int(lengths[b])
        bf = brute_force(model, x[b, :L])
        if not np.isfinite(bf["log_lik"]):
            assert ll[b] == float("-inf")
            assert float(post.state_posteriors[b].abs().sum()) == 0
            assert (vit.states[b] == -1).all()
            continue
        np.testing.assert_allclose(float(ll[b]), bf["log_lik"], rtol=0, atol=1e-9)
        np.testing.assert_allclose(post.log_lik[b], bf["log_lik"], atol=1e-9)
        np.testing.assert_allclose(post.state_posteriors[b, :L], bf["gamma"], atol=1e-9)
        assert float(post.state_posteriors[b, L:].abs().sum()) == 0
        np.testing.assert_allclose(post.pair_posteriors_dense()[b, 1:L], bf["pair"][1:], atol=1e-9)
        np.testing.assert_allclose(post.trans2_counts[b], bf["tri"], atol=1e-9)
        np.testing.assert_allclose(post.start_counts[b], bf["gamma"][0], atol=1e-9)
        if L >= 2:
            np.testing.assert_allclose(post.trans1_counts[b], bf["pair"][1], atol=1e-9)
            np.testing.assert_allclose(post.end2_counts[b], bf["pair"][L - 1], atol=1e-9)
            assert float(post.end1_counts[b].abs().sum()) == 0
        else:
            np.testing.assert_allclose(post.end1_counts[b], bf["gamma"][0], atol=1e-9)
        assert vit.states[b, :L].tolist() == bf["best_path"]
        assert (vit.states[b, L:] == -1).all()
        np.testing.assert_allclose(float(vit.log_prob[b]), bf["best_score"], atol=1e-9)


@pytest.mark.parametrize("cov", ["full", "diag", "spherical"])
def test_brute_force_mixtures(cov):
    rng = np.random.default_rng(7)
    model = _model(rng, "ergodic", "free", False, N=2, cov=cov, M=3)
    x = torch.tensor(rng.normal(0, 1.5, (1, 5, 2)))
    bf = brute_force(model, x[0])
    for backend in ("torch", "numba"):
        np.testing.assert_allclose(float(model.log_likelihood(x, backend=backend)), bf["log_lik"], atol=1e-9)
        post = model.posteriors(x, backend=backend)
        np.testing.assert_allclose(post.trans2_counts[0], bf["tri"], atol=1e-9)


def test_scaled_equals_log_on_ordinary_data():
    rng = np.random.default_rng(3)
    model = _model(rng, "ergodic", "exit", False, N=3)
    x, _ = model.sample(8, 40, generator=torch.Generator().manual_seed(0))
    lengths = torch.tensor([40, 1, 2, 3, 17, 39, 40, 5])
    a = model.log_likelihood(x, lengths, method="log").detach()
    b = model.log_likelihood(x, lengths, method="scaled")
    np.testing.assert_allclose(a, b, rtol=1e-12)


def test_log_path_survives_extreme_emissions_where_the_scaled_one_underflows():
    """A left-right model forced to its final state, with one frame that the reachable
    states explain 10^-(thousands) worse than an unreachable one: the log-space result stays
    exact (equal to brute force), the scaled path loses it."""
    rng = np.random.default_rng(11)
    model = _model(rng, "left_right", "final", True, N=3)
    mu = model.emission.means.detach()
    x = torch.tensor(rng.normal(0, 0.3, (1, 5, 2))) + mu[0, 0]
    x[0, 1] = mu[2, 0] + 60.0 * (mu[2, 0] - mu[0, 0])  # far from all states, nearest state 2
    bf = brute_force(model, x[0])
    assert np.isfinite(bf["log_lik"]) and bf["log_lik"] < -800
    for backend in ("torch", "numba"):
        np.testing.assert_allclose(float(model.log_likelihood(x, backend=backend).detach()), bf["log_lik"], rtol=1e-10)
        post = model.posteriors(x, backend=backend)
        np.testing.assert_allclose(post.state_posteriors[0], bf["gamma"], atol=1e-9)
    scaled = float(model.log_likelihood(x, method="scaled"))
    assert not np.isclose(scaled, bf["log_lik"], rtol=1e-6)


def test_first_order_special_case_is_exactly_first_order():
    """a[i, j, k] = a1[j, k] must give a first-order HMM's results (forward via numpy)."""
    rng = np.random.default_rng(5)
    N = 3
    base = random_model(rng, N, n_features=2)
    a1 = rng.dirichlet(np.ones(N), size=N)
    start = rng.dirichlet(np.ones(N))
    from hmm2torch import HMM2

    model = HMM2.from_params(start, a1, np.broadcast_to(a1, (N, N, N)).copy(), base.emission)
    x = torch.tensor(rng.normal(0, 1.5, (2, 30, 2)))
    obs = model.emission.log_prob(x).detach().numpy()
    for b in range(2):
        la = np.log(start) + obs[b, 0]
        for t in range(1, 30):
            la = np.logaddexp.reduce(la[:, None] + np.log(a1), 0) + obs[b, t]
        np.testing.assert_allclose(
            float(model.log_likelihood(x[b : b + 1]).detach()), np.logaddexp.reduce(la), rtol=1e-12
        )


def test_forced_alignment_with_a_chart_wider_than_the_float_range():
    """A 30-state left-right chain forced to its final state, on data that says 'state 0'
    for most of the sequence: the pairs that can still finish lie thousands of nats below
    the best ones. The numba result (fast kernel + exact recompute) equals the torch log-space
    recursion (per-destination logsumexp), and so do the posteriors."""
    from hmm2torch import HMM2, GaussianMixture

    N, T = 30, 36
    trans2 = np.zeros((N, N, N))
    trans1 = np.zeros((N, N))
    for j in range(N):
        nxt = [j, j + 1] if j + 1 < N else [j]
        trans1[j, nxt] = 1 / len(nxt)
        for i in (j - 1, j):
            if i >= 0:
                trans2[i, j, nxt] = 1 / len(nxt)
    start = np.eye(N)[0]
    means = np.arange(N, dtype=float)[:, None, None] * 3.0 * np.ones((1, 1, 2))
    em = GaussianMixture.from_params(np.ones((N, 1)), means, np.full((N, 1, 2), 0.1))
    model = HMM2.from_params(start, trans1, trans2, em, end="final")
    x = torch.tensor(np.repeat(means[[0]], T, 0).reshape(1, T, 2))
    x[0, -4:] = torch.tensor(means[-1, 0])
    exact = model.log_likelihood(x, backend="torch").detach()
    assert torch.isfinite(exact).all() and float(exact) < -2000
    fast = model.log_likelihood(x, backend="numba")
    np.testing.assert_allclose(float(fast), float(exact), rtol=1e-10)
    p_n, p_t = model.posteriors(x, backend="numba"), model.posteriors(x, backend="torch")
    np.testing.assert_allclose(p_n.log_lik, p_t.log_lik, rtol=1e-10)
    np.testing.assert_allclose(p_n.state_posteriors, p_t.state_posteriors, atol=1e-8)
    np.testing.assert_allclose(p_n.triple_counts, p_t.triple_counts, atol=1e-8)
    assert torch.allclose(p_n.state_posteriors.sum(-1), torch.ones(1, T, dtype=torch.float64))
    vit = model.viterbi(x)
    assert vit.states[0, -1] == N - 1 and torch.isfinite(vit.log_prob).all()


def test_fast_forward_flags_only_what_can_matter():
    """On data sampled from a left-right model (early-state pairs decay far below 1e-300 and
    are flushed) the lane kernel's error bound stays negligible, so no sequence is sent to the
    exact kernel, and the fast result equals the exact one; on the forced alignment above the
    bound trips."""
    from hmm2torch import inference as inf, kernels

    rng = np.random.default_rng(31)
    model = random_model(rng, 4, topology="left_right")
    x, _ = model.sample(40, 400, generator=torch.Generator().manual_seed(4))
    lengths = torch.full((40,), 400)
    with torch.no_grad():
        p, lo = model.log_params(), model.emission.log_prob(x)
    tb = inf._tables(p)
    order, lens = inf._length_order(lengths)
    lossy = np.zeros(lens.shape[0], dtype=bool)
    fast = kernels.forward_log_lanes(
        lo.numpy(),
        lens,
        order.numpy().astype(np.int64),
        tb.log_start,
        tb.log_end1,
        tb.t1_pairs,
        tb.end2_pairs,
        tb.pair_i,
        tb.pair_j,
        tb.src_by_dst,
        tb.a_by_dst,
        tb.dst_ptr,
        tb.growth,
        kernels.LAYOUT_TINY,
        lossy,
    )
    exact, _, _, _ = inf._numba_forward(tb, lo, lengths.numpy(), False)
    assert not lossy.any()
    np.testing.assert_allclose(fast[:40][np.argsort(order.numpy())], exact, rtol=1e-12)
