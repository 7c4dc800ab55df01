"""Lattice-free MMI for recognition networks: the composite as a function of its members
(against the compiled network and the embedded counts), the objective against brute-force
path enumeration and finite differences, boost, structural zeros, the Lightning fit."""

import itertools
import math

import numpy as np
import pytest
import torch

from hmm2torch.corpora.core import Segment
from hmm2torch.inference import log_likelihood
from hmm2torch.recognition import compile_network, parse_grammar, sequence_grammar
from hmm2torch.recognition.grammar import sequence_log_prob
from hmm2torch.recognition.discriminative import (
    MemberLayout,
    NetworkObjective,
    composite_log_obs,
    composite_log_params,
    composite_log_params_many,
    composite_map,
    frame_reference,
    member_flat_log_params,
    member_log_obs,
)
from hmm2torch.recognition.discriminative_lightning import (
    DiscriminativeConfig,
    discriminative_fit,
    fine_tune_place_models,
    make_runs,
)
from hmm2torch.recognition.embedded import embedded_statistics
from hmm2torch.training.build import build_emission, build_model
from hmm2torch.training.em import new_stats


def _model(n, mean, seed):
    em = build_emission(n, 1, seed=seed)
    m = build_model(em, n, end="exit")
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        em.means.copy_(mean + 0.5 * torch.randn(em.means.shape, generator=g, dtype=torch.float64))
        for p in (m.trans1_logits, m.trans2_logits, m.exit1_logits, m.exit2_logits):
            p.add_(0.5 * torch.randn(p.shape, generator=g, dtype=torch.float64))
    return m


def _members():
    return {"a": _model(2, 0.0, 1), "b": _model(1, 1.5, 2)}


GRAMMAR = "a (b a)* b?"


def _runs(members, n_runs=4, seed=5):
    """Runs sampled around the members' means: label sequences a b a [b], frame references."""
    g = torch.Generator().manual_seed(seed)
    items = []
    for k in range(n_runs):
        labels = ["a", "b", "a"] if k % 2 else ["a", "b", "a", "b"]
        lens = [3 + k % 2, 2, 3, 2][: len(labels)]
        xs, segs, t = [], [], 0
        for lab, L in zip(labels, lens):
            mu = members[lab].emission.means.detach()[:, 0, :]
            st = torch.linspace(0, mu.shape[0] - 1e-6, L).long()
            xs.append(mu[st] + 0.3 * torch.randn(L, 1, generator=g, dtype=torch.float64))
            segs.append(Segment(t, t + L, lab))
            t += L
        items.append((torch.cat(xs), labels, segs))
    return items


@pytest.mark.parametrize("text", [GRAMMAR, None])
def test_composite_parameters_equal_the_compiled_network(text):
    ms = _members()
    grammar = parse_grammar(text) if text else sequence_grammar(["a", "b", "a", "b"])
    net = compile_network(grammar, ms)
    layout = MemberLayout.of(ms)
    got = composite_log_params(composite_map(net, ms, layout), member_flat_log_params(ms, layout))
    want = net.model.log_params()
    for name, a, b in zip(got._fields[:5], got[:5], want[:5]):
        a, b = a.detach(), b.detach()
        assert torch.equal(torch.isfinite(a), torch.isfinite(b)), name
        torch.testing.assert_close(a[torch.isfinite(a)], b[torch.isfinite(b)], rtol=0, atol=1e-12, msg=name)


def test_packed_composite_parameters_equal_one_network_at_a_time():
    """One gather over several networks' packed plans: the same tables as each network alone,
    and the same gradient reaching the member vector."""
    ms = _members()
    layout = MemberLayout.of(ms)
    nets = [compile_network(parse_grammar(GRAMMAR), ms)] + [
        compile_network(sequence_grammar(seq), ms) for seq in (["a", "b", "a"], ["a"], ["b", "a", "b"])
    ]
    maps = [composite_map(net, ms, layout) for net in nets]
    flat = member_flat_log_params(ms, layout).detach()
    grads = []
    for together in (True, False):
        w = torch.Generator().manual_seed(3)
        f = flat.clone().requires_grad_(True)
        got = composite_log_params_many(maps, f) if together else [composite_log_params(cm, f) for cm in maps]
        tot = 0.0
        for p in got:
            for t in p[:5]:
                fin = torch.isfinite(t)
                tot = tot + (torch.where(fin, t, 0.0) * torch.rand(t.shape, generator=w, dtype=t.dtype)).sum()
        tot.backward()
        grads.append((got, f.grad))
    (many, g_many), (one, g_one) = grads
    for a_p, b_p in zip(many, one):
        for name, a, b in zip(a_p._fields[:5], a_p[:5], b_p[:5]):
            assert a.shape == b.shape, name
            assert torch.equal(torch.isfinite(a), torch.isfinite(b)), name
            torch.testing.assert_close(a.detach(), b.detach(), rtol=1e-12, atol=1e-12, msg=name)
    torch.testing.assert_close(g_many, g_one, rtol=1e-12, atol=1e-12)


def test_member_gradients_are_the_routed_expected_counts():
    """d log p(x | reference) / d member log-parameter = the count embedded training routes to
    it; d / d member log-density = the summed state posteriors of its composite copies."""
    ms = _members()
    x, labels, _ = _runs(ms)[0]
    stats = {n: new_stats(m) for n, m in ms.items()}
    embedded_statistics(ms, x, labels, stats)
    layout = MemberLayout.of(ms)
    net = compile_network(sequence_grammar(labels), ms)
    cmap = composite_map(net, ms, layout)
    flat = member_flat_log_params(ms, layout).detach().requires_grad_(True)
    obs = member_log_obs(ms, layout, x[None]).detach().requires_grad_(True)
    ll = log_likelihood(composite_log_params(cmap, flat), composite_log_obs(cmap, obs), torch.tensor([x.shape[0]]))
    ll.sum().backward()
    gamma = net.model.posteriors(x[None], torch.tensor([x.shape[0]])).state_posteriors[0]
    for m, name in enumerate(layout.names):
        b, n, k = layout.base[m], layout.n[m], layout.k[m]
        st, gr = stats[name], flat.grad
        blocks = [st.start, st.trans1.reshape(-1), st.trans2.reshape(-1), st.end1, st.end2.reshape(-1)]
        sizes = [n, n * n, k, n, n * n]
        off = b
        for want, size in zip(blocks, sizes):
            if want.numel() == size:  # end2 statistics live on the member's pairs
                torch.testing.assert_close(gr[off : off + size], want.double(), rtol=1e-9, atol=1e-10)
            off += size
        cols = slice(layout.state_base[m], layout.state_base[m] + n)
        per_state = torch.zeros(x.shape[0], n, dtype=torch.float64)
        sel = net.model_of_state == net.labels.index(name)
        per_state.index_add_(1, net.local_state[sel], gamma[:, sel])
        torch.testing.assert_close(obs.grad[0, :, cols], per_state, rtol=1e-9, atol=1e-10)


def _dense_brute(params, log_obs, boost_mask=None, boost=0.0):
    """log sum over all composite state paths (B = 1) of start * trans1 * trans2 ... * end *
    densities, each frame in ``boost_mask[t, state]`` weighted by exp(boost)."""
    T, N = log_obs.shape
    s = params.structure
    t2 = torch.full((N, N, N), -math.inf, dtype=torch.float64)
    t2[s.triples[:, 0], s.triples[:, 1], s.triples[:, 2]] = params.log_trans2.detach()
    lo = log_obs.detach() + (boost * boost_mask if boost_mask is not None else 0.0)
    terms = []
    for path in itertools.product(range(N), repeat=T):
        v = params.log_start[path[0]] + lo[0, path[0]]
        if T == 1:
            v = v + params.log_end1[path[0]]
        else:
            v = v + params.log_trans1[path[0], path[1]] + lo[1, path[1]]
            for t in range(2, T):
                v = v + t2[path[t - 2], path[t - 1], path[t]] + lo[t, path[t]]
            v = v + params.log_end2[path[-2], path[-1]]
        terms.append(v.detach())
    return torch.logsumexp(torch.stack(terms), 0).item()


@pytest.mark.parametrize("boost", [0.0, 0.7])
def test_terms_equal_brute_force_paths_and_numerator_below_denominator(boost):
    ms = _members()
    items = [(x[:5], labels[:2], [s for s in segs if s.start < 5]) for x, labels, segs in _runs(ms)[:2]]
    runs = make_runs(items, list(ms))
    obj = NetworkObjective(ms, parse_grammar(GRAMMAR), runs)
    with torch.no_grad():
        terms = obj.terms(ms, runs, boost=boost)
        flat = member_flat_log_params(ms, obj.layout)
        for b, run in enumerate(runs):
            obs = member_log_obs(ms, obj.layout, run.x)
            for cmap, got, boosted in (
                (obj.numerator_map(ms, run.labels), terms.numerator[b], False),
                (obj.denominator, terms.denominator[b], True),
            ):
                mask = None
                if boosted:
                    ref = run.frame_ref[:, None]
                    mask = ((cmap.state_model[None, :] != ref) & (ref >= 0)).double()
                want = _dense_brute(composite_log_params(cmap, flat), composite_log_obs(cmap, obs), mask, boost)
                if not boosted:  # the numerator is the joint p(x, reference): + log P(reference | grammar)
                    want += sequence_log_prob(obj.grammar, run.labels)
                assert float(got) == pytest.approx(want, abs=1e-9)
        assert bool((terms.numerator <= terms.denominator + 1e-12).all())
        assert bool((terms.mmi <= 0).all())
        # boost 0: the plain denominator is the compiled grammar network's log-likelihood
        if boost == 0:
            net = compile_network(parse_grammar(GRAMMAR), ms)
            for b, run in enumerate(runs):
                ll = net.model.log_likelihood(run.x[None], torch.tensor([run.x.shape[0]]))
                assert float(terms.denominator[b]) == pytest.approx(float(ll), abs=1e-10)


def test_objective_gradient_equals_finite_differences():
    ms = _members()
    runs = make_runs(_runs(ms, n_runs=2), list(ms))
    obj = NetworkObjective(ms, parse_grammar(GRAMMAR), runs)

    def objective():
        t = obj.terms(ms, runs, boost=0.4)
        return t.mmi.sum() + 0.3 * t.numerator.sum()

    params = [ms["a"].trans2_logits, ms["a"].exit2_logits, ms["b"].trans1_logits, ms["a"].emission.means]
    params += [ms["b"].emission.log_var, ms["a"].start_logits]
    for p in params:
        p.grad = None
    objective().backward()
    eps = 1e-6
    for p in params:
        flat = p.data.view(-1)
        for i in range(min(flat.numel(), 3)):
            old = float(flat[i])
            with torch.no_grad():
                flat[i] = old + eps
                up = float(objective())
                flat[i] = old - eps
                down = float(objective())
                flat[i] = old
            assert float(p.grad.view(-1)[i]) == pytest.approx((up - down) / (2 * eps), rel=1e-5, abs=1e-7)


def test_frame_reference_marks_uncovered_and_unknown_frames():
    ref = frame_reference([Segment(0, 2, "a"), Segment(3, 5, "zzz")], 6, ["a", "b"])
    assert ref.tolist() == [0, 0, -1, -1, -1, -1]


def test_fit_keeps_structural_zeros_restores_the_best_epoch_and_checkpoints(tmp_path):
    ms = _members()
    items = _runs(ms, n_runs=6)
    train, val = make_runs(items[:4], list(ms)), make_runs(items[4:], list(ms))
    zeros = {n: (m.transition_probs().trans2 == 0, m.transition_probs().trans1 == 0) for n, m in ms.items()}
    triples = compile_network(parse_grammar(GRAMMAR), ms).n_triples
    cfg = DiscriminativeConfig(
        enabled=True, objective="bmmi", boost=0.5, ml_weight=0.1, epochs=3, batch_runs=2, lr=0.05
    )
    res = discriminative_fit(ms, parse_grammar(GRAMMAR), train, val, cfg, checkpoint_dir=str(tmp_path / "ck"))
    assert len(res.val_objective) == 4 and len(res.train_mmi) == 4 and math.isnan(res.train_mmi[0])
    assert res.best_epoch == int(np.argmax(res.val_objective))
    assert (tmp_path / "ck" / "last.ckpt").is_file() and (tmp_path / "ck" / "epoch000.ckpt").is_file()
    for n, m in ms.items():
        tp = m.transition_probs()
        assert bool((tp.trans2[zeros[n][0]] == 0).all()) and bool((tp.trans1[zeros[n][1]] == 0).all())
    assert compile_network(parse_grammar(GRAMMAR), ms).n_triples == triples
    # the members hold the best epoch: its validation objective is measured again
    from hmm2torch.recognition.discriminative_lightning import DiscriminativeModule

    again = DiscriminativeModule(ms, parse_grammar(GRAMMAR), train, val, cfg).evaluate(val)
    assert again == pytest.approx(res.val_objective[res.best_epoch], rel=1e-10)


def test_training_steps_raise_the_training_objective():
    ms = _members()
    items = _runs(ms, n_runs=4)
    runs = make_runs(items, list(ms))
    g = parse_grammar(GRAMMAR)
    cfg = DiscriminativeConfig(enabled=True, objective="mmi", epochs=4, batch_runs=4, lr=0.05, patience=0)
    from hmm2torch.recognition.discriminative_lightning import DiscriminativeModule

    before = DiscriminativeModule(ms, g, runs, runs, cfg).evaluate(runs)
    res = discriminative_fit(ms, g, runs, runs, cfg)
    assert res.val_objective[0] == pytest.approx(before)
    assert max(res.val_objective[1:]) > before


def test_the_option_is_off_by_default_and_checks_its_keys():
    ms = _members()
    state = {n: {k: v.clone() for k, v in m.state_dict().items()} for n, m in ms.items()}
    items = [(x, segs) for x, _, segs in _runs(ms, n_runs=2)]
    assert fine_tune_place_models(ms, parse_grammar(GRAMMAR), items, [], None) is None
    assert fine_tune_place_models(ms, parse_grammar(GRAMMAR), items, [], {"enabled": False, "lr": 1.0}) is None
    for n, m in ms.items():
        for k, v in m.state_dict().items():
            assert torch.equal(v, state[n][k])
    with pytest.raises(ValueError, match="unknown key"):
        DiscriminativeConfig.from_mapping({"enabled": True, "learning_rate": 0.1})
    with pytest.raises(ValueError, match="objective"):
        DiscriminativeConfig.from_mapping({"objective": "mpe"})
    with pytest.raises(ValueError, match="boost"):
        DiscriminativeConfig.from_mapping({"objective": "mmi", "boost": 0.5})
    with pytest.raises(ValueError, match="params"):
        DiscriminativeConfig.from_mapping({"params": "means"})


def test_batched_numerators_equal_one_call_per_run():
    """The block-diagonal union of the runs' numerator networks gives each run's own
    log-likelihood and the same member gradients, without NaN."""
    ms = _members()
    runs = make_runs(_runs(ms, n_runs=4), list(ms))
    grads = []
    for batched in (True, False):
        obj = NetworkObjective(ms, parse_grammar(GRAMMAR), runs, batch_numerators=batched)
        for m in ms.values():
            m.zero_grad()
        t = obj.terms(ms, runs)
        t.numerator.sum().backward()
        grads.append(([p.grad.clone() for m in ms.values() for p in m.parameters()], t.numerator.detach()))
    torch.testing.assert_close(grads[0][1], grads[1][1], rtol=1e-12, atol=1e-12)
    for a, b in zip(grads[0][0], grads[1][0]):
        assert not bool(torch.isnan(a).any())
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12)


@pytest.mark.slow
def test_the_recognition_job_fine_tunes_with_the_option(tmp_path):
    import json

    from recognition_helpers import recognize_cfg

    from hmm2torch.experiments.recognize import run

    cfg = recognize_cfg(
        tmp_path,
        [
            "experiment=indoor",
            "corpus.n_train=4",
            "corpus.n_test=1",
            "validation.n_runs=1",
            "em.n_iter=2",
            "em.embedded_iter=0",
            "recognition.discriminative.enabled=true",
            "recognition.discriminative.objective=bmmi",
            "recognition.discriminative.boost=0.5",
            "recognition.discriminative.epochs=1",
            "recognition.discriminative.batch_runs=3",
        ],
    )
    res = run(cfg)
    for track in ("left", "right"):
        hist = json.loads((tmp_path / f"discriminative_{track}.json").read_text())
        assert len(hist["val_objective"]) == 2 and hist["best_epoch"] in (0, 1)
        assert all(v <= 0 for v in hist["val_objective"])
        assert (tmp_path / "checkpoints" / track / "mmi" / "last.ckpt").is_file()
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ev = EventAccumulator(str(next((tmp_path / "tensorboard").rglob("events*")).parent))
    ev.Reload()
    tags = set(ev.Tags()["scalars"])
    assert {"train/mmi/numerator/left", "train/mmi/denominator/left", "val/mmi/objective/right"} <= tags
    assert res.table.totals["seen"] > 0


@pytest.mark.parametrize("which", ["transitions", "emissions"])
def test_a_parameter_subset_trains_only_that_subset(which):
    ms = _members()
    runs = make_runs(_runs(ms, n_runs=2), list(ms))
    before = {(n, k): v.clone() for n, m in ms.items() for k, v in m.named_parameters()}
    cfg = DiscriminativeConfig(enabled=True, params=which, epochs=1, batch_runs=2, lr=0.05, patience=0)
    discriminative_fit(ms, parse_grammar(GRAMMAR), runs, runs, cfg)
    changed = {key for key, v in before.items() if not torch.equal(v, dict(ms[key[0]].named_parameters())[key[1]])}
    assert changed, "nothing trained"
    assert all(k.startswith("emission.") == (which == "emissions") for _, k in changed)


def test_fit_resumes_from_a_checkpoint_as_if_never_stopped(tmp_path):
    """3 epochs in one go against 1 epoch, then ``ckpt_path`` = that epoch's checkpoint with
    fresh copies of the starting members: the same members, history and best epoch."""
    import copy

    start = _members()
    items = _runs(start, n_runs=6)
    names = list(start)
    train, val = make_runs(items[:4], names), make_runs(items[4:], names)
    g = parse_grammar(GRAMMAR)
    cfg = DiscriminativeConfig(enabled=True, objective="bmmi", boost=0.5, epochs=3, batch_runs=2, lr=0.05, patience=0)
    whole = copy.deepcopy(start)
    res_whole = discriminative_fit(whole, g, train, val, cfg, checkpoint_dir=str(tmp_path / "a"))
    first = copy.deepcopy(start)
    one = DiscriminativeConfig(**{**cfg.__dict__, "epochs": 1})
    discriminative_fit(first, g, train, val, one, checkpoint_dir=str(tmp_path / "b"))
    resumed = copy.deepcopy(start)
    res = discriminative_fit(
        resumed, g, train, val, cfg, checkpoint_dir=str(tmp_path / "c"), ckpt_path=str(tmp_path / "b" / "epoch000.ckpt")
    )
    assert res.best_epoch == res_whole.best_epoch
    assert res.val_objective == pytest.approx(res_whole.val_objective, rel=1e-10)
    assert res.train_mmi[1:] == pytest.approx(res_whole.train_mmi[1:], rel=1e-10)
    for n in names:
        for (k, a), b in zip(resumed[n].state_dict().items(), whole[n].state_dict().values()):
            torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12, msg=f"{n}.{k}")
    assert (tmp_path / "c" / "epoch002.ckpt").is_file() and not (tmp_path / "c" / "epoch000.ckpt").exists()
