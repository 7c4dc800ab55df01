"""The Student-t mixture emission: densities against scipy / torch, EM monotone, recovery of
the parameters with spikes where the Gaussian mixture is dragged, checkpoints, the factory."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from hmm2torch.checkpoint import emission_spec, model_from_spec, model_spec
from hmm2torch.emissions import GaussianMixture, StudentTMixture
from hmm2torch.emissions.robust import DOF_RANGE, build_student_t, solve_dof
from hmm2torch.training.build import build_model


@pytest.fixture(autouse=True)
def _float64_by_default():
    """These tests build their tensors in float64; the default dtype is restored after each."""
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(previous)


def _random_t(covariance_type: str, N: int = 2, M: int = 2, D: int = 3, seed: int = 0) -> StudentTMixture:
    g = torch.Generator().manual_seed(seed)
    w = torch.rand(N, M, generator=g) + 0.2
    mu = torch.randn(N, M, D, generator=g)
    if covariance_type == "full":
        A = torch.randn(N, M, D, D, generator=g)
        cov = A @ A.transpose(-1, -2) + 0.5 * torch.eye(D)
    elif covariance_type == "diag":
        cov = torch.rand(N, M, D, generator=g) + 0.3
    else:
        cov = torch.rand(N, M, generator=g) + 0.3
    dof = torch.rand(N, M, generator=g) * 8 + 1.5
    return StudentTMixture.from_params(w / w.sum(-1, keepdim=True), mu, cov, dof, covariance_type=covariance_type)


def _dense_scale(em: StudentTMixture) -> torch.Tensor:
    cov = em.covariances.detach()
    D = em.n_features
    if em.covariance_type == "full":
        return cov
    if em.covariance_type == "diag":
        return torch.diag_embed(cov)
    return cov[..., None, None] * torch.eye(D)


@pytest.mark.parametrize("covariance_type", ["full", "diag", "spherical"])
def test_log_prob_equals_scipy_multivariate_t(covariance_type):
    stats = pytest.importorskip("scipy.stats")
    em = _random_t(covariance_type)
    x = torch.randn(17, 3, generator=torch.Generator().manual_seed(5)) * 2
    got = em.log_prob(x).detach().numpy()
    w, mu, S, nu = em.weights.detach(), em.means.detach(), _dense_scale(em), em.dof.detach()
    want = np.zeros((17, em.n_states))
    for n in range(em.n_states):
        comps = [
            math.log(float(w[n, m]))
            + stats.multivariate_t(loc=mu[n, m].numpy(), shape=S[n, m].numpy(), df=float(nu[n, m])).logpdf(x.numpy())
            for m in range(em.n_components)
        ]
        want[:, n] = np.logaddexp.reduce(np.stack(comps), axis=0)
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10)


def test_log_prob_one_dimension_equals_torch_student_t():
    em = StudentTMixture.from_params(
        torch.ones(3, 1),
        torch.tensor([[[0.5]], [[-1.0]], [[2.0]]]),
        torch.tensor([[0.7], [2.0], [0.1]]),
        torch.tensor([[1.0], [3.5], [30.0]]),
    )
    x = torch.linspace(-6, 6, 25)[:, None]
    want = torch.stack(
        [
            torch.distributions.StudentT(
                float(em.dof[n, 0].detach()),
                float(em.means[n, 0, 0].detach()),
                math.sqrt(float(em.covariances[n, 0].detach())),
            ).log_prob(x[:, 0])
            for n in range(3)
        ],
        -1,
    )
    with torch.no_grad():
        got = em.log_prob(x)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)


def test_large_dof_approaches_the_gaussian():
    """The gap to the Gaussian of the same scale shrinks like 1 / nu."""
    em = _random_t("diag")
    gm = GaussianMixture.from_params(em.weights.detach(), em.means.detach(), em.covariances.detach(), "diag")
    x = torch.randn(50, 3, generator=torch.Generator().manual_seed(1))
    gaps = []
    for nu in (100.0, DOF_RANGE[1]):
        em.set_params(dof=torch.full((2, 2), nu))
        gaps.append(float((em.log_prob(x) - gm.log_prob(x)).detach().abs().max()))
    assert 0 < gaps[1] < gaps[0] / 8


def _weighted_objective(em, x: torch.Tensor, gamma: torch.Tensor) -> float:
    return float((gamma * em.log_prob(x)).sum())


@pytest.mark.parametrize("covariance_type", ["full", "diag", "spherical"])
@pytest.mark.parametrize("learn_dof", [True, False])
def test_em_is_monotone_and_keeps_fixed_dof(covariance_type, learn_dof):
    """Emission EM with fixed state posteriors maximises sum_f sum_n gamma_fn log b_n(x_f):
    it never decreases; a fixed dof stays bit-identical."""
    g = torch.Generator().manual_seed(3)
    x = torch.cat([torch.randn(300, 3, generator=g), torch.randn(60, 3, generator=g) * 6 + 2])
    gamma = torch.softmax(torch.randn(360, 2, generator=g), -1)
    em = _random_t(covariance_type, seed=4)
    em.learn_dof = learn_dof
    dof0 = em.log_dof.detach().clone()
    objective = [_weighted_objective(em, x, gamma)]
    for _ in range(8):
        stats = em.init_stats()
        em.accumulate(stats, x[:200], gamma[:200])
        em.accumulate(stats, x[200:], gamma[200:])  # batches add up
        rep = em.update(stats, variance_floor=None)
        assert int(rep["non_finite"]) == 0
        objective.append(_weighted_objective(em, x, gamma))
    assert all(b >= a - 1e-9 * abs(a) for a, b in zip(objective, objective[1:])), objective
    assert objective[-1] > objective[0]
    if learn_dof:
        assert not torch.equal(em.log_dof.detach(), dof0)
    else:
        assert torch.equal(em.log_dof.detach(), dof0)


def test_hmm_fit_log_likelihood_is_monotone():
    g = torch.Generator().manual_seed(0)
    T, B = 40, 12
    x = torch.cat([torch.randn(B, T // 2, 2, generator=g) - 2, torch.randn(B, T // 2, 2, generator=g) + 2], 1)
    spikes = torch.rand(B, T, generator=g) < 0.03
    x = torch.where(spikes[..., None], x + 25, x)
    model = build_model(build_student_t(3, 2, n_components=2, seed=1), 3, topology="left_right", end="exit")
    res = model.fit(x, torch.full((B,), T), n_iter=10, tol=0.0, transition_pseudocount=0.0, variance_floor=1e-3)
    ll = res.log_likelihoods
    assert all(b >= a - 1e-8 * abs(a) for a, b in zip(ll, ll[1:])), ll


def test_dof_estimate_recovers_the_degrees_of_freedom():
    """EM on data drawn from a known t: started at the truth the dof stays there; started below
    or above it moves most of the way to it."""
    for nu_true in (3.0,):
        truth = StudentTMixture.from_params(torch.ones(1, 1), torch.zeros(1, 1, 2), torch.ones(1, 1, 2), nu_true)
        x = truth.sample(torch.zeros(8000, dtype=torch.long), generator=torch.Generator().manual_seed(7))
        for start in (nu_true, 1.0, 40.0):
            em = StudentTMixture.from_params(torch.ones(1, 1), torch.zeros(1, 1, 2), torch.ones(1, 1, 2), start)
            for _ in range(20):
                stats = em.init_stats()
                em.accumulate(stats, x, torch.ones(x.shape[0], 1))
                em.update(stats)
            err = abs(float(em.dof.detach()) - nu_true)
            assert err < 0.1 * nu_true if start == nu_true else err < 0.35 * abs(start - nu_true)


def test_solve_dof_at_the_bounds():
    start = torch.ones(3)
    nu = solve_dof(torch.tensor([-1.0, -1.0 - 1e-9, -50.0]), start)
    assert float(nu[0]) == pytest.approx(DOF_RANGE[1], rel=1e-6)
    assert float(nu[2]) == pytest.approx(DOF_RANGE[0], rel=1e-6)


def _fit_emission(em, x: torch.Tensor, n_iter: int = 30) -> None:
    em.initialize(x, torch.zeros(x.shape[0], dtype=torch.long))
    for _ in range(n_iter):
        stats = em.init_stats()
        em.accumulate(stats, x, torch.ones(x.shape[0], 1))
        em.update(stats, variance_floor=1e-6)


def test_recovers_parameters_with_spikes_where_the_gaussian_does_not():
    """2 % of the frames spike by +30 in one dimension: the t's location and scale stay at the
    clean truth (the scale of a t with learned dof near the clean variance), the Gaussian's mean
    moves and its variance grows tenfold."""
    g = torch.Generator().manual_seed(11)
    mu, sd = torch.tensor([1.0, -2.0, 0.5]), torch.tensor([0.5, 1.0, 2.0])
    x = mu + sd * torch.randn(5000, 3, generator=g)
    spikes = torch.rand(5000, generator=g) < 0.02
    x[:, 0] = torch.where(spikes, x[:, 0] + 30.0, x[:, 0])
    gm = GaussianMixture(1, 1, 3, "diag", dtype=torch.float64)
    _fit_emission(gm, x)
    st = StudentTMixture(1, 1, 3, "diag")
    _fit_emission(st, x)
    gm_var, st_scale = gm.covariances.detach()[0, 0], st.covariances.detach()[0, 0]
    assert float(gm.means[0, 0, 0] - mu[0]) > 0.4  # dragged by the spikes
    assert float(gm_var[0] / sd[0] ** 2) > 10
    torch.testing.assert_close(st.means.detach()[0, 0], mu, atol=0.06, rtol=0)
    assert float(st_scale[0] / sd[0] ** 2) < 1.3
    # the spikes get little latent weight: their log-density is far below the clean frames'
    lp = st.log_prob(x)[:, 0]
    assert float(lp[spikes].max()) < float(lp[~spikes].median()) - 5


def test_checkpoint_round_trip_and_factory():
    em = _random_t("full")
    em.learn_dof = False
    model = build_model(em, 2, topology="ergodic", end="free")
    spec = model_spec(model)
    assert spec["emission"]["kind"] == "student_t_mixture"
    back = model_from_spec(spec)
    assert isinstance(back.emission, StudentTMixture) and back.emission.learn_dof is False
    x = torch.randn(4, 9, 3, generator=torch.Generator().manual_seed(2))
    torch.testing.assert_close(back.log_likelihood(x), model.log_likelihood(x), rtol=0, atol=0)
    built = build_student_t(4, 2, n_components=3, covariance_type="spherical", dof=7.0, learn_dof=False, seed=3)
    assert emission_spec(built) == {
        "kind": "student_t_mixture",
        "n_states": 4,
        "n_components": 3,
        "n_features": 2,
        "covariance_type": "spherical",
        "dtype": "float64",
        "learn_dof": False,
    }
    torch.testing.assert_close(built.dof, torch.full((4, 3), 7.0))


@pytest.mark.parametrize(
    "kwargs, key",
    [
        ({"dof": 0.1}, "dof"),
        ({"dof": "x"}, "dof"),
        ({"learn_dof": 1}, "learn_dof"),
        ({"covariance_type": "x"}, "covariance_type"),
    ],
)
def test_bad_arguments_name_themselves(kwargs, key):
    with pytest.raises(ValueError, match=key):
        StudentTMixture(2, 1, 2, **kwargs)


def test_gradient_reaches_every_parameter():
    em = _random_t("full")
    x = torch.randn(10, 3, generator=torch.Generator().manual_seed(0))
    em.log_prob(x).sum().backward()
    for name, p in em.named_parameters():
        assert p.grad is not None and bool(torch.isfinite(p.grad).all()) and float(p.grad.abs().sum()) > 0, name
