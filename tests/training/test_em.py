"""EM: monotonicity, hmmlearn equality, recovery, degenerate data, batch invariance."""

import logging
import math
import zlib

import numpy as np
import pytest
import torch

from hmm2torch.training import NonFiniteError, e_step, fit, fit_many
from hmm2torch.training.em import EMConfig, m_step
from hmm2torch.training.data import known_hmm2, sample_padded

from conftest import random_model, sample


def _increments(res):
    lls = [res.initial_log_likelihood] + res.log_likelihoods
    return [b - a for a, b in zip(lls[:-1], lls[1:])], lls


CASES = [
    (ct, M, norm, topo, end)
    for ct in ("full", "diag", "spherical")
    for M in (1, 2)
    for norm, topo, end in (
        ("second_order", "ergodic", "free"),
        ("first_order", "ergodic", "exit"),
        ("second_order", "left_right", "final"),
    )
]


@pytest.mark.parametrize("ct,M,norm,topo,end", CASES)
def test_em_monotone_random_models(ct, M, norm, topo, end):
    seed = zlib.crc32(repr((ct, M, norm, topo, end)).encode()) % 1000  # not hash(): salted per process
    truth = random_model(3, 3, M, ct, topo, end, seed=seed)
    x, ln = sample(truth, n=16, min_len=6, max_len=18, seed=seed + 1)
    start = random_model(3, 3, M, ct, topo, end, seed=seed + 2, spread=1.0)
    # a large floor so that it is active
    res = fit(
        start,
        x,
        ln,
        init="none",
        n_iter=8,
        tol=0.0,
        normalization=norm,
        variance_floor=0.5,
        min_occupancy=0.5,
        min_component_occupancy=0.5,
        dead_components="keep",
    )
    inc, lls = _increments(res)
    assert all(math.isfinite(v) for v in lls)
    for d, ll in zip(inc, lls[1:]):
        assert d >= -1e-8 * abs(ll), (inc, lls)
    assert lls[-1] > lls[0]
    assert sum(h["floored_variances"] for h in res.history) > 0


@pytest.mark.parametrize("ct", ["diag", "full", "spherical"])
def test_em_monotone_with_default_init(ct):
    truth = known_hmm2(3, 2, 2, "left_right", seed=3, covariance_type="diag")
    x, ln = sample_padded(truth, 20, 10, 25, seed=4)
    from hmm2torch.training.build import build_emission, build_model

    m = build_model(build_emission(3, 2, 2, ct), 3, topology="left_right")
    res = m.fit(x, ln, n_iter=10, tol=0.0, dead_components="keep")
    inc, lls = _increments(res)
    assert min(inc) >= -1e-8 * abs(lls[-1])


def test_viterbi_training_monotone_path_score():
    truth = known_hmm2(3, 2, 2, "left_right", seed=5)
    x, ln = sample_padded(truth, 20, 10, 25, seed=6)
    from hmm2torch.training.build import build_emission, build_model

    m = build_model(build_emission(3, 2, 2, "diag"), 3, topology="left_right")
    res = fit(m, x, ln, algorithm="viterbi", n_iter=8, tol=0.0, dead_components="keep", transition_pseudocount=0.0)
    inc, lls = _increments(res)
    assert min(inc) >= -1e-8 * abs(lls[-1])
    # the path score is a lower bound of the likelihood
    assert lls[-1] <= float(m.log_likelihood(x, ln).detach().sum()) + 1e-6


def _first_order_model(ct, seed, D=2, N=3):
    """An ergodic first-order HMM expressed as an HMM2 (trans2[i] == trans1)."""
    m = random_model(N, D, 1, ct, "ergodic", "free", seed=seed)
    t1 = m.trans1.double()
    m.set_params(trans2=t1[None].expand(N, N, N).clone())
    return m


@pytest.mark.parametrize("ct", ["diag", "full", "spherical"])
def test_first_order_step_equals_hmmlearn(ct):
    from hmmlearn.hmm import GaussianHMM

    m = _first_order_model(ct, seed=11)
    truth = random_model(3, 2, 1, ct, "ergodic", "free", seed=12)
    x, ln = sample(truth, n=12, min_len=5, max_len=15, seed=13)
    N = 3
    h = GaussianHMM(
        N,
        covariance_type=ct,
        n_iter=1,
        init_params="",
        params="stmc",
        min_covar=0.0,
        covars_prior=0.0,
        covars_weight=0.0,
        means_weight=0.0,
        startprob_prior=1.0,
        transmat_prior=1.0,
        tol=-np.inf,
        implementation="log",
    )
    h.startprob_ = m.start_probs.double().numpy()
    h.transmat_ = m.trans1.double().numpy()
    h.means_ = m.emission.means.detach().double()[:, 0].numpy()
    cov = m.emission.covariances.detach().double()[:, 0].numpy()
    h.covars_ = cov
    X = np.concatenate([x[b, : int(ln[b])].numpy() for b in range(len(ln))])
    # same log-likelihood before the step
    assert float(m.log_likelihood(x, ln).sum()) == pytest.approx(h.score(X, ln.numpy()), rel=1e-9)
    h.fit(X, ln.numpy())
    fit(
        m,
        x,
        ln,
        init="none",
        n_iter=1,
        tol=0.0,
        normalization="first_order",
        variance_floor=0.0,
        min_variance=0.0,
        min_occupancy=0.0,
        min_component_occupancy=0.0,
    )
    np.testing.assert_allclose(m.start_probs.double().numpy(), h.startprob_, atol=1e-9)
    np.testing.assert_allclose(m.trans1.double().numpy(), h.transmat_, atol=1e-9)
    for i in range(N):  # an exact first-order model: trans2[i] == trans1 for every i
        np.testing.assert_allclose(m.trans2.double()[i].numpy(), h.transmat_, atol=1e-9)
    np.testing.assert_allclose(m.emission.means.detach().double()[:, 0].numpy(), h.means_, atol=1e-8)
    raw = np.asarray(h._covars_)
    hc = {"spherical": raw.reshape(N, -1)[:, 0], "diag": raw, "full": raw}[ct]
    np.testing.assert_allclose(m.emission.covariances.detach().double()[:, 0].numpy(), hc, atol=1e-8)


def _recovery_error(n_seq, seed):
    truth = known_hmm2(3, 2, 1, "left_right", separation=3.0, seed=seed)
    x, ln = sample_padded(truth, n_seq, 15, 30, seed=seed + 1)
    from hmm2torch.training.build import build_emission, build_model

    m = build_model(build_emission(3, 2, 1, "diag"), 3, topology="left_right")
    m.fit(x, ln, n_iter=30, tol=1e-6)
    mask = truth.trans2 > 0
    e_t = float((m.trans2.double() - truth.trans2.double())[mask].abs().max())
    e_m = float((m.emission.means.detach() - truth.emission.means.detach()).abs().max())
    return e_t, e_m


def test_parameter_recovery_improves_with_data():
    seeds = (20, 21, 22)
    small = [_recovery_error(8, s) for s in seeds]
    large = [_recovery_error(160, s) for s in seeds]
    assert sum(t for t, _ in large) < sum(t for t, _ in small)
    assert sum(m for _, m in large) < sum(m for _, m in small)
    for (_, ms), (_, ml) in zip(small, large):
        assert ml < ms
    assert max(t for t, _ in large) < 0.1 and max(m for _, m in large) < 0.2


def test_statistics_independent_of_batching_and_order():
    m = random_model(3, 2, 2, "full", "ergodic", "exit", seed=31)
    x, ln = sample(m, n=13, min_len=1, max_len=12, seed=32)
    a = e_step(m, x, ln)
    b = e_step(m, x, ln, batch_size=4)
    perm = torch.randperm(13, generator=torch.Generator().manual_seed(0))
    c = e_step(m, x[perm], ln[perm], batch_size=3)
    for s in (b, c):
        for ta, tb in zip(a.tensors(), s.tensors()):
            torch.testing.assert_close(ta, tb, rtol=1e-12, atol=1e-10)


def test_fit_many_equals_separate_fits():
    data = []
    for c in range(3):
        t = known_hmm2(3, 2, 1, "left_right", seed=40 + c)
        data.append(sample_padded(t, 10, 10, 20, seed=50 + c))
    from hmm2torch.training.build import build_emission, build_model

    mk = lambda c: build_model(build_emission(3, 2, 1, "diag", seed=c), 3)  # noqa: E731
    many = [mk(c) for c in range(3)]
    res = fit_many(many, [d[0] for d in data], [d[1] for d in data], n_iter=5, tol=0.0)
    for c in range(3):
        single = mk(c)
        r = fit(single, *data[c], n_iter=5, tol=0.0, seed=7919 * c)
        assert r.log_likelihoods == pytest.approx(res[c].log_likelihoods, rel=1e-12)
        torch.testing.assert_close(single.trans2, many[c].trans2)


def test_mixture_growth_by_splitting():
    truth = known_hmm2(2, 2, 4, "left_right", seed=60, separation=4.0)
    x, ln = sample_padded(truth, 20, 20, 40, seed=61)
    from hmm2torch.training.build import build_emission, build_model

    m = build_model(build_emission(2, 2, 1, "diag"), 2)
    res = fit(m, x, ln, mixture_schedule=[1, 2, 4], split_every=4, n_iter=14, tol=0.0)
    assert m.emission.n_components == 4
    assert [h.get("split_to") for h in res.history if "split_to" in h] == [2, 4]
    assert all(torch.isfinite(p).all() for p in m.parameters())
    assert res.log_likelihoods[-1] > res.log_likelihoods[2]


def test_dead_component_is_reseeded_and_counted():
    truth = known_hmm2(1, 2, 1, "ergodic", seed=70)
    x, ln = sample_padded(truth, 10, 20, 30, seed=71)
    from hmm2torch import GaussianMixture
    from hmm2torch.training.build import build_model

    mu = truth.emission.means.detach().double()
    em = GaussianMixture.from_params(
        torch.tensor([[0.5, 0.5]], dtype=torch.float64),
        torch.cat([mu, mu + 1e3], 1),
        torch.ones(1, 2, 2, dtype=torch.float64) * 0.5,
    )
    m = build_model(em, 1, topology="ergodic")
    res = fit(m, x, ln, init="none", n_iter=3, tol=0.0, min_component_occupancy=1.0)
    assert res.history[0]["reseeded_components"] == 1
    assert float(m.emission.means.detach().abs().max()) < 100  # moved back to the data


def test_degenerate_data_finite_with_warning(caplog):
    from hmm2torch.training.build import build_emission, build_model

    g = torch.Generator().manual_seed(0)
    x = torch.randn(6, 12, 3, generator=g, dtype=torch.float64)
    x[..., 1] = 2.5  # a constant feature
    ln = torch.tensor([12, 1, 2, 3, 12, 1])  # single-frame and short sequences
    for ct in ("full", "diag", "spherical"):
        for end in ("free", "final"):
            # 6-state left-right: sequences shorter than the chain; late states get little data
            m = build_model(build_emission(6, 3, 2, ct), 6, topology="left_right", end=end)
            caplog.clear()
            with caplog.at_level(logging.WARNING, logger="hmm2torch.training"):
                res = m.fit(x, ln, n_iter=4, tol=0.0)
            assert all(math.isfinite(v) for v in res.log_likelihoods)
            for p in m.parameters():
                assert torch.isfinite(p).all()
            assert torch.isfinite(m.emission.covariances).all()
            assert any("constant feature" in r.message for r in caplog.records)
            if end == "final":
                assert any("shorter than the model's shortest path" in r.message for r in caplog.records)
                assert (res.n_sequences, res.n_sequences_used) == (6, 2)
            else:
                assert res.n_sequences_used == 6


def test_state_without_data_keeps_parameters_and_is_logged(caplog):
    truth = known_hmm2(2, 2, 1, "ergodic", seed=80)
    x, ln = sample_padded(truth, 10, 10, 20, seed=81)
    from hmm2torch import GaussianMixture
    from hmm2torch.training.build import build_model

    mu = truth.emission.means.detach().double().clone()
    mu = torch.cat([mu, mu[:1] + 1e3], 0)  # third state far from every frame
    em = GaussianMixture.from_params(
        torch.ones(3, 1, dtype=torch.float64), mu, torch.full((3, 1, 2), 0.5, dtype=torch.float64)
    )
    m = build_model(em, 3, topology="ergodic")
    with caplog.at_level(logging.WARNING, logger="hmm2torch.training"):
        res = fit(m, x, ln, init="none", n_iter=2, tol=0.0)
    assert res.history[0]["non_updated_states"] == 1
    torch.testing.assert_close(m.emission.means.detach()[2].double(), mu[2])
    assert any("min_occupancy" in r.message for r in caplog.records)


def test_non_finite_stops_with_clear_error():
    m = random_model(2, 2, 1, "diag", seed=90)
    x, ln = sample(m, n=4, seed=91)
    st = e_step(m, x, ln)
    st.log_lik.fill_(float("nan"))
    with pytest.raises(NonFiniteError, match="non-finite"):
        m_step(m, st, EMConfig(), None, iteration=3)


@pytest.mark.parametrize(
    "kw,name",
    [
        ({"n_iter": 0}, "n_iter"),
        ({"algorithm": "foo"}, "algorithm"),
        ({"normalization": "third"}, "normalization"),
        ({"variance_floor": -1.0}, "variance_floor"),
        ({"min_occupancy": -1}, "min_occupancy"),
        ({"tol": float("nan")}, "tol"),
        ({"dead_components": "x"}, "dead_components"),
        ({"init": "x"}, "init"),
        ({"n_init": 0}, "n_init"),
        ({"mixture_schedule": [2, 1]}, "mixture_schedule"),
        ({"batch_size": 0}, "batch_size"),
    ],
)
def test_bad_arguments_raise_value_error(kw, name):
    m = random_model(2, 2, 1, "diag", seed=95)
    x, ln = sample(m, n=3, seed=96)
    with pytest.raises(ValueError, match=name):
        m.fit(x, ln, **kw)


def test_restarts_keep_best(caplog):
    truth = known_hmm2(3, 2, 1, "ergodic", seed=100)
    x, ln = sample_padded(truth, 10, 10, 20, seed=101)
    from hmm2torch.training.build import build_emission, build_model

    m = build_model(build_emission(3, 2, 1, "diag"), 3, topology="ergodic")
    with caplog.at_level(logging.INFO, logger="hmm2torch.training"):
        res = fit(m, x, ln, n_init=3, init_iter=2, n_iter=1, tol=0.0)
    lls = [float(r.message.rsplit(" ", 1)[1]) for r in caplog.records if r.message.startswith("init restart")]
    assert len(lls) == 3
    assert res.initial_log_likelihood == pytest.approx(max(lls), abs=1e-3)
    assert max(lls) - min(lls) > 0 or len(set(lls)) == 1
