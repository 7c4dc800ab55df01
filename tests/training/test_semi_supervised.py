"""Semi-supervised EM: clamped frames (knownStates). Clamping every frame equals supervised
training exactly (one HMM2: the complete-data counts; a recognition network: segment EM on
the run's segments); partial labels are respected (no posterior mass off the allowed states).
Self-training options: a weight of 0 for the unlabelled runs equals training on the labelled ones;
pseudo-labels equal giving the run its independently decoded label sequence; the confidence is
the best path's per-frame log posterior (torch recursions) and keeping a share equals training
on the most confident runs only."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hmm2torch import inference
from hmm2torch.corpora import Segment
from hmm2torch.emissions import GaussianMixture
from hmm2torch.recognition.decode import recognize
from hmm2torch.recognition.embedded import label_sequence
from hmm2torch.recognition.grammar import parse_grammar
from hmm2torch.recognition.network import compile_network
from hmm2torch.recognition.semi_supervised import (
    Decoded,
    LabelledRun,
    decode_with_confidence,
    frame_labels,
    most_confident,
    network_statistics,
    semi_supervised_fit,
)
from hmm2torch.training.build import build_model
from hmm2torch.training.em import EMConfig, accumulate, compute_floor, m_step, new_stats
from hmm2torch.training.init import counts_from_paths
from hmm2torch.training.semi_supervised import (
    SemiSupervisedConfig,
    allowed_states,
    clamp_log_obs,
    clamped_accumulate,
    fit_semi_supervised,
    labelled_runs,
    pass_weights,
)


def _model(n_states: int, dim: int, seed: int, topology: str = "left_right", end: str = "exit"):
    g = torch.Generator().manual_seed(seed)
    em = GaussianMixture.from_params(
        torch.ones(n_states, 1),
        torch.randn(n_states, 1, dim, generator=g, dtype=torch.float64) * 2,
        torch.rand(n_states, 1, dim, generator=g, dtype=torch.float64) + 0.5,
    )
    model = build_model(em, n_states, topology=topology, end=end)
    # non-uniform transitions so that a wrong count would show
    p = model.transition_probs()
    t1 = p.trans1 * (1 + torch.rand(p.trans1.shape, generator=g, dtype=torch.float64)) * (p.trans1 > 0)
    keep = (1 - p.exit1) if end == "exit" else torch.ones(n_states, dtype=torch.float64)
    t1 = t1 / t1.sum(-1, keepdim=True) * keep[:, None]
    model.set_params(trans1=t1)
    return model


def _stats_equal(a, b, rtol=1e-10, atol=1e-10):
    for name in ("start", "trans1", "trans2", "end1", "end2", "n_frames"):
        torch.testing.assert_close(getattr(a, name), getattr(b, name), rtol=rtol, atol=atol, msg=name)
    for k in a.emission:
        torch.testing.assert_close(a.emission[k], b.emission[k], rtol=rtol, atol=atol, msg=k)


def test_every_frame_clamped_equals_the_complete_data_counts():
    """One ergodic HMM2, every frame labelled by its state: the statistics are the counts of the
    known paths, the emission's with one-hot weights, and one M-step is supervised ML."""
    model = _model(3, 2, seed=0, topology="ergodic", end="free")
    g = torch.Generator().manual_seed(1)
    lengths = torch.tensor([9, 6, 1])
    paths = torch.randint(0, 3, (3, 9), generator=g)
    paths[torch.arange(9)[None] >= lengths[:, None]] = -1
    x = torch.randn(3, 9, 2, generator=g, dtype=torch.float64)
    stats = new_stats(model)
    clamped_accumulate(model, stats, x, lengths, allowed_states(paths, torch.arange(3)))
    want = new_stats(model)
    c = counts_from_paths(paths, lengths, model.structure)
    onehot = torch.nn.functional.one_hot(paths.clamp_min(0), 3).double() * (paths >= 0)[..., None]
    model.emission.accumulate(want.emission, x.reshape(-1, 2), onehot.reshape(-1, 3))
    for name, field in (("start", "start"), ("trans1", "trans1"), ("trans2", "trans2")):
        torch.testing.assert_close(getattr(stats, field), getattr(c, name).double(), rtol=1e-10, atol=1e-10)
    for k in want.emission:
        torch.testing.assert_close(stats.emission[k], want.emission[k], rtol=1e-10, atol=1e-10)
    before = model.transition_probs().trans2.clone()
    res = fit_semi_supervised(
        model,
        x,
        lengths,
        paths,
        n_iter=1,
        transition_pseudocount=0.0,
        variance_floor=0.0,
        min_variance=1e-9,
        min_occupancy=0.0,
    )
    assert res.n_sequences_used == 3 and not torch.equal(model.transition_probs().trans2, before)


def test_unlabelled_frames_are_ordinary_baum_welch():
    model = _model(3, 2, seed=2, topology="ergodic", end="free")
    x = torch.randn(2, 7, 2, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    lengths = torch.tensor([7, 5])
    a, b = new_stats(model), new_stats(model)
    clamped_accumulate(model, a, x, lengths, allowed_states(torch.full((2, 7), -1), torch.arange(3)))
    accumulate(model, b, x, lengths)
    _stats_equal(a, b)
    torch.testing.assert_close(a.log_lik, b.log_lik)


def _three_segment_run(models, seed: int):
    """Frames drawn from a (5 frames), b (4), a (6); their segments."""
    g = torch.Generator().manual_seed(seed)
    parts, segs, t = [], [], 0
    for name, n in (("a", 5), ("b", 4), ("a", 6)):
        states = torch.sort(torch.randint(0, models[name].n_states, (n,), generator=g)).values
        parts.append(models[name].emission.sample(states, generator=g))
        segs.append(Segment(t, t + n, name))
        t += n
    return torch.cat(parts), segs


@pytest.mark.parametrize("network", ["sequence", "free"])
def test_clamping_every_frame_of_a_run_equals_segment_training(network):
    """A fully labelled run on the recognition network (its label sequence's, or the free grammar
    ``a (b a)*``, which never repeats a model): each member's statistics equal those of EM on the
    run's segments of that member, and one pass's M-step gives the same parameters."""
    models = {"a": _model(3, 2, seed=4), "b": _model(2, 2, seed=5)}
    x, segs = _three_segment_run(models, seed=6)
    labels = frame_labels(segs, x.shape[0], ["a", "b"])
    grammar = parse_grammar("a (b a)*", models=["a", "b"])
    seq = ["a", "b", "a"] if network == "sequence" else None
    stats = {n: new_stats(m) for n, m in models.items()}
    net = compile_network(grammar, models) if seq is None else None
    from hmm2torch.recognition.grammar import sequence_grammar

    net = net or compile_network(sequence_grammar(seq), models)
    ll = network_statistics(net, models, x, labels, stats)
    assert np.isfinite(ll)
    want = {}
    for name, m in models.items():
        mine = [s for s in segs if s.label == name]
        T = max(s.length for s in mine)
        xb = torch.zeros(len(mine), T, 2, dtype=torch.float64)
        for i, s in enumerate(mine):
            xb[i, : s.length] = x[s.start : s.end]
        want[name] = accumulate(m, new_stats(m), xb, torch.tensor([s.length for s in mine]))
        _stats_equal(stats[name], want[name])
    # one semi-supervised pass = one M-step on the segment statistics
    cfg = EMConfig(transition_pseudocount=0.0)
    floor = compute_floor(x[None], torch.tensor([x.shape[0]]), cfg)
    oracle = {n: _model(m.n_states, 2, seed=4 if n == "a" else 5) for n, m in models.items()}
    for n in oracle:
        m_step(oracle[n], want[n], cfg, floor)
    semi_supervised_fit(models, grammar, [LabelledRun(x, labels, seq)], n_iter=1, config=cfg)
    for n in models:
        for got, exp in zip(models[n].state_dict().values(), oracle[n].state_dict().values()):
            torch.testing.assert_close(got, exp, rtol=1e-9, atol=1e-12)


def test_partial_labels_are_respected():
    """Labels on some frames of a run on the free grammar: zero posterior mass off the allowed
    model's states at those frames, every model possible elsewhere; the clamped likelihood is at
    most the unclamped one."""
    models = {"a": _model(3, 2, seed=7), "b": _model(2, 2, seed=8)}
    x, segs = _three_segment_run(models, seed=9)
    T = x.shape[0]
    labels = torch.full((T,), -1, dtype=torch.long)
    labels[1:3] = 0  # a
    labels[6] = 1  # b
    labels[12:14] = 0
    net = compile_network(parse_grammar("(a | b)+", models=["a", "b"]), models)
    log_obs = net.model.emission.log_prob(x[None])
    allowed = allowed_states(labels[None], net.model_of_state)
    params = net.model.log_params()
    post = inference.posteriors(params, clamp_log_obs(log_obs, allowed), torch.tensor([T]))
    free = inference.posteriors(params, log_obs, torch.tensor([T]))
    gamma = post.state_posteriors[0].detach()
    off = ~allowed[0]
    assert bool(off[labels >= 0].any(-1).all())
    assert float(gamma[off].abs().max()) == 0.0
    torch.testing.assert_close(gamma.sum(-1), torch.ones(T, dtype=gamma.dtype))
    unlabelled = labels < 0
    mass_b = gamma[:, net.model_of_state == 1].sum(-1)
    assert bool(((mass_b[unlabelled] > 0) & (mass_b[unlabelled] < 1)).any())
    assert float(post.log_lik[0]) <= float(free.log_lik[0]) + 1e-9
    stats = {n: new_stats(m) for n, m in models.items()}
    network_statistics(net, models, x, labels, stats)
    occ_b = float(stats["b"].emission["occupancy"].sum())
    assert 0 < occ_b <= float(unlabelled.sum()) + 1 + 1e-9  # b explains at most its own and unlabelled frames


def test_unlabelled_runs_train_on_the_free_grammar():
    """Labelled and unlabelled runs together: the total log-likelihood does not decrease over
    passes (EM), and the unlabelled runs contribute."""
    models = {"a": _model(3, 2, seed=10), "b": _model(2, 2, seed=11)}
    runs = []
    for k in range(4):
        x, segs = _three_segment_run(models, seed=20 + k)
        if k == 0:
            runs.append(LabelledRun(x, frame_labels(segs, x.shape[0], ["a", "b"]), ["a", "b", "a"]))
        else:
            runs.append(LabelledRun(x))
    grammar = parse_grammar("a (b a)*", models=["a", "b"])
    res = semi_supervised_fit(models, grammar, runs, n_iter=4, transition_pseudocount=0.0)
    assert res.n_runs == 4
    ll = res.log_likelihoods
    assert all(b >= a - 1e-8 * abs(a) for a, b in zip(ll, ll[1:])), ll


def test_labelled_runs_and_config():
    ids = [f"r{i}" for i in range(20)]
    pick = labelled_runs(ids, 0.1, seed=0)
    assert len(pick) == 2 and pick == [r for r in ids if r in pick]
    assert pick == labelled_runs(ids, 0.1, seed=0) and labelled_runs(ids, 0.01, 0) != []
    assert labelled_runs(ids, 1.0, 3) == ids
    assert not SemiSupervisedConfig().active and SemiSupervisedConfig(labelled_fraction=0.3).active
    with pytest.raises(ValueError, match="labelled_fraction"):
        SemiSupervisedConfig(labelled_fraction=0.0)
    with pytest.raises(ValueError, match="frame_labels"):
        allowed_states(torch.tensor([0, 5]), torch.arange(3))


def test_unlabelled_weight_scales_the_counts_of_unlabelled_runs():
    models = {"a": _model(3, 2, seed=12), "b": _model(2, 2, seed=13)}
    x, _ = _three_segment_run(models, seed=14)
    net = compile_network(parse_grammar("(a | b)+", models=["a", "b"]), models)
    full = {n: new_stats(m) for n, m in models.items()}
    half = {n: new_stats(m) for n, m in models.items()}
    network_statistics(net, models, x, None, full)
    network_statistics(net, models, x, None, half, weight=0.5)
    for n in models:
        for name in ("start", "trans1", "trans2", "end1", "end2"):
            torch.testing.assert_close(getattr(half[n], name), 0.5 * getattr(full[n], name), rtol=1e-12, atol=1e-14)
        for k in full[n].emission:
            torch.testing.assert_close(half[n].emission[k], 0.5 * full[n].emission[k], rtol=1e-12, atol=1e-14)
    with pytest.raises(ValueError, match="unlabelled_weight"):
        semi_supervised_fit(
            models, parse_grammar("(a | b)+", models=["a", "b"]), [LabelledRun(x)], unlabelled_weight=1.5
        )
    with pytest.raises(ValueError, match="no labelled run"):
        semi_supervised_fit(models, parse_grammar("(a | b)+", models=["a", "b"]), [LabelledRun(x)], unlabelled_weight=0)


def _two_models(seed: int) -> dict:
    return {"a": _model(3, 2, seed=seed), "b": _model(2, 2, seed=seed + 1)}


def _runs(models: dict, seed: int, n_unlabelled: int) -> list[LabelledRun]:
    """One fully labelled run (its frames and label sequence), then unlabelled ones."""
    x, segs = _three_segment_run(models, seed=seed)
    runs = [LabelledRun(x, frame_labels(segs, x.shape[0], ["a", "b"]), ["a", "b", "a"])]
    return runs + [LabelledRun(_three_segment_run(models, seed=seed + 1 + k)[0]) for k in range(n_unlabelled)]


def _params_equal(got: dict, want: dict, rtol: float = 1e-12, atol: float = 1e-14) -> None:
    for n in want:
        for (k, a), b in zip(got[n].state_dict().items(), want[n].state_dict().values()):
            torch.testing.assert_close(a, b, rtol=rtol, atol=atol, msg=f"{n}.{k}")


@pytest.mark.parametrize("pseudo", ["none", "sequence"])
@pytest.mark.parametrize("end", [None, 0.0])
def test_a_weight_of_zero_for_the_unlabelled_runs_equals_training_on_the_labelled_ones(pseudo, end):
    grammar = parse_grammar("a (b a)*", models=["a", "b"])
    runs = _runs(_two_models(30), seed=40, n_unlabelled=3)
    both, only = _two_models(32), _two_models(32)
    r1 = semi_supervised_fit(
        both, grammar, runs, n_iter=2, unlabelled_weight=0.0, unlabelled_weight_end=end, pseudo_labels=pseudo
    )
    r2 = semi_supervised_fit(only, grammar, runs[:1], n_iter=2)
    assert r1.n_runs == r2.n_runs == 1 and r1.log_likelihoods == r2.log_likelihoods
    _params_equal(both, only)
    # a weight above 0 does use them (the comparison can fail)
    other = _two_models(32)
    semi_supervised_fit(other, grammar, runs, n_iter=2, unlabelled_weight=0.1, pseudo_labels=pseudo)
    with pytest.raises(AssertionError):
        _params_equal(other, only)


def test_pseudo_labels_align_an_unlabelled_run_on_its_decoded_label_sequence():
    """``pseudo_labels="sequence"``: one pass equals the pass in which the unlabelled run is given
    the label sequence decoded (independently, by ``recognize``) on the free network at the same
    entry penalty; and differs from aligning it on the free network."""
    grammar = parse_grammar("(a | b)+", models=["a", "b"])
    runs = _runs(_two_models(50), seed=60, n_unlabelled=2)
    pen = -1.0
    start = _two_models(50)
    seqs = []
    for run in runs[1:]:
        rec = recognize(compile_network(grammar, start, entry_penalty=pen), run.x[None])
        seqs.append(label_sequence(rec.segments[0]))
    assert any(len(s) > 1 for s in seqs)
    pseudo, given, free = _two_models(50), _two_models(50), _two_models(50)
    semi_supervised_fit(pseudo, grammar, runs, n_iter=1, pseudo_labels="sequence", entry_penalty=pen)
    labelled = [runs[0]] + [r._replace(label_sequence=s) for r, s in zip(runs[1:], seqs)]
    semi_supervised_fit(given, grammar, labelled, n_iter=1)
    _params_equal(pseudo, given)
    semi_supervised_fit(free, grammar, runs, n_iter=1)
    with pytest.raises(AssertionError):
        _params_equal(free, given)


def test_confidence_is_the_best_paths_per_frame_log_posterior_and_the_most_confident_runs_train():
    grammar = parse_grammar("(a | b)+", models=["a", "b"])
    models = _two_models(70)
    net = compile_network(grammar, models, entry_penalty=-3.0)
    runs = _runs(models, seed=80, n_unlabelled=4)
    for run in runs[1:]:
        d = decode_with_confidence(net, run.x)
        log_obs = net.model.emission.log_prob(run.x[None])
        lengths = torch.tensor([run.x.shape[0]])
        best = inference.viterbi(net.decode_params, log_obs, lengths, backend="torch").log_prob[0]
        total = inference.log_likelihood(net.decode_params, log_obs, lengths, backend="torch")[0]
        assert d.confidence <= 0.0
        assert d.confidence == pytest.approx(float(best - total) / run.x.shape[0], rel=1e-9, abs=1e-12)
    fake = {0: Decoded([], -0.5), 1: Decoded([], -0.1), 2: Decoded([], float("-inf")), 3: Decoded([], -0.3)}
    assert most_confident(fake, 0.5) == [1, 3] and most_confident(fake, 1.0) == [0, 1, 3]
    assert most_confident(fake, 0.01) == [1] and most_confident({0: Decoded([], float("-inf"))}, 1.0) == []
    # confidence_keep 0.5: the pass equals one over the labelled run and the two most confident
    start = _two_models(72)
    free = compile_network(grammar, start, entry_penalty=-3.0)
    conf = {k: decode_with_confidence(free, r.x) for k, r in enumerate(runs) if k > 0}
    top = most_confident(conf, 0.5)
    assert len(top) == 2
    kept, oracle = _two_models(72), _two_models(72)
    em = dict(variance_floor=0.0, min_variance=1e-6)  # a floor that does not depend on the runs
    semi_supervised_fit(kept, grammar, runs, n_iter=1, entry_penalty=-3.0, confidence_keep=0.5, **em)
    semi_supervised_fit(oracle, grammar, [runs[0]] + [runs[k] for k in top], n_iter=1, entry_penalty=-3.0, **em)
    _params_equal(kept, oracle)


def test_the_entry_penalty_of_the_free_network_discourages_entries_when_aligning():
    models = _two_models(90)
    x, _ = _three_segment_run(models, seed=91)
    grammar = parse_grammar("(a | b)+", models=["a", "b"])
    plain, zero, strict = ({n: new_stats(m) for n, m in models.items()} for _ in range(3))
    network_statistics(compile_network(grammar, models), models, x, None, plain)
    network_statistics(compile_network(grammar, models, entry_penalty=0.0), models, x, None, zero, penalties=True)
    for n in models:
        _stats_equal(zero[n], plain[n])
    network_statistics(compile_network(grammar, models, entry_penalty=-200.0), models, x, None, strict, penalties=True)
    visits = lambda st: sum(float(st[n].start.sum()) for n in models)  # noqa: E731
    assert visits(strict) < visits(plain) - 0.5


def test_pass_weights_and_the_new_options():
    assert pass_weights(0.2, None, 3) == [0.2, 0.2, 0.2] and pass_weights(0.5, 1.0, 1) == [0.5]
    assert pass_weights(0.0, 1.0, 5) == pytest.approx([0.0, 0.25, 0.5, 0.75, 1.0])
    SemiSupervisedConfig(unlabelled_weight=0.0, unlabelled_weight_end=1.0, pseudo_labels="sequence")
    for bad, match in (
        (dict(unlabelled_weight=-0.1), "unlabelled_weight"),
        (dict(unlabelled_weight_end=2.0), "unlabelled_weight_end"),
        (dict(pseudo_labels="hard"), "pseudo_labels"),
        (dict(confidence_keep=0.0), "confidence_keep"),
        (dict(entry_penalty=float("nan")), "entry_penalty"),
    ):
        with pytest.raises(ValueError, match=match):
            SemiSupervisedConfig(**bad)


def _weighted_stats(frames: np.ndarray, weights: np.ndarray, full: bool) -> dict:
    """Gaussian statistics (occupancy (N, 1), sum_x (N, 1, D), sum_xx (N, 1, D[, D])) of frames
    (F, D) with state weights (F, N)."""
    s2 = np.einsum("fn,fd,fe->nde", weights, frames, frames) if full else np.einsum("fn,fd->nd", weights, frames**2)
    return {
        "occupancy": torch.from_numpy(weights.sum(0)[:, None].copy()),
        "sum_x": torch.from_numpy((weights.T @ frames)[:, None].copy()),
        "sum_xx": torch.from_numpy(s2[:, None].copy()),
    }


@pytest.mark.parametrize("full", [False, True])
def test_the_variance_prior_shrinks_each_state_toward_the_pooled_within_state_variance(full):
    """Brute force (numpy weighted moments): after the prior's pseudo-statistics each state's
    mean is its weighted mean, its (co)variance ``(n S + w P) / (n + w)`` with ``P`` the pooled
    within-state (co)variance of every state of both models; a state with no frames and the
    weight 0 leave the statistics unchanged."""
    from types import SimpleNamespace

    from hmm2torch.recognition.semi_supervised import variance_prior_statistics

    rng = np.random.default_rng(5)
    frames = {n: rng.normal(size=(30, 3)) * rng.uniform(0.2, 2.0, 3) for n in ("a", "b")}
    weights = {"a": rng.uniform(size=(30, 3)), "b": rng.uniform(size=(30, 2))}
    weights["b"][:, 1] = 0.0  # a state with no frames
    stats = {n: SimpleNamespace(emission=_weighted_stats(frames[n], weights[n], full)) for n in frames}
    before = {n: {k: v.clone() for k, v in st.emission.items()} for n, st in stats.items()}
    assert variance_prior_statistics(stats, 0.0) is None
    for n in stats:
        for k in before[n]:
            assert torch.equal(stats[n].emission[k], before[n][k])
    moments = []  # (name, state, n, mean, covariance) by numpy
    for n in frames:
        for s in range(weights[n].shape[1]):
            w = weights[n][:, s]
            if w.sum() > 0:
                cov = np.cov(frames[n].T, aweights=w, bias=True)
                moments.append((n, s, w.sum(), np.average(frames[n], axis=0, weights=w), cov))
    pooled = sum(m[2] * m[4] for m in moments) / sum(m[2] for m in moments)
    prior = 7.0
    got = variance_prior_statistics(stats, prior)
    assert set(got) == {"a", "b"}
    for n in got:
        torch.testing.assert_close(
            got[n], torch.from_numpy(pooled if full else np.diag(pooled).copy()), rtol=1e-10, atol=1e-12
        )
    for n, s, occ, mean, cov in moments:
        em = stats[n].emission
        occ_new = float(em["occupancy"][s, 0])
        assert occ_new == pytest.approx(occ + prior, rel=1e-12)
        mean_new = em["sum_x"][s, 0].numpy() / occ_new
        np.testing.assert_allclose(mean_new, mean, rtol=1e-10, atol=1e-12)
        want = (occ * cov + prior * pooled) / (occ + prior)
        second = em["sum_xx"][s, 0].numpy() / occ_new
        if full:
            np.testing.assert_allclose(second - np.outer(mean_new, mean_new), want, rtol=1e-9, atol=1e-12)
        else:
            np.testing.assert_allclose(second - mean_new**2, np.diag(want), rtol=1e-9, atol=1e-12)
    for k in before["b"]:  # the state of b with no frames
        assert torch.equal(stats["b"].emission[k][1], before["b"][k][1])
    with pytest.raises(ValueError, match="variance_prior"):
        variance_prior_statistics(stats, -1.0)
    with pytest.raises(ValueError, match="Gaussian emission statistics"):
        variance_prior_statistics({"c": SimpleNamespace(emission={"occupancy": torch.ones(1, 1)})}, 1.0)


@pytest.mark.parametrize("full", [False, True])
def test_the_variance_prior_pooled_per_model_shrinks_each_state_toward_its_own_model(full):
    """``pool="model"``, brute force (numpy weighted moments): each state's variance becomes
    ``(n S + w P_m) / (n + w)`` with ``P_m`` the pooled within-state (co)variance of its own
    model's states only, its mean unchanged; a model whose states have no frames is untouched."""
    from types import SimpleNamespace

    from hmm2torch.recognition.semi_supervised import variance_prior_statistics

    rng = np.random.default_rng(6)
    frames = {n: rng.normal(size=(40, 3)) * rng.uniform(0.2, 3.0, 3) for n in ("a", "b", "c")}
    weights = {"a": rng.uniform(size=(40, 3)), "b": rng.uniform(size=(40, 2)), "c": np.zeros((40, 2))}
    stats = {n: SimpleNamespace(emission=_weighted_stats(frames[n], weights[n], full)) for n in frames}
    before_c = {k: v.clone() for k, v in stats["c"].emission.items()}
    prior = 5.0
    got = variance_prior_statistics(stats, prior, pool="model")
    assert set(got) == {"a", "b"}
    for n in ("a", "b"):
        moments = []
        for s in range(weights[n].shape[1]):
            w = weights[n][:, s]
            cov = np.cov(frames[n].T, aweights=w, bias=True)
            moments.append((s, w.sum(), np.average(frames[n], axis=0, weights=w), cov))
        pooled = sum(m[1] * m[3] for m in moments) / sum(m[1] for m in moments)
        torch.testing.assert_close(
            got[n], torch.from_numpy(pooled if full else np.diag(pooled).copy()), rtol=1e-10, atol=1e-12
        )
        em = stats[n].emission
        for s, occ, mean, cov in moments:
            occ_new = float(em["occupancy"][s, 0])
            assert occ_new == pytest.approx(occ + prior, rel=1e-12)
            mean_new = em["sum_x"][s, 0].numpy() / occ_new
            np.testing.assert_allclose(mean_new, mean, rtol=1e-10, atol=1e-12)
            want = (occ * cov + prior * pooled) / (occ + prior)
            second = em["sum_xx"][s, 0].numpy() / occ_new
            if full:
                np.testing.assert_allclose(second - np.outer(mean_new, mean_new), want, rtol=1e-9, atol=1e-12)
            else:
                np.testing.assert_allclose(second - mean_new**2, np.diag(want), rtol=1e-9, atol=1e-12)
    assert not torch.allclose(got["a"], got["b"])
    for k in before_c:
        assert torch.equal(stats["c"].emission[k], before_c[k])
    with pytest.raises(ValueError, match="variance_pool"):
        variance_prior_statistics(stats, prior, pool="state")


def test_a_huge_variance_prior_pooled_per_model_ties_one_variance_per_model():
    """``variance_pool="model"`` with a huge weight: one variance over each model's states,
    different between the models, the means the maximum-likelihood ones."""
    grammar = parse_grammar("a (b a)*", models=["a", "b"])
    runs = _runs(_two_models(100), seed=110, n_unlabelled=2)
    em = dict(variance_floor=0.0, min_variance=1e-6, unlabelled_weight=0.5)
    per_model, ml = _two_models(102), _two_models(102)
    semi_supervised_fit(per_model, grammar, runs, n_iter=1, variance_prior=1e12, variance_pool="model", **em)
    semi_supervised_fit(ml, grammar, runs, n_iter=1, **em)
    for n in per_model:
        v = per_model[n].emission.covariances.reshape(-1, 2)
        torch.testing.assert_close(v, v[:1].expand_as(v), rtol=1e-9, atol=1e-12)
        torch.testing.assert_close(per_model[n].emission.means, ml[n].emission.means, rtol=1e-9, atol=1e-12)
    va, vb = (per_model[n].emission.covariances.reshape(-1, 2)[0] for n in ("a", "b"))
    assert not torch.allclose(va, vb)
    for bad in (dict(variance_pool="state"),):
        with pytest.raises(ValueError, match="variance_pool"):
            SemiSupervisedConfig(**bad)
        with pytest.raises(ValueError, match="variance_pool"):
            semi_supervised_fit(_two_models(102), grammar, runs, n_iter=1, **bad)


def test_a_variance_prior_of_weight_zero_is_maximum_likelihood_and_a_huge_one_ties_the_variances():
    grammar = parse_grammar("a (b a)*", models=["a", "b"])
    runs = _runs(_two_models(100), seed=110, n_unlabelled=2)
    em = dict(variance_floor=0.0, min_variance=1e-6)
    plain, zero, tied = _two_models(102), _two_models(102), _two_models(102)
    semi_supervised_fit(plain, grammar, runs, n_iter=2, unlabelled_weight=0.5, **em)
    semi_supervised_fit(zero, grammar, runs, n_iter=2, unlabelled_weight=0.5, variance_prior=0.0, **em)
    _params_equal(zero, plain, rtol=0, atol=0)
    semi_supervised_fit(tied, grammar, runs, n_iter=1, unlabelled_weight=0.5, variance_prior=1e12, **em)
    ml = _two_models(102)
    semi_supervised_fit(ml, grammar, runs, n_iter=1, unlabelled_weight=0.5, **em)
    variances = torch.cat([tied[n].emission.covariances.reshape(-1, 2) for n in tied])
    torch.testing.assert_close(variances, variances[:1].expand_as(variances), rtol=1e-9, atol=1e-12)
    for n in tied:  # the means are the maximum-likelihood ones
        torch.testing.assert_close(tied[n].emission.means, ml[n].emission.means, rtol=1e-9, atol=1e-12)
    assert not torch.allclose(ml["a"].emission.covariances, tied["a"].emission.covariances)


def test_a_growing_confidence_share_is_one_pass_at_each_share():
    """``confidence_keep`` 0.5 -> ``confidence_keep_end`` 1 over two passes equals a pass keeping
    the most confident half, then a pass over every run."""
    grammar = parse_grammar("(a | b)+", models=["a", "b"])
    runs = _runs(_two_models(120), seed=130, n_unlabelled=4)
    em = dict(variance_floor=0.0, min_variance=1e-6, entry_penalty=-3.0)
    grown, steps = _two_models(122), _two_models(122)
    semi_supervised_fit(grown, grammar, runs, n_iter=2, confidence_keep=0.5, confidence_keep_end=1.0, **em)
    semi_supervised_fit(steps, grammar, runs, n_iter=1, confidence_keep=0.5, **em)
    semi_supervised_fit(steps, grammar, runs, n_iter=1, confidence_keep=1.0, **em)
    _params_equal(grown, steps)
    half = _two_models(122)
    semi_supervised_fit(half, grammar, runs, n_iter=2, confidence_keep=0.5, **em)
    with pytest.raises(AssertionError):
        _params_equal(half, steps)
    for bad, match in (
        (dict(confidence_keep_end=0.0), "confidence_keep_end"),
        (dict(variance_prior=-1.0), "variance_prior"),
    ):
        with pytest.raises(ValueError, match=match):
            SemiSupervisedConfig(**bad)
        with pytest.raises(ValueError, match=match):
            semi_supervised_fit(_two_models(122), grammar, runs, n_iter=1, **bad)


@pytest.mark.parametrize("full", [False, True])
def test_tied_means_are_the_pooled_state_means_and_each_variance_its_scatter_about_them(full):
    """Brute force (numpy weighted moments, two components per state): in the tied columns
    every component of state k of both models gets the occupancy-weighted mean of state k over
    the models and components, and the M-step's (co)variance (``sum_xx / n - mean mean'``) is
    the component's own weighted scatter about that mean; the other columns, a model outside
    the group and a state without frames keep their own statistics."""
    from types import SimpleNamespace

    from hmm2torch.recognition.semi_supervised import tie_mean_statistics

    rng = np.random.default_rng(8)
    F, N, M, D = 50, 3, 2, 3
    frames = {n: rng.normal(size=(F, D)) * rng.uniform(0.3, 2.0, D) + rng.normal(size=D) for n in "abc"}
    weights = {n: rng.uniform(size=(F, N, M)) for n in "abc"}
    weights["b"][:, 2] = 0.0  # state 2 of b has no frames: a's state 2 alone sets the tied mean

    def stats_of(x, w):
        s2 = np.einsum("fnm,fd,fe->nmde", w, x, x) if full else np.einsum("fnm,fd->nmd", w, x * x)
        return {
            "occupancy": torch.from_numpy(w.sum(0)),
            "sum_x": torch.from_numpy(np.einsum("fnm,fd->nmd", w, x)),
            "sum_xx": torch.from_numpy(s2),
        }

    stats = {n: SimpleNamespace(emission=stats_of(frames[n], weights[n])) for n in "abc"}
    before = {n: {k: v.clone() for k, v in st.emission.items()} for n, st in stats.items()}
    cols = [0, 2]
    got = tie_mean_statistics(stats, [(["a", "b"], cols)])
    want_mean = np.stack(
        [
            sum(np.einsum("fm,fd->d", weights[n][:, k], frames[n])[cols] for n in "ab")
            / sum(weights[n][:, k].sum() for n in "ab")
            for k in range(N)
        ]
    )
    np.testing.assert_allclose(got["a"].numpy(), want_mean, rtol=1e-12, atol=1e-12)
    for n in "ab":
        em = stats[n].emission
        for k in range(N):
            for m in range(M):
                w = weights[n][:, k, m]
                if w.sum() == 0:
                    for key in em:
                        assert torch.equal(em[key][k, m], before[n][key][k, m])
                    continue
                own = np.average(frames[n], axis=0, weights=w)
                mean = own.copy()
                mean[cols] = want_mean[k]
                occ = float(em["occupancy"][k, m])
                np.testing.assert_allclose(em["sum_x"][k, m].numpy() / occ, mean, rtol=1e-10, atol=1e-12)
                scatter = np.einsum("f,fd,fe->de", w, frames[n] - mean, frames[n] - mean) / w.sum()
                second = em["sum_xx"][k, m].numpy() / occ
                if full:
                    np.testing.assert_allclose(second - np.outer(mean, mean), scatter, rtol=1e-9, atol=1e-11)
                else:
                    np.testing.assert_allclose(second - mean * mean, np.diag(scatter), rtol=1e-9, atol=1e-11)
        torch.testing.assert_close(em["sum_x"][..., 1], before[n]["sum_x"][..., 1], rtol=0, atol=0)
    for key in before["c"]:
        assert torch.equal(stats["c"].emission[key], before["c"][key])
    with pytest.raises(ValueError, match="number of states"):
        stats["d"] = SimpleNamespace(emission=stats_of(frames["a"], weights["a"][:, :2]))
        tie_mean_statistics(stats, [(["a", "d"], [0])])
    with pytest.raises(ValueError, match="out of range"):
        tie_mean_statistics(stats, [(["a", "b"], [D])])


def test_tied_means_in_the_passes_and_their_checks():
    """``tied_means`` in ``semi_supervised_fit``: the two models' state means are equal in the
    tied column after the passes and differ in the other; none tied is bit for bit the default;
    bad groups are refused (config and fit)."""
    grammar = parse_grammar("a (b a)*", models=["a", "b"])
    pair = lambda seed: {"a": _model(3, 2, seed=seed), "b": _model(3, 2, seed=seed + 1)}  # noqa: E731
    runs = _runs(pair(120), seed=130, n_unlabelled=2)
    em = dict(variance_floor=0.0, min_variance=1e-6, unlabelled_weight=0.5)
    tied, plain, default = pair(122), pair(122), pair(122)
    semi_supervised_fit(tied, grammar, runs, n_iter=2, tied_means=[(["a", "b"], [1])], **em)
    semi_supervised_fit(plain, grammar, runs, n_iter=2, tied_means=[], **em)
    semi_supervised_fit(default, grammar, runs, n_iter=2, **em)
    _params_equal(plain, default, rtol=0, atol=0)
    ma, mb = tied["a"].emission.means, tied["b"].emission.means  # (N, 1, 2)
    torch.testing.assert_close(ma[..., 1], mb[..., 1], rtol=1e-12, atol=1e-12)
    assert not torch.allclose(ma[..., 0], mb[..., 0])
    assert not torch.allclose(tied["a"].emission.means, plain["a"].emission.means)
    with pytest.raises(ValueError, match="not place models"):
        semi_supervised_fit(pair(122), grammar, runs, n_iter=1, tied_means=[(["a", "z"], [0])], **em)
    with pytest.raises(ValueError, match="number of states"):
        semi_supervised_fit(_two_models(122), grammar, runs, n_iter=1, tied_means=[(["a", "b"], [0])], **em)
    for bad, match in (
        ([{"models": ["a"], "features": ["x"]}], r"tie_means\[0\].models"),
        ([{"models": ["a", "b"], "features": []}], r"tie_means\[0\].features"),
        ([{"models": ["a", "b"], "features": ["x"]}, {"models": ["b", "c"], "features": ["x"]}], "earlier group"),
    ):
        with pytest.raises(ValueError, match=match):
            SemiSupervisedConfig(tie_means=bad)
    assert SemiSupervisedConfig(tie_means=[{"models": ["a", "b"], "features": ["x"]}]).tie_means
