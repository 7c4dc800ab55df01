"""fit_many over several models (the E-step's densities of all models in one kernel call per
batch, ``gaussian.score_many``; the M-step as ``m_update_many`` / ``gaussian.update_many``, the
mixtures of one shape stacked along the state axis) gives exactly what fitting each model on
its own gives: parameters, log-likelihoods and safeguard reports, with floors, reseeding and
skipped states active."""

import copy

import numpy as np
import pytest
import torch

from hmm2torch import density_kernels
from hmm2torch.emissions.gaussian import score_many, update_many
from hmm2torch.training import fit, fit_many

from conftest import random_model, sample

OPTIONS = dict(
    init="none",
    n_iter=4,
    tol=0.0,
    variance_floor=0.6,  # large: the floor acts
    min_occupancy=4.0,
    min_component_occupancy=2.0,  # components die and are reseeded
    dead_components="reseed",
)


def assert_same_history(got: list[dict], want: list[dict]) -> None:
    """Equal safeguard counts and events; log-likelihoods equal to rounding (the moments of
    several mixtures in one kernel call may round differently from each mixture's own)."""
    assert len(got) == len(want)
    for g, w in zip(got, want):
        assert g.keys() == w.keys()
        for key, value in w.items():
            if isinstance(value, float):
                np.testing.assert_allclose(g[key], value, rtol=1e-12, err_msg=key)
            else:
                assert g[key] == value, key


def _models():
    """Three full-covariance models (two shapes of N), one diagonal and one spherical."""
    specs = [(3, "full", "ergodic"), (4, "full", "left_right"), (3, "full", "ergodic"), (3, "diag", "ergodic")]
    specs.append((2, "spherical", "ergodic"))
    return [random_model(N, 3, 3, ct, topo, seed=10 + c) for c, (N, ct, topo) in enumerate(specs)]


@pytest.mark.parametrize("dead", ("reseed", "keep", "remove"))
def test_fit_many_equals_the_per_model_loop(dead):
    torch.manual_seed(0)  # random_model draws its mixture weights from the global generator
    together = _models()
    alone = copy.deepcopy(together)
    data = [sample(m, n=12, min_len=10, max_len=20, seed=40 + c) for c, m in enumerate(together)]
    options = {**OPTIONS, "dead_components": dead}
    results = fit_many(together, [x for x, _ in data], [ln for _, ln in data], **options)
    for c, (model, (x, ln)) in enumerate(zip(alone, data)):
        ref = fit(model, x, ln, **options)
        np.testing.assert_allclose(results[c].log_likelihoods, ref.log_likelihoods, rtol=1e-12)
        assert_same_history(results[c].history, ref.history)
        for key, value in model.state_dict().items():
            torch.testing.assert_close(together[c].state_dict()[key], value, rtol=1e-12, atol=1e-12, msg=key)
    events = sum(h["reseeded_components"] + h["floored_variances"] for r in results for h in r.history)
    assert events > 0  # the safeguards acted


def test_update_many_keeps_each_mixture_write_its_own():
    """A mixture whose re-estimate is invalid keeps its parameters and reports it; the others in
    the same batch are written."""
    models = [random_model(3, 2, 2, "full", seed=s) for s in (1, 2)]
    stats = []
    for m in models:
        s = m.emission.init_stats()
        x, ln = sample(m, n=4, min_len=6, max_len=8, seed=3)
        frames = torch.cat([x[b, : int(ln[b])] for b in range(len(ln))])
        m.emission.accumulate(s, frames, torch.full((frames.shape[0], 3), 1.0 / 3, dtype=torch.float64))
        stats.append(s)
    stats[1]["sum_x"][0, 0, 0] = float("nan")
    before = [{k: v.clone() for k, v in m.emission.state_dict().items()} for m in models]
    reports = update_many([m.emission for m in models], stats, [None, None])
    assert int(reports[0]["non_finite"]) == 0 and int(reports[1]["non_finite"]) > 0
    for key, value in models[1].emission.state_dict().items():
        assert torch.equal(value, before[1][key]), key
    assert not torch.equal(models[0].emission.means, before[0]["means"])
    with pytest.raises(ValueError, match="mixtures: expected as many"):
        update_many([models[0].emission], stats, [None])


def test_score_many_equals_scoring_each_mixture():
    """One grouped kernel call per shape gives exactly each mixture's own score (log-densities
    and responsibilities); a mixture the fused kernel does not serve is scored on its own."""
    torch.manual_seed(1)
    models = _models()
    gen = torch.Generator().manual_seed(5)
    xs = [torch.randn(2, 70 + 11 * c, 3, generator=gen, dtype=torch.float64) for c in range(len(models))]
    xs[2] = xs[2][:, :0]  # no frames at all
    with torch.no_grad():
        models[1].emission.means[0, 0, 0] = float("inf")  # not finite: the torch path
        together = score_many([m.emission for m in models], xs)
        for c, (m, x) in enumerate(zip(models, xs)):
            alone = m.emission.score(x)
            for a, b in zip(together[c], alone):
                torch.testing.assert_close(a, b, rtol=0, atol=0, equal_nan=True, msg=f"mixture {c}")


def test_fit_many_scores_every_batch_of_all_models_in_one_call(monkeypatch):
    calls = []
    real = density_kernels.mixture_log_densities_many

    def spy(frames, *args, **kw):
        calls.append(len(frames))
        return real(frames, *args, **kw)

    monkeypatch.setattr(density_kernels, "mixture_log_densities_many", spy)
    torch.manual_seed(2)
    models = _models()[:3]  # three full-covariance mixtures of one shape
    data = [sample(m, n=8, min_len=10, max_len=20, seed=60 + c) for c, m in enumerate(models)]
    fit_many(models, [x for x, _ in data], [ln for _, ln in data], **{**OPTIONS, "n_iter": 2, "batch_size": 4})
    assert calls == [3] * 6  # (the first E-step + 2 iterations) x 2 batches, all models each


def test_fit_many_with_missing_readings_equals_the_per_model_loop():
    """Models whose data hold missing readings (NaN, ``missing="marginalise"``) leave the grouped
    scoring and take their own marginal densities; the others stay grouped."""
    torch.manual_seed(0)
    together = _models()[:3]
    alone = copy.deepcopy(together)
    data = [sample(m, n=8, min_len=10, max_len=16, seed=60 + c) for c, m in enumerate(together)]
    rng = np.random.default_rng(3)
    x0 = data[0][0].clone()
    gaps = torch.from_numpy(rng.random(x0.shape) < 0.15)
    data[0] = (torch.where(gaps, torch.full_like(x0, float("nan")), x0), data[0][1])
    options = {**OPTIONS, "missing": "marginalise", "n_iter": 2}
    results = fit_many(together, [x for x, _ in data], [ln for _, ln in data], **options)
    for c, (model, (x, ln)) in enumerate(zip(alone, data)):
        ref = fit(model, x, ln, **options)
        assert np.isfinite(ref.log_likelihoods).all()
        np.testing.assert_allclose(results[c].log_likelihoods, ref.log_likelihoods, rtol=1e-10)
        for key, value in model.state_dict().items():
            torch.testing.assert_close(together[c].state_dict()[key], value, rtol=1e-10, atol=1e-10, msg=key)
