"""Hybrid training on tiny synthetic runs: forced alignment, transition EM with the network
fixed, frame-level Lightning training, MMI / ML through the torch recursion, composite
networks, batched decoding, checkpoints."""

import math

import pytest
import torch
from torch import nn

from hmm2torch.neural import NeuralEmission, build_neural_emission
from hmm2torch.training.hybrid import (
    Seg,
    SequenceTarget,
    align,
    build_hybrid_models,
    chunk_runs,
    fit_transitions,
    frame_train,
    sequence_train,
    split_runs,
    state_counts,
    uniform_alignment,
)


def _runs(n=3, T=120, seed=0, D=2):
    g = torch.Generator().manual_seed(seed)
    runs = []
    for _ in range(n):
        segs, xs, t, lab = [], [], 0, 0
        while t < T:
            L = min(int(torch.randint(3, 12, (1,), generator=g)), T - t)
            segs.append(Seg(t, t + L, "ab"[lab]))
            xs.append(torch.randn(L, D, generator=g, dtype=torch.float64) * 0.6 + (1.5 if lab else -1.5))
            t, lab = t + L, 1 - lab
        runs.append((torch.cat(xs), segs))
    return runs


def _oracle_emission(n_states):
    """Input = one-hot of the true state; a fixed linear network reads it off."""
    lin = nn.Linear(n_states, n_states)
    with torch.no_grad():
        lin.weight.copy_(20 * torch.eye(n_states))
        lin.bias.zero_()
    return NeuralEmission(nn.Sequential(nn.Flatten(-2), lin), n_states, n_states)


def test_align_recovers_the_true_states():
    em = _oracle_emission(4)
    hm = build_hybrid_models(em, ["a", "b"], 2)
    truth = torch.tensor([0, 0, 1, 1, 1, 2, 3, 3, 0, 1])
    x = nn.functional.one_hot(truth, 4).double()
    segs = [Seg(0, 5, "a"), Seg(5, 8, "b"), Seg(8, 10, "a")]
    assert torch.equal(align(hm, [(x, segs)])[0], truth)
    # a segment shorter than its chain is spread evenly
    short = align(hm, [(x[:1], [Seg(0, 1, "a")])])[0]
    assert short.tolist() == [0]
    assert uniform_alignment(hm, [(x, segs)])[0].tolist() == [0, 0, 0, 1, 1, 2, 2, 3, 0, 1]
    assert state_counts(hm, [truth]).tolist() == [3.0, 4.0, 1.0, 2.0]


def test_fit_transitions_is_monotone_and_keeps_the_network():
    runs = _runs()
    em = build_neural_emission(4, 2, hidden=8, layers=1, seed=0).eval()
    em.fit_normalization(torch.cat([x for x, _ in runs]))
    hm = build_hybrid_models(em, ["a", "b"], 2)
    before = {k: v.clone() for k, v in em.state_dict().items()}
    hist = fit_transitions(hm, runs, n_iter=4)
    for lab, h in hist.items():
        assert len(h) == 4 and all(b >= a - 1e-6 * abs(a) for a, b in zip(h, h[1:])), (lab, h)
    assert all(torch.equal(v, em.state_dict()[k]) for k, v in before.items())
    assert float(hm.models["a"].trans2.sum()) > 0


def test_frame_train_learns_and_logs(tmp_path):
    runs = _runs(n=4)
    tr, va = split_runs(runs, 0.25)
    assert len(tr) == 3 and len(va) == 1
    em = build_neural_emission(2, 2, hidden=16, layers=1, seed=0)
    hm = build_hybrid_models(em, ["a", "b"], 1)
    hist = frame_train(
        hm, tr, va, n_rounds=2, max_epochs=4, patience=2, lr=1e-2, chunk=32, log_dir=str(tmp_path), seed=0
    )
    assert len(hist) == 2 and hist[0]["best_epoch"] >= 0
    x, segs = va[0]
    y = uniform_alignment(hm, [(x, segs)])[0]
    acc = float((em.log_prob(x).argmax(-1) == y).double().mean())
    assert acc > 0.9
    assert any(p.name.startswith("events") for p in tmp_path.rglob("*"))


def test_split_runs_in_time():
    runs = _runs(n=1, T=50)
    tr, va = split_runs(runs, 0.2)
    assert tr[0][0].shape[0] == 40 and va[0][0].shape[0] == 10
    assert tr[0][1][-1].end == 40 and va[0][1][0].start == 0
    with pytest.raises(ValueError, match="fraction"):
        split_runs(runs, 1.5)


def _targets(hm, runs):
    from hmm2torch.recognition.grammar import parse_grammar, sequence_grammar
    from hmm2torch.recognition.network import compile_network
    from hmm2torch.recognition.embedded import label_sequence

    out = []
    for x, segs in chunk_runs(runs, 40):
        net = compile_network(sequence_grammar(label_sequence(segs)), hm.models)
        out.append(SequenceTarget(x, net.model.log_params(), hm.composite_index(net)))
    den = compile_network(parse_grammar("(a b)+ a?|(b a)+ b?", models=["a", "b"]), hm.models)
    return out, den


@pytest.mark.parametrize("objective", ["mmi", "ml"])
def test_sequence_training_improves_its_objective(objective):
    runs = _runs(n=2, T=80)
    em = build_neural_emission(4, 2, hidden=8, layers=1, dropout=0.0, seed=1)
    em.fit_normalization(torch.cat([x for x, _ in runs]))
    hm = build_hybrid_models(em, ["a", "b"], 2)
    targets, den = _targets(hm, runs)
    assert len(targets) >= 3
    hist = sequence_train(
        em,
        targets,
        den.model.log_params(),
        hm.composite_index(den),
        objective=objective,
        n_epochs=6,
        lr=1e-2,
        batch_size=4,
    )
    key = "mmi_per_frame" if objective == "mmi" else "numerator_per_frame"
    assert hist[-1][key] > hist[0][key]
    # (the numerator's linear network carries edge weights 1, so the MMI term is log P(labels | x)
    # up to the grammar's log-probability of the label sequence, a constant of the network)
    assert all(math.isfinite(h[key]) for h in hist)
    with pytest.raises(ValueError, match="denominator"):
        sequence_train(em, targets, objective="mmi")


def test_composite_network_batched_decoding_and_checkpoint(tmp_path):
    from hmm2torch.recognition.grammar import parse_grammar
    from hmm2torch.recognition.hybrid import decode_runs, load_hybrid, save_hybrid
    from hmm2torch.recognition.network import compile_network

    runs = _runs(n=3, T=60)
    em = build_neural_emission(4, 2, hidden=8, layers=1, context=(1, 2), seed=0)
    hm = build_hybrid_models(em, ["a", "b"], 2)
    frame_train(hm, runs[:2], None, n_rounds=1, max_epochs=3, lr=1e-2)
    g = parse_grammar("(a b)+ a?|(b a)+ b?", models=["a", "b"])
    net = compile_network(g, hm.models, entry_penalty=-1.0)
    x = runs[2][0][None]
    concat = net.model.emission.log_prob(x)  # the members' views, concatenated
    hm.attach(net)
    assert torch.allclose(net.model.emission.log_prob(x), concat)
    xs = [runs[2][0], runs[0][0][:37], runs[1][0][:5]]
    batched = decode_runs(net, xs, em, batch_size=3)
    alone = [decode_runs(net, [x1], em)[0] for x1 in xs]
    assert [[tuple(s[:3]) for s in r] for r in batched] == [[tuple(s[:3]) for s in r] for r in alone]
    path = save_hybrid(tmp_path / "h.pt", hm, g)
    hm2, g2 = load_hybrid(path)
    net2 = hm2.attach(compile_network(g2, hm2.models, entry_penalty=-1.0))
    again = decode_runs(net2, xs, hm2.shared, batch_size=3)
    assert [[tuple(s[:3]) for s in r] for r in again] == [[tuple(s[:3]) for s in r] for r in batched]
    # a recogniser chosen as the network times a forest: the checkpoint holds the network alone
    em.scale = 2.0
    product = save_hybrid(tmp_path / "p.pt", hm, g, extra={"expert_weight": 4.0})
    with pytest.raises(ValueError, match=r"p\.pt: .*expert_weight 4\.0"):
        load_hybrid(product)
    alone, _ = load_hybrid(product, network_only=True)
    assert alone.shared.scale == 2.0
    assert torch.allclose(alone.shared.log_prob(x), em.log_prob(x).detach(), atol=1e-12)
    em.scale = 1.0
    with pytest.raises(ValueError, match="path"):
        torch.save({"format": "other"}, tmp_path / "bad.pt")
        load_hybrid(tmp_path / "bad.pt")


def test_frame_train_fits_every_ensemble_member():
    runs = _runs(n=4)
    tr, va = split_runs(runs, 0.25)
    em = build_neural_emission(2, 2, network="ensemble", members=2, member="mlp", hidden=16, layers=1, seed=0)
    hm = build_hybrid_models(em, ["a", "b"], 1)
    frame_train(hm, tr, va, n_rounds=1, max_epochs=15, patience=15, lr=1e-2, chunk=16, batch_size=4, seed=0)
    x, segs = va[0]
    y = uniform_alignment(hm, [(x, segs)])[0]
    with torch.no_grad():
        members = em.member_logits(x[None])[:, 0]
    for m in members:  # each member is trained by its own cross-entropy
        assert float((m.argmax(-1) == y).double().mean()) > 0.9


def _labelled_targets(hm, runs):
    from hmm2torch.recognition.embedded import label_sequence
    from hmm2torch.recognition.grammar import parse_grammar, sequence_grammar
    from hmm2torch.recognition.network import compile_network

    out = []
    for x, segs in chunk_runs(runs, 40):
        net = compile_network(sequence_grammar(label_sequence(segs)), hm.models)
        lab = torch.full((x.shape[0],), -1, dtype=torch.long)
        for s in segs[1:]:  # the first segment stays unlabelled: -1 frames are neither boosted nor scored
            lab[s.start : s.end] = hm.labels.index(s.label)
        out.append(SequenceTarget(x, net.model.log_params(), hm.composite_index(net), lab))
    den = compile_network(parse_grammar("(a b)+ a?|(b a)+ b?", models=["a", "b"]), hm.models)
    return out, den


def test_boosted_denominator_and_frame_term_equal_their_direct_values():
    """lr 0, one batch: the history's denominator is log p(x | free grammar) with the densities
    of the frames' wrong-label states raised by the boost, and the frame term is the mean
    label log-posterior of the labelled frames (the label's states' posteriors summed), both
    recomputed here from the emission alone."""
    from hmm2torch.inference import log_likelihood

    runs = _runs(n=2, T=80)
    em = build_neural_emission(4, 2, hidden=8, layers=1, dropout=0.0, seed=1)
    em.fit_normalization(torch.cat([x for x, _ in runs]))
    with torch.no_grad():
        em.log_prior.copy_(torch.log(torch.tensor([0.1, 0.2, 0.3, 0.4], dtype=torch.float64)))
    hm = build_hybrid_models(em, ["a", "b"], 2)
    targets, den = _labelled_targets(hm, runs)
    state_labels = torch.tensor([0, 0, 1, 1])
    den_p, den_idx = den.model.log_params(), hm.composite_index(den)
    kw = dict(objective="mmi", n_epochs=1, lr=0.0, batch_size=len(targets), state_labels=state_labels)
    hist = sequence_train(em, targets, den_p, den_idx, boost=0.7, frame_weight=0.5, **kw)[0]
    plain = sequence_train(em, targets, den_p, den_idx, **kw)[0]
    frames = sum(t.x.shape[0] for t in targets)
    den_sum = lab_sum = 0.0
    with torch.no_grad():
        for t in targets:
            lo = em.log_prob(t.x[None])
            wrong = (state_labels[den_idx][None, :] != t.frame_labels[:, None]) & (t.frame_labels[:, None] >= 0)
            p = _detached_params(den_p)
            den_sum += float(
                log_likelihood(p, lo[..., den_idx] + 0.7 * wrong.double()[None], torch.tensor([t.x.shape[0]]))
            )
            post = em.log_posteriors(t.x[None])[0]  # (T, 4)
            on = t.frame_labels >= 0
            lab_post = torch.stack([torch.logsumexp(post[:, :2], -1), torch.logsumexp(post[:, 2:], -1)], -1)
            lab_sum += float(lab_post[on].gather(-1, t.frame_labels[on][:, None]).sum())
    assert math.isclose(hist["denominator_per_frame"], den_sum / frames, rel_tol=1e-9)
    assert hist["denominator_per_frame"] > plain["denominator_per_frame"]  # the boost raises wrong paths
    assert math.isclose(hist["numerator_per_frame"], plain["numerator_per_frame"], rel_tol=1e-12)
    assert math.isclose(hist["frame_log_posterior"], lab_sum / frames, rel_tol=1e-9)
    assert "frame_log_posterior" not in plain


def _detached_params(p):
    from hmm2torch.inference import HMM2Params

    return HMM2Params(*[t.detach() for t in p[:5]], p.structure)


def test_boosted_sequence_training_with_a_frame_term_improves_and_checks_its_inputs():
    runs = _runs(n=2, T=80)
    em = build_neural_emission(4, 2, hidden=8, layers=1, dropout=0.0, seed=1)
    em.fit_normalization(torch.cat([x for x, _ in runs]))
    hm = build_hybrid_models(em, ["a", "b"], 2)
    targets, den = _labelled_targets(hm, runs)
    den_p, den_idx = den.model.log_params(), hm.composite_index(den)
    labels = torch.tensor([0, 0, 1, 1])
    hist = sequence_train(
        em, targets, den_p, den_idx, n_epochs=6, lr=1e-2, batch_size=4, boost=0.5, frame_weight=1.0, state_labels=labels
    )
    assert hist[-1]["mmi_per_frame"] > hist[0]["mmi_per_frame"]
    assert hist[-1]["frame_log_posterior"] > hist[0]["frame_log_posterior"]
    with pytest.raises(ValueError, match="state_labels"):
        sequence_train(em, targets, den_p, den_idx, boost=0.5)
    with pytest.raises(ValueError, match="boost"):
        sequence_train(em, targets, objective="ml", boost=0.5, state_labels=labels)
    with pytest.raises(ValueError, match="frame_labels"):
        bare = [SequenceTarget(t.x, t.numerator, t.numerator_index) for t in targets]
        sequence_train(em, bare, den_p, den_idx, frame_weight=1.0, state_labels=labels)


def test_sequence_training_validates_stops_early_and_keeps_its_best_epoch():
    """With validation chunks: each epoch's validation objective is in the history, training
    stops ``patience`` epochs after the best one (or at n_epochs), and the network left is the
    best epoch's: its objective on the validation chunks, recomputed by an lr-0 pass, is the
    history's best value."""
    runs, val_runs = _runs(n=2, T=80), _runs(n=1, T=80, seed=7)
    em = build_neural_emission(4, 2, hidden=8, layers=1, dropout=0.0, seed=1)
    em.fit_normalization(torch.cat([x for x, _ in runs]))
    hm = build_hybrid_models(em, ["a", "b"], 2)
    targets, den = _labelled_targets(hm, runs)
    val, _ = _labelled_targets(hm, val_runs)
    den_p, den_idx = den.model.log_params(), hm.composite_index(den)
    kw = dict(boost=0.5, frame_weight=0.5, state_labels=torch.tensor([0, 0, 1, 1]))
    hist = sequence_train(
        em, targets, den_p, den_idx, n_epochs=8, lr=1.0, batch_size=3, val_targets=val, patience=2, **kw
    )
    vals = [h["val_objective_per_frame"] for h in hist]
    best = hist[0]["best_epoch"]
    assert all(h["best_epoch"] == best for h in hist) and best == vals.index(max(vals))
    assert len(hist) == best + 1 + 2 < 8, (best, vals)  # this large a step overshoots: stopped early
    again = sequence_train(em, val, den_p, den_idx, n_epochs=1, lr=0.0, batch_size=len(val), **kw)[0]
    objective = again["mmi_per_frame"] + 0.5 * again["frame_log_posterior"]
    assert math.isclose(objective, vals[best], rel_tol=1e-5), (objective, vals)
    assert math.isclose(again["mmi_per_frame"], hist[best]["val_mmi_per_frame"], rel_tol=1e-5)
    with pytest.raises(ValueError, match="patience"):
        sequence_train(em, targets, den_p, den_idx, patience=2, **kw)


def test_frame_training_resumes_from_its_last_checkpoint(tmp_path, monkeypatch):
    """An interrupted frame training rerun with the same checkpoint folder resumes from its last
    epoch and ends with the network (and result) of an uninterrupted run; a finished one is not
    trained again, and a folder of a training with other settings is refused by name."""
    from hmm2torch.training import hybrid as H

    runs = _runs(n=3, T=60)
    tr, va = split_runs(runs, 0.34)

    def setup():
        em = build_neural_emission(2, 2, hidden=8, layers=1, seed=0)
        hm = build_hybrid_models(em, ["a", "b"], 1)
        t, v = uniform_alignment(hm, tr), uniform_alignment(hm, va)
        em.fit_normalization(torch.cat([x for x, _ in tr]), torch.cat(t))
        return em, ([x for x, _ in tr], t, [x for x, _ in va], v)

    kw = dict(max_epochs=6, patience=10, batch_size=2, chunk=8, lr=1e-2, seed=3)
    whole, data = setup()
    want = H.train_frames(whole, *data, checkpoint_dir=str(tmp_path / "whole"), **kw)

    class Interrupt(RuntimeError):
        pass

    real = H.FrameModule.on_train_epoch_end

    def stop_at_3(self):
        real(self)
        if self.current_epoch == 3:
            raise Interrupt

    monkeypatch.setattr(H.FrameModule, "on_train_epoch_end", stop_at_3)
    cut, data = setup()
    with pytest.raises(Interrupt):
        H.train_frames(cut, *data, checkpoint_dir=str(tmp_path / "cut"), **kw)
    monkeypatch.setattr(H.FrameModule, "on_train_epoch_end", real)
    assert (tmp_path / "cut" / "last.ckpt").exists() and not (tmp_path / "cut" / "done.pt").exists()
    resumed, data = setup()
    got = H.train_frames(resumed, *data, checkpoint_dir=str(tmp_path / "cut"), **kw)
    assert got == want
    for k, v in whole.state_dict().items():
        assert torch.equal(v, resumed.state_dict()[k]), k
    again, data = setup()
    monkeypatch.setattr(H.FrameModule, "training_step", lambda *a: pytest.fail("trained again"))
    assert H.train_frames(again, *data, checkpoint_dir=str(tmp_path / "cut"), **kw) == want
    assert all(torch.equal(v, again.state_dict()[k]) for k, v in whole.state_dict().items())
    with pytest.raises(ValueError, match="checkpoint_dir: .*other settings \\(lr\\)"):
        H.train_frames(again, *data, checkpoint_dir=str(tmp_path / "cut"), **{**kw, "lr": 2e-2})
