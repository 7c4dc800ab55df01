"""Composite networks against brute force, decoding of concatenated samples, beam, embedded
training (monotone, statistics routed to the right members)."""

import math

import lightning
import pytest
import torch

from hmm2torch.recognition import compile_network, embedded_fit, parse_grammar, recognize, sequence_grammar
from hmm2torch.recognition.decode import beam_viterbi
from hmm2torch.training.build import build_emission, build_model
from recognition_helpers import random_member


_model = random_member


def _ll(model, x):
    return float(model.log_likelihood(x[None], torch.tensor([x.shape[0]]))[0].detach())


@pytest.fixture(scope="module")
def members():
    return {"a": _model(2, 0.0, 1), "b": _model(3, 2.0, 2, skip=True), "c": _model(1, -2.0, 3)}


def _brute(members, x, grammar_paths):
    """log sum over label sequences (with weight) and over all split points of the product of the
    member likelihoods of the pieces (each member run from its start, with its exit)."""
    T = x.shape[0]
    terms = []

    def rec(labels, weight):
        n = len(labels)

        def splits(pos, k):
            if k == n - 1:
                yield [(pos, T)]
                return
            for e in range(pos + 1, T - (n - 1 - k) + 1):
                for rest in splits(e, k + 1):
                    yield [(pos, e)] + rest

        for cut in splits(0, 0):
            terms.append(math.log(weight) + sum(_ll(members[lab], x[a:b]) for lab, (a, b) in zip(labels, cut)))

    for labels, w in grammar_paths:
        if len(labels) <= T:
            rec(labels, w)
    return torch.logsumexp(torch.tensor(terms, dtype=torch.float64), 0).item()


@pytest.mark.parametrize("T", [1, 2, 3, 5])
def test_sequence_network_equals_brute_force(members, T):
    x = torch.randn(T, 1, generator=torch.Generator().manual_seed(T), dtype=torch.float64)
    net = compile_network(sequence_grammar(["a", "b"]), members)
    assert _ll(net.model, x) == pytest.approx(_brute(members, x, [(["a", "b"], 1.0)]), abs=1e-9)
    net = compile_network(sequence_grammar(["c"]), members)  # one state, one-frame visits
    assert _ll(net.model, x) == pytest.approx(_brute(members, x, [(["c"], 1.0)]), abs=1e-9)


def test_grammar_network_equals_brute_force(members):
    T = 5
    x = torch.randn(T, 1, generator=torch.Generator().manual_seed(7), dtype=torch.float64)
    g = parse_grammar("a (0.6 c | 0.4 b) (a c)?0.3")
    paths = [
        (["a", "c"], 0.6 * 0.7),
        (["a", "b"], 0.4 * 0.7),
        (["a", "c", "a", "c"], 0.6 * 0.3),
        (["a", "b", "a", "c"], 0.4 * 0.3),
    ]
    net = compile_network(g, members)
    assert _ll(net.model, x) == pytest.approx(_brute(members, x, paths), abs=1e-9)
    # loops through a one-state model (one-frame visits of c inside the run)
    g2 = parse_grammar("a (c a)*0.5")
    paths2 = [(["a"] + ["c", "a"] * k, 0.5**k * 0.5) for k in range(3)]
    x2 = x[:5]
    assert _ll(compile_network(g2, members).model, x2) == pytest.approx(_brute(members, x2, paths2), abs=1e-9)


def test_state_map_and_sparsity(members):
    g = parse_grammar("a ((b | c) a)*")
    net = compile_network(g, members)
    assert net.n_states == 2 + 3 + 1 + 2
    assert net.labels == ("a", "b", "c")
    assert net.state_names()[0] == "a#0.0" and net.state_names()[-1] == "a#3.1"
    assert net.model.structure.n_triples < net.n_states**3 / 4
    with pytest.raises(ValueError, match="models"):
        compile_network(g, {"a": members["a"]})
    free = build_model(build_emission(2, 1), 2, end="free")
    with pytest.raises(ValueError, match="end='exit'"):
        compile_network(parse_grammar("a"), {"a": free})


def _concat_sample(members, labels, lengths, seed):
    g = torch.Generator().manual_seed(seed)
    xs = []
    for lab, L in zip(labels, lengths):
        m = members[lab]
        with torch.no_grad():
            mu = m.emission.means[:, 0, :]
            st = torch.linspace(0, m.n_states - 1e-6, L).long()
            xs.append(mu[st] + 0.05 * torch.randn(L, 1, generator=g, dtype=torch.float64))
    return torch.cat(xs)


def test_decoding_recovers_labels_and_beam(members):
    # well separated members
    ms = {"a": _model(3, 0.0, 1), "b": _model(3, 6.0, 2), "c": _model(3, -6.0, 3)}
    g = parse_grammar("a ((b | c) a)*")
    net = compile_network(g, ms)
    labels = ["a", "b", "a", "c", "a", "b", "a"]
    lens = [12, 8, 10, 9, 11, 7, 6]
    x = _concat_sample(ms, labels, lens, 0)
    x2 = _concat_sample(ms, ["a", "c", "a"], [9, 9, 9], 1)
    X = torch.zeros(2, x.shape[0], 1, dtype=torch.float64)
    X[0], X[1, :27] = x, x2
    r = recognize(net, X, torch.tensor([x.shape[0], 27]))
    assert [s.label for s in r.segments[0]] == labels
    bounds = [s.start for s in r.segments[0]]
    truth = [sum(lens[:k]) for k in range(len(lens))]
    assert max(abs(a - b) for a, b in zip(bounds, truth)) <= 2
    assert [s.label for s in r.segments[1]] == ["a", "c", "a"]
    assert r.segments[0][-1].end == x.shape[0]
    # segment scores add up to the path score
    assert sum(s.score for s in r.segments[0]) == pytest.approx(float(r.log_prob[0]), abs=1e-6)
    rb = recognize(net, X, torch.tensor([x.shape[0], 27]), backend="torch")
    assert torch.equal(rb.states, r.states)
    torch.testing.assert_close(rb.log_prob, r.log_prob)
    wide = recognize(net, X, torch.tensor([x.shape[0], 27]), beam=1e6)
    assert torch.equal(wide.states, r.states)
    narrow = recognize(net, X, torch.tensor([x.shape[0], 27]), beam=5.0)
    assert [s.label for s in narrow.segments[0]] == labels
    # an insertion penalty removes short spurious features
    net_p = compile_network(g, ms, entry_penalty={"b": -1e3, "default": 0.0})
    assert "b" not in [s.label for s in recognize(net_p, x).segments[0]]
    with pytest.raises(ValueError, match="beam"):
        recognize(net, X, beam=-1.0)
    with pytest.raises(ValueError, match="lengths"):
        recognize(net, X, torch.tensor([0, 3]))
    with pytest.raises(ValueError, match="entry_penalty"):
        compile_network(g, ms, entry_penalty={"zzz": 1.0})


def test_beam_viterbi_matches_core_on_random_network(members):
    with pytest.raises(ValueError, match="follows itself"):
        compile_network(parse_grammar("(a | b | c)+0.7"), members)
    g = parse_grammar("(a | b)+0.7 c?")
    net = compile_network(g, members)
    x = torch.randn(3, 15, 1, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    L = torch.tensor([15, 9, 1])
    p = net.model.log_params()
    lo = net.model.emission.log_prob(x)
    ref = net.model.viterbi(x, L)
    got = beam_viterbi(p, lo.detach(), L)
    torch.testing.assert_close(got.log_prob, ref.log_prob)
    assert torch.equal(got.states, ref.states)


def test_embedded_training_monotone_and_routes():
    ms, runs = _embedded_case(n_runs=6, seed=10)
    before_b = ms["b"].emission.means.detach().clone()
    res = embedded_fit(ms, runs, n_iter=4)
    ll = res.log_likelihoods
    assert all(b >= a - 1e-6 for a, b in zip(ll, ll[1:]))
    assert res.n_runs == 6
    # the b model moved towards the shifted data (routing sends b's frames to b)
    assert float((ms["b"].emission.means.detach() - before_b).mean()) > 0.1
    with pytest.raises(ValueError, match="runs"):
        embedded_fit(ms, [(runs[0][0], ["zz"])], n_iter=1)


def test_embedded_counts_sum(members):
    """The routed counts of one run add up: every frame's occupancy ends in a member."""
    from hmm2torch.recognition.embedded import embedded_statistics
    from hmm2torch.training.em import new_stats

    x = torch.randn(9, 1, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    stats = {k: new_stats(m) for k, m in members.items()}
    ll = embedded_statistics(members, x, ["a", "c", "b"], stats)
    assert math.isfinite(ll)
    occ = sum(float(s.emission["occupancy"].sum()) for s in stats.values())
    assert occ == pytest.approx(9.0, abs=1e-8)
    # each member is entered once: its start counts sum to 1
    for k in ("a", "b", "c"):
        assert float(stats[k].start.sum()) == pytest.approx(1.0, abs=1e-8)
    # transitions out of every member: trans counts + exits = visits
    assert float(stats["a"].end1.sum() + stats["a"].end2.sum()) == pytest.approx(1.0, abs=1e-8)


def _embedded_case(n_runs: int = 4, seed: int = 20):
    """Two 3-state members a, b and ``n_runs`` runs sampled from them (a b a [b]), shifted by 0.3."""
    ms = {"a": _model(3, 0.0, 1), "b": _model(3, 4.0, 2)}
    runs = []
    for k in range(n_runs):
        labels = ["a", "b", "a"] if k % 2 else ["a", "b", "a", "b"]
        lens = [10 + k, 8, 9, 7][: len(labels)]
        runs.append((_concat_sample(ms, labels, lens, seed + k) + 0.3, labels))
    return ms, runs


class _DieAtEpoch(lightning.Callback):
    """Kills the fit when epoch ``epoch`` starts (a crash between passes)."""

    def __init__(self, epoch: int):
        self.epoch = epoch

    def on_train_epoch_start(self, trainer, pl_module):
        if trainer.current_epoch == self.epoch:
            raise RuntimeError(f"killed before pass {self.epoch + 1}")


def test_embedded_training_through_lightning_equals_the_plain_loop_and_resumes(tmp_path):
    import copy

    from lightning.pytorch.callbacks import ModelCheckpoint

    from hmm2torch.recognition.embedded import embedded_fit_lightning

    ms, runs = _embedded_case()
    plain, lit = copy.deepcopy(ms), copy.deepcopy(ms)
    ref = embedded_fit(plain, runs, n_iter=3)

    def ckpt(d):
        return ModelCheckpoint(dirpath=str(d), filename="iter{step:03d}", save_top_k=-1, save_last=True)

    got = embedded_fit_lightning(lit, runs, 3, callbacks=[ckpt(tmp_path / "full")], progress_bar=False)
    assert got.log_likelihoods == pytest.approx(ref.log_likelihoods, rel=1e-12)
    for name in ms:
        for k, v in lit[name].state_dict().items():
            torch.testing.assert_close(v, plain[name].state_dict()[k], rtol=1e-12, atol=1e-12)
    files = sorted(p.name for p in (tmp_path / "full").iterdir())
    assert len(files) == 4 and "last.ckpt" in files  # one checkpoint per pass, and last
    # killed before the third pass, then resumed from what it left: the same models
    dead = copy.deepcopy(ms)
    with pytest.raises(RuntimeError, match="killed before pass 3"):
        embedded_fit_lightning(dead, runs, 3, callbacks=[ckpt(tmp_path / "k"), _DieAtEpoch(2)], progress_bar=False)
    again = copy.deepcopy(ms)
    res = embedded_fit_lightning(
        again,
        runs,
        3,
        callbacks=[ckpt(tmp_path / "r")],
        ckpt_path=str(tmp_path / "k" / "last.ckpt"),
        progress_bar=False,
    )
    assert res.log_likelihoods == pytest.approx(ref.log_likelihoods, rel=1e-12)
    for name in ms:
        for k, v in again[name].state_dict().items():
            torch.testing.assert_close(v, plain[name].state_dict()[k], rtol=1e-12, atol=1e-12)
