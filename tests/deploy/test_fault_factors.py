"""Sensor-state factors: the pair model of (place, fault) built from the clean place model and a
Gaussian over the faulty sensor's features, against brute-force densities and statistics."""

from __future__ import annotations

import copy
import itertools

import numpy as np
import pytest
import torch

from hmm2torch.corpora.core import Run, Segment, SensorSpec
from hmm2torch.emissions.gaussian import GaussianMixture
from hmm2torch.features import Derivative, FeaturePipeline, Normalize, SelectSensors
from hmm2torch.model import HMM2
from hmm2torch.recognition.faults import (
    FaultFactor,
    adapt_fault_models,
    fault_factor_models,
    fault_label,
    fit_fault_factors,
    fit_fault_transforms,
    sensor_columns,
    with_onset_components,
)

SENSORS = [SensorSpec("s0", "m"), SensorSpec("s1", "m"), SensorSpec("s2", "m")]


def _pipe(runs):
    pipe = FeaturePipeline([SelectSensors(["s0", "s1", "s2"]), Derivative(keep=True), Normalize()])
    return pipe.fit(runs)


def _runs(seed=0, n=3, T=80):
    rng = np.random.default_rng(seed)
    runs = []
    for i in range(n):
        x = rng.normal(size=(T, 3)).cumsum(axis=0)
        faults = [
            {"kind": "stuck", "sensor": "s1", "start": 10 + i, "end": 40 + i},
            {"kind": "dead", "sensor": "s2", "start": 60, "end": T},
        ]
        x[10 + i : 40 + i, 1] = x[10 + i, 1]
        x[60:, 2] = -5.0
        runs.append(
            Run(f"r{i}", x, np.arange(T) * 0.2, SENSORS, tracks={"p": [Segment(0, T, "a")]}, meta={"faults": faults})
        )
    return runs


def test_sensor_columns_split_level_from_motion():
    pipe = _pipe(_runs())
    assert pipe.output_names == ["s0", "s1", "s2", "d_s0", "d_s1", "d_s2"]
    for j in range(3):
        cols, level = sensor_columns(pipe, 3, j)
        assert cols == [j, 3 + j] and level == [j]
    with pytest.raises(ValueError, match="^sensor"):
        sensor_columns(pipe, 3, 3)


def test_factors_are_the_moments_of_the_faulty_frames():
    runs = _runs()
    pipe = _pipe(runs)
    facs = fit_fault_factors(runs, pipe, kinds=("stuck", "dead"), var_floor=1e-6, skip_frames=2, min_frames=5)
    assert set(facs) == {("stuck", "s1"), ("dead", "s2")}
    feats = [pipe.transform_run(r)[0].numpy().astype(np.float64) for r in runs]
    stuck = np.concatenate([f[12 + i : 40 + i] for i, f in enumerate(feats)])
    dead = np.concatenate([f[62:] for f in feats])
    s, d = facs[("stuck", "s1")], facs[("dead", "s2")]
    assert s.columns == [4]  # a stuck sensor's level is arbitrary: only its motion column
    assert d.columns == [2, 5]
    np.testing.assert_allclose(s.mean, stuck[:, [4]].mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(s.var, np.maximum(stuck[:, [4]].var(axis=0), 1e-6), rtol=1e-12)
    np.testing.assert_allclose(d.mean, dead[:, [2, 5]].mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(d.var, np.maximum(dead[:, [2, 5]].var(axis=0), 1e-6), rtol=1e-12)
    assert s.var[0] == 1e-6  # the stuck sensor's motion is exactly constant: the floor
    assert s.n_frames == stuck.shape[0] and d.n_frames == dead.shape[0]
    assert fit_fault_factors(runs, pipe, kinds=("stuck",), min_frames=10_000) == {}
    with pytest.raises(ValueError, match="^var_floor"):
        fit_fault_factors(runs, pipe, var_floor=0.0)


def _place_model(n_states=3, n_components=2, dim=4, seed=0):
    gen = torch.Generator().manual_seed(seed)
    em = GaussianMixture(n_states, n_components, dim, covariance_type="diag", dtype=torch.float64, generator=gen)
    with torch.no_grad():
        em.log_var.copy_(0.3 * torch.randn(em.log_var.shape, generator=gen, dtype=torch.float64))
        em.weight_logits.copy_(torch.randn(em.weight_logits.shape, generator=gen, dtype=torch.float64))
    return HMM2(n_states, em, topology="left_right", end="exit")


def _log_normal(x, mean, var):
    return -0.5 * (np.log(2 * np.pi * var) + (x - mean) ** 2 / var)


def test_pair_density_is_the_place_marginal_times_the_factor():
    place = _place_model()
    fac = FaultFactor("stuck", "s1", [1, 3], np.array([0.5, -2.0]), np.array([0.01, 0.2]), 10)
    pairs = fault_factor_models({"a": place}, {("stuck", "s1"): fac})
    label = fault_label("a", "stuck", "s1")
    assert list(pairs) == [label]
    x = torch.randn(7, 4, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    got = pairs[label].emission.log_prob(x).detach().numpy()
    em = place.emission
    w = torch.log_softmax(em.weight_logits, -1).detach().numpy()  # (N, M)
    mu, var = em.means.detach().numpy(), em.log_var.exp().detach().numpy()  # (N, M, D)
    xn = x.numpy()
    keep = [0, 2]
    want = np.empty((7, 3))
    for t in range(7):
        for n in range(3):  # brute force: each component's marginal over the kept columns
            comp = [w[n, m] + sum(_log_normal(xn[t, d], mu[n, m, d], var[n, m, d]) for d in keep) for m in range(2)]
            fac_term = sum(_log_normal(xn[t, c], fac.mean[i], fac.var[i]) for i, c in enumerate(fac.columns))
            want[t, n] = np.logaddexp.reduce(comp) + fac_term
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10)
    # the place model is untouched; the pair keeps its transitions
    np.testing.assert_array_equal(place.emission.means.detach().numpy(), mu)
    for name, p in place.named_parameters():
        if not name.startswith("emission."):
            torch.testing.assert_close(dict(pairs[label].named_parameters())[name], p, rtol=0, atol=0)


def test_factor_models_refuse_other_covariances():
    gen = torch.Generator().manual_seed(0)
    em = GaussianMixture(2, 1, 3, covariance_type="full", dtype=torch.float64, generator=gen)
    full = HMM2(2, em, topology="left_right", end="exit")
    fac = FaultFactor("dead", "s0", [0], np.zeros(1), np.ones(1), 5)
    with pytest.raises(ValueError, match="^place_models: 'a' needs a diagonal"):
        fault_factor_models({"a": full}, {("dead", "s0"): fac})


@pytest.mark.parametrize("seed", [0, 1])
def test_a_model_entered_anywhere_against_path_enumeration(seed):
    from oracles import brute_force, random_model

    from hmm2torch.recognition.faults import enter_anywhere

    rng = np.random.default_rng(seed)
    model = random_model(rng, 3, 2, covariance_type="diag", topology="left_right", end="exit")
    with torch.no_grad():
        before = model.log_params()
    l1, e1, e2 = before.log_trans1.double(), before.log_end1.double(), before.log_end2.double()
    l2 = model.structure.dense_triples(before.log_trans2.double())
    on = model.structure.dense_triples(torch.ones_like(before.log_trans2.double())) > 0
    l2 = torch.where(on, l2, torch.tensor(float("-inf"), dtype=torch.float64))
    x = torch.as_tensor(rng.normal(size=(4, 2)))
    obs = model.emission.log_prob(x[None]).detach().double()[0]
    entered = enter_anywhere(copy.deepcopy(model))
    for T in (1, 2, 4):
        scores = []  # every path from every state: start 1/N, then a first step out of state j as
        for path in itertools.product(range(3), repeat=T):  # the original's (0: its own trans1; j: pair (j, j))
            j = path[0]
            s = -np.log(3) + obs[0, j]
            if T == 1:
                s = s + (e1[j] if j == 0 else e2[j, j])
            else:
                s = s + (l1[j, path[1]] if j == 0 else l2[j, j, path[1]]) + obs[1, path[1]]
                for t in range(2, T):
                    s = s + l2[path[t - 2], path[t - 1], path[t]] + obs[t, path[t]]
                s = s + e2[path[-2], path[-1]]
            scores.append(float(s))
        want = np.logaddexp.reduce(scores)
        np.testing.assert_allclose(brute_force(entered, x[:T])["log_lik"], want, rtol=1e-10)
        got = entered.log_likelihood(x[None, :T]).detach().item()  # the kernels agree with the enumeration
        np.testing.assert_allclose(got, want, rtol=1e-10)
    # the second-order steps and the emission are the original's
    torch.testing.assert_close(entered.log_params().log_trans2.detach(), before.log_trans2, rtol=0, atol=1e-12)
    torch.testing.assert_close(entered.emission.means, model.emission.means, rtol=0, atol=0)


@pytest.mark.parametrize("seed", [0, 1])
def test_side_exits_against_path_enumeration(seed):
    from oracles import brute_force, random_model

    from hmm2torch.recognition.faults import side_exits

    rng = np.random.default_rng(seed)
    model = random_model(rng, 3, 2, covariance_type="diag", topology="left_right", end="exit")
    with torch.no_grad():
        before = model.log_params()
    ls, l1, e1, e2 = (t.double() for t in (before.log_start, before.log_trans1, before.log_end1, before.log_end2))
    l2 = model.structure.dense_triples(before.log_trans2.double())
    on = model.structure.dense_triples(torch.ones_like(before.log_trans2.double())) > 0
    l2 = torch.where(on, l2, torch.tensor(float("-inf"), dtype=torch.float64))
    had1, had2 = torch.isfinite(e1), torch.isfinite(e2)  # the learned exits (final states)
    assert not bool(had1.all())
    x = torch.as_tensor(rng.normal(size=(4, 2)))
    obs = model.emission.log_prob(x[None]).detach().double()[0]
    p = 0.05
    left = side_exits(copy.deepcopy(model), p)
    stay = np.log1p(-p)
    for T in (1, 2, 4):
        scores = []  # the original path, each move out of a state (pair) without an exit scaled by 1 - p,
        for path in itertools.product(range(3), repeat=T):  # and the end there of probability p
            s = ls[path[0]] + obs[0, path[0]]
            if T >= 2:
                s = s + l1[path[0], path[1]] + obs[1, path[1]] + (0.0 if had1[path[0]] else stay)
            for t in range(2, T):
                s = s + l2[path[t - 2], path[t - 1], path[t]] + obs[t, path[t]]
                s = s + (0.0 if had2[path[t - 2], path[t - 1]] else stay)
            if T == 1:
                s = s + (e1[path[0]] if had1[path[0]] else np.log(p))
            else:
                s = s + (e2[path[-2], path[-1]] if had2[path[-2], path[-1]] else np.log(p))
            scores.append(float(s))
        want = np.logaddexp.reduce(scores)
        np.testing.assert_allclose(brute_force(left, x[:T])["log_lik"], want, rtol=1e-10)
        np.testing.assert_allclose(left.log_likelihood(x[None, :T]).detach().item(), want, rtol=1e-10)
    with pytest.raises(ValueError, match="^prob"):
        side_exits(copy.deepcopy(model), 1.0)


def test_shift_kinds_move_the_other_columns_by_the_faulty_less_clean_moments():
    runs = _runs(n=4)
    runs[3].meta["faults"] = []  # a clean run: its frames are clean frames too
    pipe = _pipe(runs)
    facs = fit_fault_factors(
        runs, pipe, kinds=("stuck", "dead"), var_floor=1e-6, skip_frames=2, min_frames=5, shift_kinds=("dead",)
    )
    assert facs[("stuck", "s1")].shift_columns == []  # not a shift kind: the place's density kept
    d = facs[("dead", "s2")]
    feats = [pipe.transform_run(r)[0].numpy().astype(np.float64) for r in runs]
    dead = np.concatenate([f[62:] for f in feats[:3]])
    clean_rows = []
    for i, f in enumerate(feats):  # frames in no fault, from skip_frames on
        for t in range(2, f.shape[0]):
            if i == 3 or not (10 + i <= t < 40 + i or t >= 60):
                clean_rows.append(f[t])
    clean = np.array(clean_rows)
    others = [0, 1, 3, 4]
    assert d.shift_columns == others
    np.testing.assert_allclose(d.shift, dead[:, others].mean(0) - clean[:, others].mean(0), rtol=1e-10, atol=1e-12)
    ratio = np.maximum(dead[:, others].var(0), 1e-6) / np.maximum(clean[:, others].var(0), 1e-6)
    np.testing.assert_allclose(d.var_scale, np.maximum(ratio, 1.0), rtol=1e-10)
    assert (d.var_scale >= 1.0).all()
    with pytest.raises(ValueError, match="^shift_kinds"):
        fit_fault_factors(runs, pipe, shift_kinds=("spike",))


def test_shifted_pair_density_against_brute_force():
    place = _place_model()
    fac = FaultFactor(
        "wheel_stuck",
        "s1",
        [1],
        np.array([0.5]),
        np.array([0.05]),
        10,
        [0, 3],
        np.array([1.5, -0.7]),
        np.array([2.0, 1.0]),
    )
    pair = fault_factor_models({"a": place}, {("wheel_stuck", "s1"): fac})[fault_label("a", "wheel_stuck", "s1")]
    x = torch.randn(6, 4, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    got = pair.emission.log_prob(x).detach().numpy()
    em = place.emission
    w = torch.log_softmax(em.weight_logits, -1).detach().numpy()
    mu, var = em.means.detach().numpy(), em.log_var.exp().detach().numpy()
    xn = x.numpy()
    want = np.empty((6, 3))
    for t in range(6):
        for n in range(3):
            comp = []
            for m in range(2):
                lp = w[n, m] + _log_normal(xn[t, 2], mu[n, m, 2], var[n, m, 2])
                for i, d in enumerate(fac.shift_columns):
                    lp += _log_normal(xn[t, d], mu[n, m, d] + fac.shift[i], var[n, m, d] * fac.var_scale[i])
                comp.append(lp)
            want[t, n] = np.logaddexp.reduce(comp) + _log_normal(xn[t, 1], 0.5, 0.05)
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10)
    np.testing.assert_array_equal(place.emission.means.detach().numpy(), mu)  # the place untouched
    bad = FaultFactor("dead", "s0", [0], np.zeros(1), np.ones(1), 5, [4], np.zeros(1), np.ones(1))
    with pytest.raises(ValueError, match="^factors"):
        fault_factor_models({"a": place}, {("dead", "s0"): bad})


def test_adapted_pair_means_are_the_map_means_of_the_faulty_frames():
    runs = _runs(n=3)
    pipe = _pipe(runs)
    facs = fit_fault_factors(runs, pipe, kinds=("stuck", "dead"), var_floor=1e-6, skip_frames=2, min_frames=5)
    place = _place_model(n_states=1, n_components=2, dim=6, seed=3)  # one state: every frame's posterior is 1
    pairs = fault_factor_models({"a": place}, facs)
    before = {k: m.emission.means.detach().clone() for k, m in pairs.items()}
    tau = 7.0
    used = adapt_fault_models(pairs, {"a": place}, facs, runs, pipe, "p", kinds=("dead",), tau=tau, skip_frames=2)
    dead, stuck = fault_label("a", "dead", "s2"), fault_label("a", "stuck", "s1")
    assert used == {dead: 3 * 18}  # frames 62..79 of each run
    feats = np.concatenate([pipe.transform_run(r)[0].numpy().astype(np.float64)[62:] for r in runs])
    em = pairs[dead].emission
    w = em.weights.detach()[0]
    prior = (w[:, None] * before[dead][0]).sum(0).numpy()
    want = (feats.sum(0) + tau * prior) / (feats.shape[0] + tau)
    other = [c for c in range(6) if c not in facs[("dead", "s2")].columns]
    got = (w[:, None] * em.means.detach()[0]).sum(0).numpy()
    np.testing.assert_allclose(got[other], want[other], rtol=1e-9, atol=1e-12)
    # each component moved by its state's shift; the factor's columns and other kinds untouched
    moved = (em.means.detach() - before[dead])[0]
    np.testing.assert_allclose(moved[0].numpy(), moved[1].numpy(), atol=1e-12)
    cols = facs[("dead", "s2")].columns
    assert torch.equal(em.means.detach()[..., cols], before[dead][..., cols])
    assert torch.equal(pairs[stuck].emission.means.detach(), before[stuck])
    with pytest.raises(ValueError, match="^tau"):
        adapt_fault_models(pairs, {"a": place}, facs, runs, pipe, "p", kinds=("dead",), tau=0)
    with pytest.raises(ValueError, match="^kinds"):
        adapt_fault_models(pairs, {"a": place}, facs, runs, pipe, "p", kinds=("spike",), tau=1.0)


def _state_moments(model):
    em = model.emission
    w = em.weights.detach().numpy()[..., None]
    mu_c, var_c = em.means.detach().numpy(), em.log_var.exp().detach().numpy()
    mu = (w * mu_c).sum(1)
    return mu, (w * (var_c + mu_c**2)).sum(1) - mu**2


def test_fault_transforms_are_the_weighted_least_squares_maps():
    """One alignment: (a, b) per column equal an explicit weighted least-squares fit over every
    (frame, state) row with the posteriors of the clean place model (the factor's columns
    marginalised), plus the prior's rows; v the weighted mean squared residual, at least 1."""
    runs = _runs(n=3)
    pipe = _pipe(runs)
    facs = fit_fault_factors(runs, pipe, kinds=("stuck", "dead"), var_floor=1e-6, skip_frames=2, min_frames=5)
    place = _place_model(n_states=3, n_components=2, dim=6, seed=5)
    tau = 4.0
    got = fit_fault_transforms(facs, {"a": place}, runs, pipe, "p", kinds=("dead",), tau=tau, n_iter=1)
    assert got[("stuck", "s1")] is facs[("stuck", "s1")]  # another kind: as it was
    fac = got[("dead", "s2")]
    other = [0, 1, 3, 4]
    assert fac.shift_columns == other and fac.columns == [2, 5]
    mu, var = _state_moments(place)
    xs, gs = [], []
    for r in runs:
        x = pipe.transform_run(r)[0].to(torch.float64)
        seen = x.clone()
        seen[60:, [2, 5]] = float("nan")
        g = place.posteriors(seen[None], missing="marginalise").state_posteriors[0].numpy()[62:80]
        xs.append(x.numpy()[62:80])
        gs.append(g)
    x, g = np.concatenate(xs), np.concatenate(gs)
    n = x.shape[0]
    for i, c in enumerate(other):
        A, y, w = [], [], []
        for t in range(n):
            for s_ in range(3):
                for target, weight in ((x[t, c], g[t, s_]), (mu[s_, c], tau / n * g[t, s_])):
                    A.append([mu[s_, c], 1.0])
                    y.append(target)
                    w.append(weight / var[s_, c])
        sw = np.sqrt(np.array(w))
        (a, b), *_ = np.linalg.lstsq(np.array(A) * sw[:, None], np.array(y) * sw, rcond=None)
        np.testing.assert_allclose([fac.scale[i], fac.shift[i]], [a, b], rtol=1e-8, atol=1e-10)
        resid = (g * (x[:, c : c + 1] - a * mu[None, :, c] - b) ** 2 / var[None, :, c]).sum() / n
        np.testing.assert_allclose(fac.var_scale[i], max(resid, 1.0), rtol=1e-8)
    # a gain of each sensor's reading about the features of a zero reading, b = (1 - a) z: one
    # slope through (z, z) for the value and derivative columns of a sensor together
    gain = fit_fault_transforms(facs, {"a": place}, runs, pipe, "p", kinds=("dead",), tau=tau, n_iter=1, form="gain")
    fac = gain[("dead", "s2")]
    z = pipe(torch.zeros(8, 3))[-1].to(torch.float64).numpy()
    for sensor_cols in ([0, 3], [1, 4]):
        A, y, w = [], [], []
        for c in sensor_cols:
            for t in range(n):
                for s_ in range(3):
                    for target, weight in ((x[t, c], g[t, s_]), (mu[s_, c], tau / n * g[t, s_])):
                        A.append([mu[s_, c] - z[c]])
                        y.append(target - z[c])
                        w.append(weight / var[s_, c])
        sw = np.sqrt(np.array(w))
        (a,), *_ = np.linalg.lstsq(np.array(A) * sw[:, None], np.array(y) * sw, rcond=None)
        for c in sensor_cols:
            i = other.index(c)
            np.testing.assert_allclose([fac.scale[i], fac.shift[i]], [a, (1 - a) * z[c]], rtol=1e-8, atol=1e-10)
            resid = (g * (x[:, c : c + 1] - a * mu[None, :, c] - (1 - a) * z[c]) ** 2 / var[None, :, c]).sum() / n
            np.testing.assert_allclose(fac.var_scale[i], max(resid, 1.0), rtol=1e-8)
    # only the columns of the sensors named are mapped
    only = fit_fault_transforms(facs, {"a": place}, runs, pipe, "p", kinds=("dead",), tau=tau, n_iter=1, sensors=["s0"])
    assert only[("dead", "s2")].shift_columns == [0, 3]
    with pytest.raises(ValueError, match="^sensors"):
        fit_fault_transforms(facs, {"a": place}, runs, pipe, "p", kinds=("dead",), sensors=["s9"])
    with pytest.raises(ValueError, match="^form"):
        fit_fault_transforms(facs, {"a": place}, runs, pipe, "p", kinds=("dead",), form="mllr")
    with pytest.raises(ValueError, match="^tau"):
        fit_fault_transforms(facs, {"a": place}, runs, pipe, "p", kinds=("dead",), tau=-1.0)
    with pytest.raises(ValueError, match="^n_iter"):
        fit_fault_transforms(facs, {"a": place}, runs, pipe, "p", kinds=("dead",), n_iter=0)
    with pytest.raises(ValueError, match="^kinds"):
        fit_fault_transforms(facs, {"a": place}, runs, pipe, "p", kinds=("spike",))


def test_fault_transforms_recover_a_known_map():
    """Frames drawn from a three-state place with every other column mapped by a known
    ``a * mu + b`` (variance ``v * var``) while a wheel is stuck: two alignments recover the map,
    and the pair model built from it scores the faulty frames higher than the unmapped one."""
    gen = torch.Generator().manual_seed(0)
    em = GaussianMixture(3, 1, 3, covariance_type="diag", dtype=torch.float64, generator=gen)
    with torch.no_grad():
        em.means.copy_(torch.tensor([[[-3.0, 0.0, 2.0]], [[0.0, 3.0, -1.0]], [[3.0, -2.0, 0.5]]], dtype=torch.float64))
        em.log_var.fill_(np.log(0.2))
    place = HMM2(3, em, topology="left_right", end="exit")
    true_a, true_b, true_v = np.array([1.5, 0.6]), np.array([0.8, -0.5]), np.array([1.0, 2.0])
    rng = np.random.default_rng(1)
    runs = []
    mu = em.means.detach().numpy()[:, 0]
    for i in range(6):
        states = np.repeat([0, 1, 2], [40, 40, 40])
        x = mu[states] + np.sqrt(0.2) * rng.standard_normal((120, 3))
        start = 20 + 3 * i
        f = states[start:]
        x[start:, 1:] = true_a * mu[f][:, 1:] + true_b + np.sqrt(0.2 * true_v) * rng.standard_normal((120 - start, 2))
        x[start:, 0] = 7.0 + 0.1 * rng.standard_normal(120 - start)
        fault = {"kind": "wheel_stuck", "sensor": "s0", "start": start, "end": 120}
        runs.append(
            Run(
                f"r{i}",
                x,
                np.arange(120) * 0.2,
                SENSORS,
                tracks={"p": [Segment(0, 120, "a")]},
                meta={"faults": [fault]},
            )
        )
    pipe = FeaturePipeline([SelectSensors(["s0", "s1", "s2"])]).fit(runs)
    fac = FaultFactor("wheel_stuck", "s0", [0], np.array([7.0]), np.array([0.01]), 100)
    got = fit_fault_transforms({("wheel_stuck", "s0"): fac}, {"a": place}, runs, pipe, "p", ["wheel_stuck"], tau=0.0)
    out = got[("wheel_stuck", "s0")]
    assert out.shift_columns == [1, 2]
    np.testing.assert_allclose(out.scale, true_a, atol=0.05)
    np.testing.assert_allclose(out.shift, true_b, atol=0.1)
    np.testing.assert_allclose(out.var_scale, true_v, rtol=0.2)
    label = fault_label("a", "wheel_stuck", "s0")
    mapped = fault_factor_models({"a": place}, got)[label]
    plain = fault_factor_models({"a": place}, {("wheel_stuck", "s0"): fac})[label]
    faulty = torch.as_tensor(np.stack([r.frames[30:] for r in runs]))  # (6, 90, 3), all in the fault
    gain = mapped.log_likelihood(faulty) - plain.log_likelihood(faulty)
    assert bool(torch.isfinite(gain).all()) and bool((gain > 20).all()), gain
    np.testing.assert_allclose(mapped.emission.means.detach().numpy()[:, 0, 1:], true_a * mu[:, 1:] + true_b, atol=0.15)


def test_onset_components_against_brute_force():
    """A place keeps its densities with its components doubled; a pair model of an onset kind is
    the mixture of its components (weights times 1 - e) and their twins with the broad variance
    on the factor's columns (weights times e)."""
    place = _place_model()
    fac = FaultFactor("dead", "s1", [1, 3], np.array([0.5, -2.0]), np.array([0.01, 0.2]), 10)
    other = FaultFactor("stuck", "s0", [0], np.array([0.0]), np.array([0.01]), 10)
    facs = {("dead", "s1"): fac, ("stuck", "s0"): other}
    models = {"a": place, **fault_factor_models({"a": place}, facs)}
    dead, stuck = fault_label("a", "dead", "s1"), fault_label("a", "stuck", "s0")
    e, v = 0.02, 50.0
    got = with_onset_components(models, facs, kinds=["dead"], weight=e, var=v)
    x = 3 * torch.randn(7, 4, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    for label in ("a", stuck):  # not an onset kind: the same densities
        assert got[label].emission.n_components == 4
        np.testing.assert_allclose(
            got[label].emission.log_prob(x).detach().numpy(),
            models[label].emission.log_prob(x).detach().numpy(),
            rtol=1e-12,
        )
    em = models[dead].emission
    w = em.weights.detach().numpy()
    mu, var = em.means.detach().numpy(), em.log_var.exp().detach().numpy()
    xn = x.numpy()
    want = np.empty((7, 3))
    for t in range(7):
        for n in range(3):
            comp = []
            for m in range(2):
                for wm, broad in ((1 - e, False), (e, True)):
                    lp = np.log(wm * w[n, m])
                    for d in range(4):
                        vd = v if broad and d in fac.columns else var[n, m, d]
                        lp += _log_normal(xn[t, d], mu[n, m, d], vd)
                    comp.append(lp)
            want[t, n] = np.logaddexp.reduce(comp)
    np.testing.assert_allclose(got[dead].emission.log_prob(x).detach().numpy(), want, rtol=1e-10)
    assert models[dead].emission.n_components == 2  # the inputs untouched
    with pytest.raises(ValueError, match="^weight"):
        with_onset_components(models, facs, kinds=["dead"], weight=1.0)
    with pytest.raises(ValueError, match="^var"):
        with_onset_components(models, facs, kinds=["dead"], var=0.0)
    with pytest.raises(ValueError, match="^kinds"):
        with_onset_components(models, facs, kinds=["spike"])
