"""The benchmark's pair expansion is an exact first-order equivalent of an HMM2.

Checked against a brute-force enumeration of all HMM2 state paths for tiny
models, and the expansion run through the peers hmmlearn and pomegranate (both in the dev extra).
"""

import itertools

import numpy as np
import pytest
from scipy.special import logsumexp

from hmm2torch.bench.models import gaussian_logpdf, random_hmm2, reachable_pairs, sample, topology_masks
from hmm2torch.bench.peers import (
    expand_model,
    expand_pairs,
    expanded_log_likelihood,
    expanded_viterbi,
    reference_log_likelihoods,
)


def brute_force(start, trans1, trans2, log_obs):
    """Log joint of every HMM2 path: returns (logsumexp, max, argmax path)."""
    t_len, n = log_obs.shape
    with np.errstate(divide="ignore"):
        ls, l1, l2 = np.log(start), np.log(trans1), np.log(trans2)
    scores, paths = [], []
    for path in itertools.product(range(n), repeat=t_len):
        s = ls[path[0]] + log_obs[0, path[0]]
        if t_len > 1:
            s += l1[path[0], path[1]] + log_obs[1, path[1]]
        for t in range(2, t_len):
            s += l2[path[t - 2], path[t - 1], path[t]] + log_obs[t, path[t]]
        scores.append(s)
        paths.append(path)
    scores = np.array(scores)
    best = int(np.argmax(scores))
    return float(logsumexp(scores)), float(scores[best]), np.array(paths[best])


CASES = [(n, t, st, seed) for n in (2, 3) for t in (1, 2, 3, 5) for st in ("left_right", "ergodic") for seed in (0, 1)]


@pytest.mark.parametrize("n,t_len,structure,seed", CASES)
@pytest.mark.parametrize("restrict", [True, False])
def test_expansion_matches_brute_force(n, t_len, structure, seed, restrict):
    m = random_hmm2(n, 2, structure, seed=seed)
    rng = np.random.default_rng(100 + seed)
    log_obs = rng.normal(0.0, 2.0, size=(t_len, n))
    exp = expand_pairs(m.start, m.trans1, m.trans2, restrict=restrict)
    ll_bf, best_bf, path_bf = brute_force(m.start, m.trans1, m.trans2, log_obs)
    assert expanded_log_likelihood(exp, log_obs) == pytest.approx(ll_bf, abs=1e-9)
    lp, states = expanded_viterbi(exp, log_obs)
    assert lp == pytest.approx(best_bf, abs=1e-9)
    np.testing.assert_array_equal(states, path_bf)


def test_expansion_random_dense_parameters():
    """Arbitrary dense parameters (not from the generator), N = 3, T = 5."""
    rng = np.random.default_rng(7)
    n = 3
    start = rng.dirichlet(np.ones(n))
    trans1 = rng.dirichlet(np.ones(n), size=n)
    trans2 = rng.dirichlet(np.ones(n), size=(n, n))
    log_obs = rng.normal(size=(5, n))
    exp = expand_pairs(start, trans1, trans2)
    assert exp.n_states == n + n * n
    assert expanded_log_likelihood(exp, log_obs) == pytest.approx(
        brute_force(start, trans1, trans2, log_obs)[0], abs=1e-9
    )


def test_expansion_sparse_zero_start_and_triples():
    """Zeros in start / trans1 / trans2 shrink the reachable set, exactly."""
    n = 3
    start = np.array([0.0, 0.4, 0.6])
    trans1 = np.array([[1.0, 0.0, 0.0], [0.0, 0.5, 0.5], [0.0, 0.0, 1.0]])
    trans2 = np.full((n, n, n), 1.0 / 3)
    trans2[1, 1] = [0.0, 0.2, 0.8]
    trans2[1, 2] = [0.0, 0.0, 1.0]
    trans2[2, 2] = [0.0, 0.0, 1.0]
    exp = expand_pairs(start, trans1, trans2)
    assert reachable_pairs(start, trans1, trans2) == [(1, 1), (1, 2), (2, 2)]
    assert exp.n_states == 2 + 3  # first-frame (., 1), (., 2) + three pairs
    assert exp.labels() == [(None, 1), (None, 2), (1, 1), (1, 2), (2, 2)]
    rng = np.random.default_rng(3)
    for t_len in (1, 2, 4, 5):
        log_obs = rng.normal(size=(t_len, n))
        ll_bf, best, path = brute_force(start, trans1, trans2, log_obs)
        assert expanded_log_likelihood(exp, log_obs) == pytest.approx(ll_bf, abs=1e-9)
        assert expanded_viterbi(exp, log_obs)[0] == pytest.approx(best, abs=1e-9)


@pytest.mark.parametrize("structure", ["left_right", "ergodic"])
@pytest.mark.parametrize("n", [1, 3, 5])
def test_expansion_is_stochastic_and_sized(structure, n):
    m = random_hmm2(n, 2, structure, seed=n)
    exp = expand_model(m)
    np.testing.assert_allclose(exp.startprob.sum(), 1.0)
    np.testing.assert_allclose(exp.transmat.sum(axis=1), 1.0)
    assert np.all(exp.startprob[exp.prev >= 0] == 0)
    if structure == "left_right":
        # (., 0), then (0,0), (0,1), (1,1), ..., (n-1, n-1)
        assert exp.n_states == 2 * n
        assert exp.nnz == 4 * n - 2  # 4n - 4 triples (n > 1) + 2 first steps
    else:
        assert exp.n_states == n + n * n
        assert exp.nnz == n * n + n**3
    assert exp.nnz - m.n_triples() == int((m.trans1[m.start > 0] > 0).sum())


@pytest.mark.parametrize("structure", ["left_right", "ergodic"])
def test_models_respect_topology(structure):
    m = random_hmm2(4, 3, structure, seed=2)
    ms, m1, m2 = topology_masks(4, structure)
    assert np.all(m.start[~ms] == 0) and np.all(m.trans1[~m1] == 0)
    assert np.all(m.trans2[~m2] == 0)
    np.testing.assert_allclose(m.start.sum(), 1.0)
    np.testing.assert_allclose(m.trans1.sum(-1), 1.0)
    np.testing.assert_allclose(m.trans2.sum(-1), 1.0)
    ev = np.linalg.eigvalsh(m.covs)
    assert ev.min() > 0.4 and ev.max() < 2.1
    x, lengths, states = sample(m, 6, 30, seed=1, mixed_lengths=True)
    assert x.shape == (6, 30, 3) and x.dtype == np.float32
    assert lengths[0] == 30 and lengths.min() >= 15
    pad = np.arange(30)[None] >= lengths[:, None]
    assert np.all(states[pad] == -1) and np.all(x[pad] == 0)
    # sampled paths only use allowed moves
    for b in range(6):
        q = states[b, : lengths[b]]
        assert m.start[q[0]] > 0
        if len(q) > 1:
            assert m.trans1[q[0], q[1]] > 0
        assert all(m.trans2[q[t - 2], q[t - 1], q[t]] > 0 for t in range(2, len(q)))


def test_gaussian_logpdf_matches_scipy():
    from scipy.stats import multivariate_normal

    m = random_hmm2(3, 4, "ergodic", seed=5)
    x = np.random.default_rng(0).normal(size=(7, 4))
    got = gaussian_logpdf(x, m.means, m.covs)
    for i in range(3):
        np.testing.assert_allclose(
            got[:, i], multivariate_normal(m.means[i], m.covs[i]).logpdf(x), rtol=1e-10, atol=1e-10
        )


def _peer_case():
    m = random_hmm2(3, 2, "left_right", seed=4)
    x, lengths, _ = sample(m, 3, 12, seed=4)
    exp = expand_model(m)
    ref = reference_log_likelihoods(m, x, lengths, exp)
    # reference == brute force on the first sequence (3^12 paths is too many: T=6)
    lo = gaussian_logpdf(x[0, :6], m.means, m.covs)
    assert expanded_log_likelihood(exp, lo) == pytest.approx(brute_force(m.start, m.trans1, m.trans2, lo)[0], abs=1e-9)
    return m, x, lengths, exp, ref


@pytest.mark.parametrize("implementation", ["log", "scaling"])
def test_hmmlearn_peer_on_expansion(implementation):
    from hmm2torch.bench.peers import HmmlearnPeer

    m, x, lengths, exp, ref = _peer_case()
    peer = HmmlearnPeer(implementation).prepare(m, exp, x, lengths)
    assert peer.forward()[0] == pytest.approx(ref.sum(), rel=1e-6)
    post = peer.posteriors()
    np.testing.assert_allclose(post.sum(-1), 1.0, atol=1e-6)
    path = exp.to_hmm2_states(peer.viterbi()).reshape(3, 12)
    for b in range(3):
        lo = gaussian_logpdf(x[b], m.means, m.covs)
        np.testing.assert_array_equal(path[b], expanded_viterbi(exp, lo)[1])


def test_pomegranate_peer_on_expansion():
    from hmm2torch.bench.peers import PomegranatePeer

    m, x, lengths, exp, ref = _peer_case()
    peer = PomegranatePeer().prepare(m, exp, x, lengths)
    np.testing.assert_allclose(peer.forward(), ref, rtol=1e-4)
    np.testing.assert_allclose(peer.posteriors().sum(-1), 1.0, atol=1e-4)
    path = exp.to_hmm2_states(peer.viterbi())
    lo = gaussian_logpdf(x[0], m.means, m.covs)
    np.testing.assert_array_equal(path[0], expanded_viterbi(exp, lo)[1])
