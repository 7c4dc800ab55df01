"""Grammar parsing, weighted Glushkov compilation, errors with positions, edge estimation."""

import itertools

import numpy as np
import pytest

from hmm2torch.recognition.grammar import GrammarError, estimate_edges, parse_grammar, sequence_grammar


def _prob(g, seq):
    """Probability of a label sequence under the automaton, by brute force over node paths."""
    total = 0.0
    cand = [[p for p in range(g.n_nodes) if g.names[p] == lab] for lab in seq]
    for path in itertools.product(*cand):
        w = g.initial[path[0]] * g.final[path[-1]]
        for a, b in zip(path, path[1:]):
            w *= g.follow[a, b]
        total += w
    return total


def test_issue_example_structure():
    g = parse_grammar("corridor ((door_left | door_right | t_left | t_right) corridor)*")
    assert g.names == ("corridor", "door_left", "door_right", "t_left", "t_right", "corridor")
    assert g.initial.tolist() == [1, 0, 0, 0, 0, 0]
    # rows (with the end) sum to one
    np.testing.assert_allclose(g.follow.sum(1) + g.final, 1.0)
    assert _prob(g, ["corridor"]) == pytest.approx(0.5)
    assert _prob(g, ["corridor", "t_left", "corridor"]) == pytest.approx(0.5 * 0.25 * 0.5)
    assert _prob(g, ["corridor", "t_left"]) == 0.0


def test_weights_given():
    g = parse_grammar("a (0.7 b | 0.3 c) d?0.4")
    assert _prob(g, ["a", "b"]) == pytest.approx(0.7 * 0.6)
    assert _prob(g, ["a", "c", "d"]) == pytest.approx(0.3 * 0.4)
    g2 = parse_grammar("a+0.25")
    assert _prob(g2, ["a"] * 3) == pytest.approx(0.25**2 * 0.75)
    # total probability of all sequences up to length 6 of a small grammar
    g3 = parse_grammar("(a | b c)*0.3 c")
    tot = sum(_prob(g3, list(s)) for n in range(1, 9) for s in itertools.product("abc", repeat=n))
    assert tot == pytest.approx(1.0, abs=0.01)


@pytest.mark.parametrize(
    "text, pos, reason",
    [
        ("a (b | c", 2, "unbalanced '('"),
        ("a b)", 3, "unbalanced ')'"),
        ("a | | b", 4, "empty alternative"),
        ("a ()", 3, "empty group"),
        ("* a", 0, "nothing before"),
        ("a $ b", 2, "unexpected character"),
        ("a*1.5", 2, "not a probability"),
        ("(a?)*", 0, "can be empty"),
        ("", 0, "empty grammar"),
        ("(0.8 a | 0.5 b)", 1, "sum to"),
    ],
)
def test_syntax_errors_have_positions(text, pos, reason):
    with pytest.raises(GrammarError) as e:
        parse_grammar(text)
    assert e.value.position == pos
    assert reason in e.value.reason
    assert isinstance(e.value, ValueError)


def test_unknown_model():
    with pytest.raises(GrammarError) as e:
        parse_grammar("corridor (door | tee) corridor", models=["corridor", "door"])
    assert e.value.position == 17 and "unknown model 'tee'" in e.value.reason


def test_estimate_edges_counts():
    g = parse_grammar("c ((d | t) c)*")
    seqs = [["c", "d", "c", "t", "c"], ["c", "d", "c"], ["c"]]
    e = estimate_edges(g, seqs, smoothing=0.0)
    # node 0 = first c: leaves to d twice, ends once
    assert e.follow[0, 1] == pytest.approx(2 / 3) and e.final[0] == pytest.approx(1 / 3)
    # node 3 = looping c: 3 visits, 1 continues to t, 2 end
    assert e.follow[3, 2] == pytest.approx(1 / 3) and e.final[3] == pytest.approx(2 / 3)
    with pytest.raises(ValueError, match="smoothing"):
        estimate_edges(g, seqs, smoothing=-1)


def test_sequence_grammar():
    g = sequence_grammar(["a", "b", "a"])
    assert _prob(g, ["a", "b", "a"]) == 1.0
    with pytest.raises(ValueError, match="labels"):
        sequence_grammar([])
