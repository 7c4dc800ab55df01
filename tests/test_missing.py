"""Missing readings (NaN) marginalised exactly: densities against the closed form and numerical
integration, inference against brute-force enumeration in ragged batches, one EM step against the
explicit expectation, bit-identical fully observed results, the gradient path, the policy."""

from __future__ import annotations

import copy
import itertools

import numpy as np
import pytest
import torch

from hmm2torch.emissions import missing as missing_readings
from oracles import random_mixture, random_model

NAN = float("nan")


def _dense_cov(mixture) -> np.ndarray:
    """(N, M, D, D) covariances of any type, float64."""
    cov = mixture.covariances.detach().double().numpy()
    N, M, D = mixture.n_states, mixture.n_components, mixture.n_features
    if mixture.covariance_type == "diag":
        return np.einsum("nmd,de->nmde", cov, np.eye(D))
    if mixture.covariance_type == "spherical":
        return cov[..., None, None] * np.eye(D)
    return cov.reshape(N, M, D, D)


def _closed_form(mixture, x: np.ndarray) -> np.ndarray:
    """log sum_m c_nm N(x_o; mu_o, Sigma_oo) per frame and state, numpy float64, frame by frame."""
    w = mixture.weights.detach().double().numpy()
    mu = mixture.means.detach().double().numpy()
    cov = _dense_cov(mixture)
    N, M = w.shape
    out = np.zeros((x.shape[0], N))
    for f, xf in enumerate(x):
        o = np.flatnonzero(~np.isnan(xf))
        for n in range(N):
            terms = []
            for m in range(M):
                if o.size == 0:
                    terms.append(np.log(w[n, m]))
                    continue
                s = cov[n, m][np.ix_(o, o)]
                d = xf[o] - mu[n, m, o]
                _, logdet = np.linalg.slogdet(s)
                quad = d @ np.linalg.solve(s, d)
                terms.append(np.log(w[n, m]) - 0.5 * (o.size * np.log(2 * np.pi) + logdet + quad))
            out[f, n] = np.logaddexp.reduce(terms)
    return out


def _frames_with_gaps(rng: np.random.Generator, F: int, D: int) -> np.ndarray:
    x = rng.normal(0, 1.5, (F, D))
    x[rng.random((F, D)) < 0.35] = np.nan
    x[0] = np.nan  # nothing observed
    x[1] = rng.normal(0, 1.5, D)  # everything observed
    return x


@pytest.mark.parametrize("covariance_type", ["full", "diag", "spherical"])
@pytest.mark.parametrize("n_components", [1, 3])
def test_marginal_density_equals_closed_form(covariance_type, n_components):
    rng = np.random.default_rng(1)
    mixture = random_mixture(rng, 3, n_components, 4, covariance_type)
    x = _frames_with_gaps(rng, 40, 4)
    with torch.no_grad():
        scores = mixture.score_missing(torch.from_numpy(x))
    np.testing.assert_allclose(scores.log_prob.numpy(), _closed_form(mixture, x), rtol=1e-11, atol=1e-11)
    assert torch.equal(scores.log_prob[0], torch.zeros(3, dtype=torch.float64))  # nothing observed
    assert torch.equal(scores.observed, ~torch.isnan(torch.from_numpy(x)))
    # leading dimensions are kept
    batched = mixture.score_missing(torch.from_numpy(x).reshape(4, 10, 4)).log_prob.detach()
    assert torch.allclose(batched.reshape(40, 3), scores.log_prob, rtol=0, atol=1e-12)


def _gauss(points: np.ndarray, mu: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Density of N(mu, cov) at points (..., D)."""
    d = points - mu
    inv = np.linalg.inv(cov)
    quad = np.einsum("...i,ij,...j->...", d, inv, d)
    return np.exp(-0.5 * quad) / np.sqrt(np.linalg.det(2 * np.pi * cov))


@pytest.mark.parametrize("covariance_type", ["full", "diag"])
def test_marginal_density_equals_numerical_integration(covariance_type):
    """Integrating the full density over the missing dimensions on a grid (one and two missing
    dimensions of three) gives the marginal density."""
    rng = np.random.default_rng(2)
    mixture = random_mixture(rng, 2, 2, 3, covariance_type)
    w = mixture.weights.detach().double().numpy()
    mu = mixture.means.detach().double().numpy()
    cov = _dense_cov(mixture)
    x = np.array([[0.3, np.nan, -0.7], [np.nan, np.nan, 1.1]])
    got = np.exp(mixture.score_missing(torch.from_numpy(x)).log_prob.detach().numpy())
    g = np.linspace(-14, 14, 1401)
    for f in range(2):
        m = np.flatnonzero(np.isnan(x[f]))
        mesh = np.stack(np.meshgrid(*[g] * m.size, indexing="ij"), -1)  # (G, .., G, |m|)
        pts = np.broadcast_to(np.nan_to_num(x[f]), mesh.shape[:-1] + (3,)).copy()
        pts[..., m] = mesh
        for n in range(2):
            dens = sum(w[n, k] * _gauss(pts, mu[n, k], cov[n, k]) for k in range(2))
            integral = dens
            for _ in range(m.size):
                integral = np.trapezoid(integral, g, axis=0)
            np.testing.assert_allclose(got[f, n], integral, rtol=1e-9)


def _obs_matrix(model, x: torch.Tensor) -> torch.Tensor:
    return torch.from_numpy(_closed_form(model.emission, x.numpy()))


@torch.no_grad()
def _enumerate(model, obs: torch.Tensor) -> dict:
    """Brute force over every state path of one sequence given its log-densities obs (T, N)."""
    T, N = obs.shape
    p = model.log_params()
    ls, l1 = p.log_start.double(), p.log_trans1.double()
    l2 = model.structure.dense_triples(p.log_trans2.double())
    e1, e2 = p.log_end1.double(), p.log_end2.double()
    paths, scores = list(itertools.product(range(N), repeat=T)), []
    for path in paths:
        s = ls[path[0]] + obs[0, path[0]]
        if T >= 2:
            s = s + l1[path[0], path[1]] + obs[1, path[1]]
        for t in range(2, T):
            s = s + l2[path[t - 2], path[t - 1], path[t]] + obs[t, path[t]]
        s = s + (e1[path[0]] if T == 1 else e2[path[-2], path[-1]])
        scores.append(float(s))
    scores = np.array(scores)
    ll = np.logaddexp.reduce(scores)
    gamma = np.zeros((T, N))
    for path, wi in zip(paths, np.exp(scores - ll)):
        for t in range(T):
            gamma[t, path[t]] += wi
    return dict(log_lik=ll, gamma=gamma, best=list(paths[int(np.argmax(scores))]))


@pytest.mark.parametrize("covariance_type", ["full", "diag"])
def test_ragged_batch_with_missing_frames_matches_brute_force(covariance_type):
    rng = np.random.default_rng(3)
    model = random_model(rng, 3, n_features=3, n_components=2, covariance_type=covariance_type, end="exit")
    lengths = torch.tensor([5, 3, 4])
    x = torch.from_numpy(rng.normal(0, 1.5, (3, 5, 3)))
    x[0, 1, 0] = x[0, 3] = NAN  # one reading, a whole frame
    x[1, 0, 1:] = NAN
    x[2, 2, 2] = x[2, 3, 0] = NAN
    x[1, 3:] = NAN  # padding is never read
    ll = model.log_likelihood(x, lengths, missing="marginalise")
    post = model.posteriors(x, lengths, missing="marginalise")
    vit = model.viterbi(x, lengths, missing="marginalise")
    counts = model.expected_counts(x, lengths, missing="marginalise")
    for b, n in enumerate(lengths.tolist()):
        ref = _enumerate(model, _obs_matrix(model, x[b, :n]))
        assert abs(float(ll[b].detach()) - ref["log_lik"]) < 1e-9
        assert abs(float(counts.log_lik[b]) - ref["log_lik"]) < 1e-9
        np.testing.assert_allclose(post.state_posteriors[b, :n].numpy(), ref["gamma"], atol=1e-9)
        assert vit.states[b, :n].tolist() == ref["best"]
        single = model.log_likelihood(x[b : b + 1, :n], missing="marginalise")
        assert abs(float(single[0].detach()) - float(ll[b].detach())) < 1e-10


def _fully_observed_case(covariance_type):
    rng = np.random.default_rng(4)
    model = random_model(rng, 3, n_features=2, n_components=2, covariance_type=covariance_type)
    x = torch.from_numpy(rng.normal(0, 1.5, (3, 6, 2)))
    x[2, 4:] = NAN  # NaN only in the padding
    return model, x, torch.tensor([6, 5, 4])


def _assert_same(a, b):
    if isinstance(a, torch.Tensor):
        assert torch.equal(a, b)
    elif isinstance(a, tuple):
        for u, v in zip(a, b):
            _assert_same(u, v)
    else:
        assert a == b


@pytest.mark.parametrize("covariance_type", ["full", "diag", "spherical"])
def test_fully_observed_input_is_bit_identical(covariance_type):
    model, x, lengths = _fully_observed_case(covariance_type)
    with torch.no_grad():
        _assert_same(model.log_likelihood(x, lengths), model.log_likelihood(x, lengths, missing="marginalise"))
    _assert_same(model.posteriors(x, lengths), model.posteriors(x, lengths, missing="marginalise"))
    _assert_same(model.viterbi(x, lengths), model.viterbi(x, lengths, missing="marginalise"))
    _assert_same(model.expected_counts(x, lengths), model.expected_counts(x, lengths, missing="marginalise"))
    with_grad = model.log_likelihood(x, lengths)
    assert torch.equal(with_grad, model.log_likelihood(x, lengths, missing="marginalise"))
    a, b = copy.deepcopy(model), copy.deepcopy(model)
    ra = a.fit(x, lengths, n_iter=3, seed=1)
    rb = b.fit(x, lengths, n_iter=3, seed=1, missing="marginalise")
    assert ra.log_likelihoods == rb.log_likelihoods
    for (name, pa), pb in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.equal(pa, pb), name


def test_nan_refused_by_default_and_inf_always():
    model, x, lengths = _fully_observed_case("diag")
    x = x.clone()
    x[1, 2, 1] = NAN
    with pytest.raises(ValueError, match="x: contains NaN"):
        model.log_likelihood(x, lengths)
    with pytest.raises(ValueError, match="x: contains NaN"):
        model.fit(x, lengths, n_iter=1)
    x[0, 3, 0] = float("-inf")
    for call in (
        lambda: model.log_likelihood(x, lengths, missing="marginalise"),
        lambda: model.viterbi(x, lengths, missing="marginalise"),
        lambda: model.fit(x, lengths, n_iter=1, missing="marginalise"),
    ):
        with pytest.raises(ValueError, match=r"x: contains -inf in sequence 0 at frame 3, feature 0"):
            call()
    with pytest.raises(ValueError, match="missing: expected one of"):
        model.log_likelihood(x, lengths, missing="impute")
    with pytest.raises(ValueError, match="missing: expected one of"):
        model.fit(x, lengths, missing="drop")


def test_views_and_composites_marginalise_through_their_members():
    from hmm2torch.emissions import IndexedEmission
    from hmm2torch.recognition.network import ConcatEmission

    rng = np.random.default_rng(11)
    first, second = random_mixture(rng, 3, 2, 3, "full"), random_mixture(rng, 2, 1, 3, "diag")
    x = torch.from_numpy(_frames_with_gaps(rng, 12, 3))
    with torch.no_grad():
        view = IndexedEmission(first, torch.tensor([2, 0]))
        assert torch.equal(view.score_missing(x).log_prob, first.score_missing(x).log_prob[:, [2, 0]])
        concat = ConcatEmission([first, second], torch.tensor([4, 0, 3, 1]))
        both = torch.cat([first.score_missing(x).log_prob, second.score_missing(x).log_prob], -1)
        assert torch.equal(concat.score_missing(x).log_prob, both[:, [4, 0, 3, 1]])


@pytest.mark.parametrize("covariance_type", ["full", "diag", "spherical"])
def test_gradient_with_missing_equals_autograd_through_the_recursion(covariance_type):
    rng = np.random.default_rng(5)
    model = random_model(rng, 3, n_features=3, n_components=2, covariance_type=covariance_type, end="exit")
    x = torch.from_numpy(rng.normal(0, 1.5, (3, 7, 3)))
    x[0, 2, 1] = x[1, 0] = x[2, 5, :2] = NAN
    lengths = torch.tensor([7, 6, 4])
    weights = torch.tensor([1.0, -0.5, 2.0], dtype=torch.float64)
    grads = []
    for backend in ("auto", "torch"):
        model.zero_grad()
        (model.log_likelihood(x, lengths, backend=backend, missing="marginalise") * weights).sum().backward()
        grads.append({n: p.grad.clone() for n, p in model.named_parameters()})
    for name in grads[0]:
        assert torch.allclose(grads[0][name], grads[1][name], rtol=1e-8, atol=1e-10), name
    assert all(bool(torch.isfinite(g).all()) for g in grads[0].values())


def _one_em_step(covariance_type: str, n_components: int):
    rng = np.random.default_rng(6)
    model = random_model(rng, 2, n_features=2, n_components=n_components, covariance_type=covariance_type)
    x = torch.from_numpy(rng.normal(0, 1.5, (2, 4, 2)))
    x[0, 1, 1] = x[0, 3, 0] = x[1, 2, 0] = NAN
    x[1, 0] = NAN  # nothing observed
    lengths = torch.tensor([4, 3])
    before = copy.deepcopy(model)
    model.fit(
        x,
        lengths,
        n_iter=1,
        init="none",
        variance_floor=0.0,
        min_variance=0.0,
        min_occupancy=0.0,
        min_component_occupancy=0.0,
        missing="marginalise",
    )
    return before, model, x, lengths


@pytest.mark.parametrize(("covariance_type", "n_components"), [("full", 1), ("full", 2), ("diag", 2), ("spherical", 1)])
def test_em_step_with_missing_equals_explicit_expectation(covariance_type, n_components):
    """One EM step: state posteriors by path enumeration, component posteriors and the
    conditional moments of the missing reading by numerical integration of the joint density."""
    before, after, x, lengths = _one_em_step(covariance_type, n_components)
    em = before.emission
    w = em.weights.detach().double().numpy()
    mu = em.means.detach().double().numpy()
    cov = _dense_cov(em)
    N, M, D = em.n_states, em.n_components, em.n_features
    g = np.linspace(-16, 16, 3201)
    occ = np.zeros((N, M))
    s1 = np.zeros((N, M, D))
    s2 = np.zeros((N, M, D, D))
    for b, n_frames in enumerate(lengths.tolist()):
        xb = x[b, :n_frames].numpy()
        gamma = _enumerate(before, _obs_matrix(before, x[b, :n_frames]))["gamma"]
        for t, xf in enumerate(xb):
            miss = np.flatnonzero(np.isnan(xf))
            # component posteriors within each state from the masses, and the completed moments
            masses = np.zeros((N, M))
            moments1 = np.zeros((N, M, D))
            moments2 = np.zeros((N, M, D, D))
            for n, m in itertools.product(range(N), range(M)):
                if miss.size == 0:
                    masses[n, m] = w[n, m] * _gauss(xf, mu[n, m], cov[n, m])
                    moments1[n, m], moments2[n, m] = xf, np.outer(xf, xf)
                elif miss.size == D:
                    masses[n, m] = w[n, m]
                    moments1[n, m] = mu[n, m]
                    moments2[n, m] = cov[n, m] + np.outer(mu[n, m], mu[n, m])
                else:
                    pts = np.repeat(np.nan_to_num(xf)[None], g.size, 0)
                    pts[:, miss[0]] = g
                    dens = w[n, m] * _gauss(pts, mu[n, m], cov[n, m])
                    masses[n, m] = np.trapezoid(dens, g)
                    moments1[n, m] = np.trapezoid(dens[:, None] * pts, g, axis=0) / masses[n, m]
                    moments2[n, m] = (
                        np.trapezoid(dens[:, None, None] * pts[:, :, None] * pts[:, None, :], g, axis=0) / masses[n, m]
                    )
            r = gamma[t][:, None] * masses / masses.sum(1, keepdims=True)
            occ += r
            s1 += r[..., None] * moments1
            s2 += r[..., None, None] * moments2
    means = s1 / occ[..., None]
    covs = s2 / occ[..., None, None] - means[..., :, None] * means[..., None, :]
    weights = occ / occ.sum(1, keepdims=True)
    got = after.emission
    np.testing.assert_allclose(got.weights.detach().numpy(), weights, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(got.means.detach().numpy(), means, rtol=1e-8, atol=1e-9)
    got_cov = got.covariances.detach().numpy()
    if covariance_type == "full":
        np.testing.assert_allclose(got_cov, covs, rtol=1e-8, atol=1e-9)
    elif covariance_type == "diag":
        np.testing.assert_allclose(got_cov, np.diagonal(covs, axis1=-2, axis2=-1), rtol=1e-8, atol=1e-9)
    else:
        np.testing.assert_allclose(got_cov, np.diagonal(covs, axis1=-2, axis2=-1).mean(-1), rtol=1e-8, atol=1e-9)


def test_em_with_missing_improves_the_marginal_likelihood_and_ragged_batches_agree():
    """EM on data with gaps climbs the observed-data likelihood (monotone), and training in
    batches of ragged sequences gives the statistics of one batch."""
    rng = np.random.default_rng(7)
    truth = random_model(rng, 3, n_features=3, covariance_type="full")
    x, _ = truth.sample(4, 20, generator=torch.Generator().manual_seed(0))
    x = x.clone()
    x[torch.rand(x.shape, generator=torch.Generator().manual_seed(1)) < 0.2] = NAN
    lengths = torch.tensor([20, 15, 9, 17])
    a = random_model(np.random.default_rng(8), 3, n_features=3, covariance_type="full")
    b = copy.deepcopy(a)
    res = a.fit(x, lengths, n_iter=4, init="kmeans", tol=0.0, missing="marginalise")
    lls = [res.initial_log_likelihood, *res.log_likelihoods]
    assert all(later >= earlier - 1e-8 for earlier, later in zip(lls, lls[1:]))
    res_b = b.fit(x, lengths, n_iter=4, init="kmeans", tol=0.0, missing="marginalise", batch_size=2)
    np.testing.assert_allclose(res_b.log_likelihoods, res.log_likelihoods, rtol=1e-10)
    total = float(a.log_likelihood(x, lengths, missing="marginalise").detach().sum())
    assert abs(total - res.log_likelihoods[-1]) < 1e-8 * abs(total)


def test_observed_mean_var_and_fill_missing():
    x = torch.tensor([[[1.0, NAN], [3.0, 2.0], [NAN, 4.0]]], dtype=torch.float64)
    mean, var = missing_readings.observed_mean_var(x, torch.tensor([3]))
    assert torch.allclose(mean, torch.tensor([2.0, 3.0], dtype=torch.float64))
    assert torch.allclose(var, torch.tensor([1.0, 1.0], dtype=torch.float64))
    with pytest.raises(ValueError, match="feature 1 has no reading"):
        missing_readings.observed_mean_var(x, torch.tensor([1]))
    filled = missing_readings.fill_missing(x[0], torch.tensor([0, 0, 1]))
    assert torch.equal(filled, torch.tensor([[1.0, 2.0], [3.0, 2.0], [2.0, 4.0]], dtype=torch.float64))


def test_lightning_em_with_missing_equals_fit():
    from hmm2torch.training.lightning import fit_em

    rng = np.random.default_rng(9)
    truth = random_model(rng, 3, n_features=3, covariance_type="diag", topology="left_right", end="exit")
    x, _ = truth.sample(4, 15, generator=torch.Generator().manual_seed(0))
    x = x.clone()
    x[torch.rand(x.shape, generator=torch.Generator().manual_seed(1)) < 0.2] = NAN
    lengths = torch.tensor([15, 12, 10, 14])
    a = random_model(
        np.random.default_rng(10), 3, n_features=3, covariance_type="diag", topology="left_right", end="exit"
    )
    b = copy.deepcopy(a)
    _, res = fit_em(
        [a], [x], [lengths], max_epochs=3, em={"missing": "marginalise", "tol": 0.0}, progress_bar=False, logger=False
    )
    ref = b.fit(x, lengths, n_iter=3, tol=0.0, missing="marginalise")
    np.testing.assert_allclose(res[0].log_likelihoods, ref.log_likelihoods, rtol=1e-12)
    for (name, pa), pb in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.allclose(pa, pb, rtol=1e-12, atol=1e-12), name


def test_gradient_training_with_missing_climbs_the_marginal_likelihood():
    from hmm2torch.training.gradient import fit_gradient

    rng = np.random.default_rng(12)
    model = random_model(rng, 2, n_features=2, covariance_type="full")
    x = torch.from_numpy(rng.normal(0, 1.5, (3, 8, 2)))
    x[0, 2, 0] = x[1, 5] = x[2, 0, 1] = NAN
    lengths = torch.tensor([8, 7, 6])
    with pytest.raises(ValueError, match="x: contains NaN"):
        fit_gradient([model], x, lengths, n_steps=1)
    before = float(model.log_likelihood(x, lengths, missing="marginalise").detach().sum())
    history = fit_gradient([model], x, lengths, n_steps=5, lr=0.02, missing="marginalise")
    after = float(model.log_likelihood(x, lengths, missing="marginalise").detach().sum())
    assert abs(history[0] - before / 21) < 1e-9  # the first step's objective: the marginal log-likelihood per frame
    assert after > before


def test_full_covariance_marginals_and_statistics_for_every_count_of_missing_readings():
    """Eight correlated dimensions (condition numbers near 1e4), frames with 0 to 8 readings
    missing: the marginal densities equal the closed form, and the expected statistics the
    conditional moments written with the covariance (x_m = mu_m + Sigma_mo Sigma_oo^-1 r_o, the
    conditional covariance Sigma_mm - Sigma_mo Sigma_oo^-1 Sigma_om), frame by frame."""
    rng = np.random.default_rng(7)
    N, M, D = 2, 2, 8
    base = random_mixture(rng, N, M, D, "full")
    A = rng.normal(0, 1.0, (N, M, D, D))
    cov = A @ np.swapaxes(A, -1, -2) + 1e-3 * np.eye(D)
    mixture = type(base).from_params(
        base.weights.detach().numpy(), base.means.detach().numpy(), cov, dtype=torch.float64
    )
    assert np.linalg.cond(cov.reshape(-1, D, D)).max() > 1e3
    x = rng.normal(0, 1.5, (3 * (D + 1), D))
    for f in range(x.shape[0]):
        x[f, rng.permutation(D)[: f % (D + 1)]] = np.nan
    xt = torch.from_numpy(x)
    with torch.no_grad():
        scores = mixture.score_missing(xt)
    np.testing.assert_allclose(scores.log_prob.numpy(), _closed_form(mixture, x), rtol=1e-10, atol=1e-10)
    weights = torch.from_numpy(rng.random((x.shape[0], N)))
    stats = mixture.init_stats()
    with torch.no_grad():
        missing_readings.accumulate(mixture, stats, xt, ~torch.isnan(xt), weights)
    w, mu = mixture.weights.detach().numpy(), mixture.means.detach().numpy()
    occ, s1, s2 = np.zeros((N, M)), np.zeros((N, M, D)), np.zeros((N, M, D, D))
    for f, xf in enumerate(x):
        o, m = np.flatnonzero(~np.isnan(xf)), np.flatnonzero(np.isnan(xf))
        for n in range(N):
            mass = np.array([np.exp(_closed_form_component(w, mu, cov, n, k, xf, o)) for k in range(M)])
            for k in range(M):
                r = weights[f, n].item() * mass[k] / mass.sum()
                c, filled, extra = cov[n, k], xf.copy(), np.zeros((D, D))
                gain = c[np.ix_(m, o)] @ np.linalg.inv(c[np.ix_(o, o)]) if o.size else np.zeros((m.size, 0))
                filled[m] = mu[n, k, m] + gain @ (xf[o] - mu[n, k, o])
                extra[np.ix_(m, m)] = c[np.ix_(m, m)] - gain @ c[np.ix_(o, m)]
                occ[n, k] += r
                s1[n, k] += r * filled
                s2[n, k] += r * (np.outer(filled, filled) + extra)
    np.testing.assert_allclose(stats["occupancy"].numpy(), occ, rtol=1e-10)
    np.testing.assert_allclose(stats["sum_x"].numpy(), s1, rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(stats["sum_xx"].numpy(), s2, rtol=1e-8, atol=1e-8)


def _closed_form_component(w, mu, cov, n, k, xf, o) -> float:
    """log c_nk N(x_o; mu_o, Sigma_oo) of one frame, numpy float64."""
    if o.size == 0:
        return float(np.log(w[n, k]))
    s, d = cov[n, k][np.ix_(o, o)], xf[o] - mu[n, k, o]
    _, logdet = np.linalg.slogdet(s)
    return float(np.log(w[n, k]) - 0.5 * (o.size * np.log(2 * np.pi) + logdet + d @ np.linalg.solve(s, d)))
