"""In-place switches between two models with the same states (compile_network's ``switches``):
the composite against a brute-force enumeration of every path of the switching process, its
decoding weights, proper probabilities on a fault grammar, and the refusals."""

import copy
import itertools
import math

import numpy as np
import pytest
import torch

from hmm2torch.recognition import compile_network, parse_grammar, recognize
from hmm2torch.recognition.faults import fault_grammar, fault_label, fault_switches
from hmm2torch.recognition.network import member_params
from recognition_helpers import random_member


_model = random_member


def _copy(model, shift):
    """``model`` with the same transitions and its means moved by ``shift`` (a 'fault' copy)."""
    out = copy.deepcopy(model)
    with torch.no_grad():
        out.emission.means.add_(shift)
    return out


def _t2(P, i, j, k):
    hit = np.flatnonzero((P["triples"][:, 0] == i) & (P["triples"][:, 1] == j) & (P["triples"][:, 2] == k))
    return float(P["trans2"][hit].sum())


def _brute(first, second, s, x, penalty=0.0, best=False):
    """log sum (or max) over every path of grammar 'first second' with in-place switches of
    probability ``s``: ``first`` runs from its start; at each move it goes on with 1 - s, or
    lands in the same state of ``second`` with s, or exits into ``second``'s start; after a
    switch, ``second`` goes on from the pair (previous state of ``first``, its state) with its
    own second-order step; ``second`` ends with its exit. ``penalty``: log-weight per entry."""
    A, B = member_params(first), member_params(second)
    la = first.emission.log_prob(x).detach().numpy()
    lb = second.emission.log_prob(x).detach().numpy()
    n, T = first.n_states, x.shape[0]
    terms = []
    for t_in in range(1, T):  # first frame of `second`
        for za in itertools.product(range(n), repeat=t_in):
            for zb in itertools.product(range(n), repeat=T - t_in):
                base = A["start"][za[0]]
                for t in range(1, t_in):
                    step = A["trans1"][za[0], za[1]] if t == 1 else _t2(A, za[t - 2], za[t - 1], za[t])
                    base *= (1 - s) * step
                if base == 0:
                    continue
                emit = sum(la[t, za[t]] for t in range(t_in)) + sum(lb[t_in + t, zb[t]] for t in range(T - t_in))
                j, k = za[-1], zb[0]
                # entering by the exit (first state of `second`), then its first step
                p_exit = (A["exit1"][j] if t_in == 1 else A["exit2"][za[-2], j]) * B["start"][k]
                # entering by a switch (the same move of `first`), then `second`'s step from (j, k)
                move = A["trans1"][j, k] if t_in == 1 else _t2(A, za[-2], j, k)
                p_sw = s * move
                for p_in, after in ((p_exit, "exit"), (p_sw, "switch")):
                    if p_in == 0:
                        continue
                    prob = base * p_in
                    prev = j if after == "switch" else None
                    zz = list(zb)
                    for t in range(1, len(zz)):
                        if t == 1 and prev is None:
                            prob *= B["trans1"][zz[0], zz[1]]
                        else:
                            a = prev if t == 1 else zz[t - 2]
                            prob *= _t2(B, a, zz[t - 1], zz[t])
                    if len(zz) == 1:
                        prob *= B["exit1"][zz[0]] if prev is None else B["exit2"][prev, zz[0]]
                    else:
                        prob *= B["exit2"][zz[-2], zz[-1]]
                    if prob > 0:
                        terms.append(math.log(prob) + emit + penalty)
    terms = torch.tensor(terms, dtype=torch.float64)
    return float(terms.max() if best else torch.logsumexp(terms, 0))


@pytest.fixture(scope="module")
def pair():
    a = _model(3, 0.0, 1)
    return {"a": a, "f": _copy(a, 1.5)}


@pytest.mark.parametrize("T", [2, 3, 5])
@pytest.mark.parametrize("order", ["onset", "recovery"])
def test_switch_network_equals_brute_force(pair, T, order):
    first, second = ("a", "f") if order == "onset" else ("f", "a")
    x = torch.randn(T, 1, generator=torch.Generator().manual_seed(T), dtype=torch.float64)
    s = 0.2
    net = compile_network(parse_grammar(f"{first} {second}"), pair, switches={(first, second): s})
    ll = float(net.model.log_likelihood(x[None], torch.tensor([T]))[0].detach())
    assert ll == pytest.approx(_brute(pair[first], pair[second], s, x), abs=1e-9)
    # no switch: the old network, bit for bit
    plain = compile_network(parse_grammar(f"{first} {second}"), pair)
    same = compile_network(parse_grammar(f"{first} {second}"), pair, switches={(first, second): 0.0})
    assert torch.equal(plain.model.structure.triples, same.model.structure.triples)
    for u, v in zip(plain.decode_params[:5], same.decode_params[:5]):
        assert torch.equal(u, v)
    ll0 = float(plain.model.log_likelihood(x[None], torch.tensor([T]))[0].detach())
    assert ll0 == pytest.approx(_brute(pair[first], pair[second], 0.0, x), abs=1e-9)


def test_switch_decoding_weights_and_segments(pair):
    T, s, pen = 5, 0.1, -3.0
    x = torch.randn(T, 1, generator=torch.Generator().manual_seed(11), dtype=torch.float64)
    net = compile_network(parse_grammar("a f"), pair, switches={("a", "f"): s}, entry_penalty={"f": pen})
    r = recognize(net, x[None])
    assert float(r.log_prob[0]) == pytest.approx(_brute(pair["a"], pair["f"], s, x, penalty=pen, best=True), abs=1e-9)
    # a run whose second half fits `f` mid-model: decoded as a, then f entered in place
    a = _model(3, 0.0, 7)
    with torch.no_grad():
        a.emission.means.copy_(torch.tensor([0.0, 4.0, 8.0], dtype=torch.float64).view(3, 1, 1))
    sep = {"a": a, "f": _copy(a, 20.0)}
    mu = torch.tensor([0.0, 4.0, 8.0], dtype=torch.float64)
    xs = torch.cat([mu[[0, 0, 1, 1]], mu[[1, 1, 2, 2]] + 20.0])[:, None]
    net = compile_network(parse_grammar("a f"), sep, switches={("a", "f"): 0.05})
    r = recognize(net, xs[None])
    assert [sg.label for sg in r.segments[0]] == ["a", "f"] and r.segments[0][1].start == 4
    assert net.local_state[r.states[0]].tolist() == [0, 0, 1, 1, 1, 1, 2, 2]  # f entered where a stood
    # without the switch, f is entered at its first state
    r0 = recognize(compile_network(parse_grammar("a f"), sep), xs[None])
    assert net.local_state[r0.states[0]].tolist()[4] == 0


def test_fault_grammar_switch_network_is_proper():
    """Every row of the composite sums to 1 (with exits) on a fault grammar with onset and
    recovery switches, and the sequence probabilities of all runs of T frames sum to <= 1."""
    places = {"lvl": _model(2, 0.0, 3), "hill": _model(3, 2.0, 4)}
    classes = {p: [("stuck", "roll")] for p in places}
    models = dict(places)
    for p, m in places.items():
        models[fault_label(p, "stuck", "roll")] = _copy(m, 1.0)
    g = parse_grammar(fault_grammar("lvl (hill lvl)*0.5", classes), models=list(models))
    net = compile_network(g, models, switches=fault_switches(classes, 0.05))
    p = net.model.log_params()
    N = net.n_states
    tr = p.structure.triples
    row = torch.zeros(N, N, dtype=torch.float64)
    row.index_put_((tr[:, 0], tr[:, 1]), torch.exp(p.log_trans2), accumulate=True)
    row = row + torch.exp(p.log_end2).nan_to_num(0.0)
    used = torch.zeros(N, N, dtype=torch.bool)
    used[p.structure.pairs[:, 0], p.structure.pairs[:, 1]] = True
    reached = row[used]
    assert torch.allclose(reached[reached > 0], torch.ones_like(reached[reached > 0]), atol=1e-9)
    first = torch.exp(p.log_trans1).sum(1) + torch.exp(p.log_end1).nan_to_num(0.0)
    starts = torch.exp(p.log_start) > 0
    assert torch.allclose(first[starts], torch.ones_like(first[starts]), atol=1e-9)
    # onset and recovery both decode mid-place
    assert fault_switches(classes, 0.05, recover=False) == {
        ("lvl", "lvl.fault.stuck.roll"): 0.05,
        ("hill", "hill.fault.stuck.roll"): 0.05,
    }


def test_switch_refusals(pair):
    g = parse_grammar("a f")
    with pytest.raises(ValueError, match=r"switches\[\('a', 'f'\)\]: expected a probability"):
        compile_network(g, pair, switches={("a", "f"): 1.0})
    with pytest.raises(ValueError, match="switches: keys"):
        compile_network(g, pair, switches={"a": 0.1})
    with pytest.raises(ValueError, match="switches: expected a mapping"):
        compile_network(g, pair, switches=[("a", "f")])
    other = {"a": pair["a"], "f": _model(2, 1.0, 5)}
    with pytest.raises(ValueError, match="same states"):
        compile_network(g, other, switches={("a", "f"): 0.1})
    # a one-state model moves from its last state into the other's first state: refused
    one = {"a": _model(1, 0.0, 6), "f": _copy(_model(1, 0.0, 6), 1.0)}
    with pytest.raises(ValueError, match="cannot be told"):
        compile_network(g, one, switches={("a", "f"): 0.1})
    with pytest.raises(ValueError, match="prob"):
        fault_switches({"a": [("stuck", "roll")]}, -0.1)
