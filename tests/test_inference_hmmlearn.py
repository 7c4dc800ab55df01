"""Equality with hmmlearn: the pair-state expansion of random HMM2s, and the first-order
special case (GaussianHMM and GMMHMM)."""

import numpy as np
import pytest
import torch

from hmm2torch import HMM2
from oracles import pair_expansion, random_model

hmm = pytest.importorskip("hmmlearn.hmm")


def _gaussian_hmm(startprob, transmat, means, covars):
    m = hmm.GaussianHMM(n_components=len(startprob), covariance_type="full", init_params="", implementation="log")
    m.startprob_, m.transmat_, m.means_, m.covars_ = startprob, transmat, means, covars
    return m


@pytest.mark.parametrize("seed", range(4))
def test_pair_expansion_matches_hmmlearn(seed):
    rng = np.random.default_rng(seed)
    N, D, T = 3, 2, 25
    model = random_model(rng, N, n_features=D)
    pi, A, emit = pair_expansion(model)
    mu = model.emission.means.detach().double().numpy()[:, 0]
    cov = model.emission.covariances.detach().double().numpy()[:, 0]
    ref = _gaussian_hmm(pi, A, mu[emit], cov[emit])
    x = torch.tensor(rng.normal(0, 1.5, (3, T, D)))
    ll = model.log_likelihood(x, backend="numba")
    vit = model.viterbi(x)
    for b in range(3):
        np.testing.assert_allclose(float(ll[b]), ref.score(x[b].numpy()), rtol=1e-10)
        logp, path = ref.decode(x[b].numpy(), algorithm="viterbi")
        assert vit.states[b].tolist() == emit[path].tolist()
        np.testing.assert_allclose(float(vit.log_prob[b]), logp, rtol=1e-10)


@pytest.mark.parametrize("backend", ["torch", "numba"])
def test_first_order_case_matches_gaussian_hmm(backend):
    rng = np.random.default_rng(1)
    N, D = 4, 3
    base = random_model(rng, N, n_features=D)
    a1 = rng.dirichlet(np.ones(N), size=N)
    start = rng.dirichlet(np.ones(N))
    model = HMM2.from_params(start, a1, np.broadcast_to(a1, (N, N, N)).copy(), base.emission)
    mu = model.emission.means.detach().double().numpy()[:, 0]
    cov = model.emission.covariances.detach().double().numpy()[:, 0]
    ref = _gaussian_hmm(start, a1, mu, cov)
    x = torch.tensor(rng.normal(0, 1.5, (2, 40, D)))
    lengths = torch.tensor([40, 23])
    ll = model.log_likelihood(x, lengths, backend=backend).detach()
    post = model.posteriors(x, lengths, backend=backend)
    vit = model.viterbi(x, lengths, backend=backend)
    for b, L in enumerate(lengths.tolist()):
        xb = x[b, :L].numpy()
        np.testing.assert_allclose(float(ll[b]), ref.score(xb), rtol=1e-10)
        np.testing.assert_allclose(post.state_posteriors[b, :L], ref.predict_proba(xb), atol=1e-8)
        logp, path = ref.decode(xb)
        assert vit.states[b, :L].tolist() == path.tolist()
        np.testing.assert_allclose(float(vit.log_prob[b]), logp, rtol=1e-10)


@pytest.mark.parametrize("cov_type", ["full", "diag", "spherical"])
def test_first_order_case_matches_gmmhmm(cov_type):
    rng = np.random.default_rng(2)
    N, M, D = 3, 2, 2
    base = random_model(rng, N, n_features=D, n_components=M, covariance_type=cov_type)
    a1 = rng.dirichlet(np.ones(N), size=N)
    start = rng.dirichlet(np.ones(N))
    model = HMM2.from_params(start, a1, np.broadcast_to(a1, (N, N, N)).copy(), base.emission)
    em = model.emission
    ref = hmm.GMMHMM(n_components=N, n_mix=M, covariance_type=cov_type, init_params="")
    ref.startprob_, ref.transmat_ = start, a1
    ref.weights_ = em.weights.detach().double().numpy()
    ref.means_ = em.means.detach().double().numpy()
    ref.covars_ = em.covariances.detach().double().numpy()
    x = torch.tensor(rng.normal(0, 1.5, (1, 30, D)))
    np.testing.assert_allclose(float(model.log_likelihood(x).detach()), ref.score(x[0].numpy()), rtol=1e-10)
    np.testing.assert_allclose(model.posteriors(x).state_posteriors[0], ref.predict_proba(x[0].numpy()), atol=1e-8)
