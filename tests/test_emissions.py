"""Gaussian mixture emissions: the fused CPU kernel equals the torch path and scipy."""

import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal

from hmm2torch import GaussianMixture
from oracles import random_model


@pytest.mark.parametrize("cov", ["full", "diag", "spherical"])
def test_log_prob_matches_scipy(cov):
    model = random_model(np.random.default_rng(0), 3, n_features=3, n_components=2, covariance_type=cov)
    em = model.emission
    x = torch.tensor(np.random.default_rng(1).normal(0, 2, (50, 3)))
    w, mu, c = (em.weights.detach().numpy(), em.means.detach().numpy(), em.covariances.detach().numpy())
    ref = np.zeros((50, 3))
    for n in range(3):
        dens = 0
        for m in range(2):
            cv = c[n, m] if cov == "full" else np.diag(c[n, m] if cov == "diag" else np.full(3, c[n, m]))
            dens = dens + w[n, m] * multivariate_normal(mu[n, m], cv).pdf(x.numpy())
        ref[:, n] = np.log(dens)
    with torch.no_grad():
        np.testing.assert_allclose(em.log_prob(x).numpy(), ref, rtol=1e-10)  # kernel
    np.testing.assert_allclose(em.log_prob(x).detach().numpy(), ref, rtol=1e-10)  # torch path


@pytest.mark.parametrize("cov", ["full", "diag", "spherical"])
def test_float32_kernel_is_accurate_far_from_the_origin(cov):
    rng = np.random.default_rng(2)
    D = 4
    means = 200.0 + rng.normal(0, 1, (2, 1, D))  # sonar-like ranges, unit spread
    shape = {"full": (2, 1, D, D), "diag": (2, 1, D), "spherical": (2, 1)}[cov]
    covs = {
        "full": np.tile(np.eye(D) * 0.5, (2, 1, 1, 1)),
        "diag": np.full(shape, 0.5),
        "spherical": np.full(shape, 0.5),
    }[cov]
    em64 = GaussianMixture.from_params(np.ones((2, 1)), means, covs)
    em32 = GaussianMixture.from_params(np.ones((2, 1)), means, covs, dtype=torch.float32)
    x = torch.tensor(200.0 + rng.normal(0, 2, (100, D)))
    with torch.no_grad():
        ref = em64.log_prob(x)
        got = em32.log_prob(x.float())
    assert got.dtype == torch.float32
    torch.testing.assert_close(got.double(), ref, rtol=1e-5, atol=1e-4)


def test_accumulate_update_recovers_a_gaussian():
    rng = np.random.default_rng(3)
    em = GaussianMixture(1, 1, 2, "full", dtype=torch.float64)
    L = np.array([[1.0, 0.0], [0.6, 0.5]])
    x = torch.tensor(rng.normal(size=(20000, 2)) @ L.T + [1.0, -2.0])
    stats = em.init_stats()
    em.accumulate(stats, x, torch.ones(20000, 1, dtype=torch.float64))
    report = em.update(stats)
    assert not bool(report["skipped_states"].any())
    assert int(report["non_finite"]) == 0
    torch.testing.assert_close(
        em.means[0, 0].detach(), torch.tensor([1.0, -2.0], dtype=torch.float64), atol=0.03, rtol=0
    )
    torch.testing.assert_close(em.covariances[0, 0].detach(), torch.tensor(L @ L.T), atol=0.03, rtol=0)


@pytest.mark.parametrize("cov", ["full", "diag"])
def test_accumulate_uses_exactly_the_scores_it_is_given_and_the_emission_keeps_no_state(cov):
    model = random_model(np.random.default_rng(3), 3, n_features=3, n_components=3, covariance_type=cov)
    em = model.emission
    gen = torch.Generator().manual_seed(0)
    x, other = torch.randn(2, 40, 3, generator=gen, dtype=torch.float64).unbind(0)
    weights = torch.softmax(torch.randn(40, 3, generator=gen, dtype=torch.float64), -1)
    attributes = set(vars(em))
    with torch.no_grad():
        scores = em.score(x)
        torch.testing.assert_close(scores.log_prob, em.log_prob(x), rtol=0, atol=0)
    assert set(vars(em)) == attributes  # scoring leaves nothing behind for accumulate
    given, computed, foreign = em.init_stats(), em.init_stats(), em.init_stats()
    em.accumulate(given, x, weights, scores)
    em.accumulate(computed, x, weights)
    em.accumulate(foreign, x, weights, em.score(other))  # responsibilities of other frames
    for key in given:
        assert torch.equal(given[key], computed[key]), key
    assert not torch.equal(foreign["occupancy"], computed["occupancy"])
    with pytest.raises(ValueError, match="scores: expected the component responsibilities of 40 frames"):
        em.accumulate(em.init_stats(), x, weights, em.score(x[:20]))
