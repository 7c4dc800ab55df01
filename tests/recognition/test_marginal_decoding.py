"""The maximum-posterior-marginal labelling of a compiled network against brute force over all
composite state paths (tiny networks, with and without insertion penalties)."""

import itertools

import numpy as np
import pytest
import torch

from hmm2torch.recognition import compile_network, parse_grammar, recognize
from hmm2torch.recognition.decode import label_posteriors, path_increments, recognize_marginal
from hmm2torch.recognition.hybrid import decode_runs
from recognition_helpers import random_member


def _model(n, mean, seed, skip=False):
    return random_member(n, mean, seed, skip=skip, spread=0.7)


@pytest.fixture(scope="module")
def network():
    members = {"a": _model(2, 0.0, 1), "b": _model(1, 1.0, 2), "c": _model(1, -1.0, 3)}
    return members, parse_grammar("a ((b | c) a)*0.6")


@torch.no_grad()
def _brute_label_marginals(net, x, penalties=True):
    """Label marginals (T, L) and the best path's labels, enumerating all N^T state paths
    (the path scores in one vectorised sum; one path checked against ``path_increments``)."""
    params = net.decode_params if penalties else net.model.log_params()
    st = net.model.structure
    log_obs = net.model.emission.log_prob(x[None])[0].double()
    T, N = log_obs.shape
    paths = torch.tensor(list(itertools.product(range(N), repeat=T)))
    scores = params.log_start.double()[paths[:, 0]] + log_obs[torch.arange(T), paths].sum(1)
    if T == 1:
        scores = scores + params.log_end1.double()[paths[:, 0]]
    else:
        scores = scores + params.log_trans1.double()[paths[:, 0], paths[:, 1]]
        tri = st.dense_triples(params.log_trans2.double())
        allowed = st.dense_triples(torch.ones_like(params.log_trans2.double())) > 0
        tri = torch.where(allowed, tri, torch.tensor(float("-inf"), dtype=torch.float64))
        for t in range(2, T):
            scores = scores + tri[paths[:, t - 2], paths[:, t - 1], paths[:, t]]
        scores = scores + params.log_end2.double()[paths[:, -2], paths[:, -1]]
    k = int(scores.argmax())
    assert float(path_increments(params, log_obs, paths[k]).sum()) == pytest.approx(float(scores[k]), abs=1e-9)
    w = torch.softmax(scores, 0)
    lab = net.model_of_state[paths]  # (n_paths, T)
    marg = torch.zeros(T, len(net.labels), dtype=torch.float64)
    for t in range(T):
        marg[t].index_add_(0, lab[:, t], w)
    return marg, lab[k]


def _expected_frame_accuracy(marg, labels):
    return float(marg[torch.arange(marg.shape[0]), labels].sum())


@pytest.mark.parametrize("penalty", [0.0, -1.5, 2.0])
@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_marginal_decoder_equals_brute_force_and_beats_viterbi(network, penalty, backend):
    members, g = network
    net = compile_network(g, members, entry_penalty=penalty)
    T = 5
    gen = torch.Generator().manual_seed(11)
    X = torch.randn(3, T, 1, generator=gen, dtype=torch.float64) * 1.2
    lengths = torch.tensor([5, 4, 3])
    rm = recognize_marginal(net, X, lengths, backend=backend)
    rv = recognize(net, X, lengths)
    n_labels = len(net.labels)
    for b in range(3):
        L = int(lengths[b])
        marg, vit_labels = _brute_label_marginals(net, X[b, :L])
        hyp = torch.tensor([net.labels.index(s.label) for s in rm.segments[b] for _ in range(s.start, s.end)])
        assert torch.equal(hyp, marg.argmax(1))
        assert [s.start for s in rm.segments[b]][0] == 0 and rm.segments[b][-1].end == L
        # the chosen state of each frame belongs to the chosen label; padding is -1
        assert torch.equal(net.model_of_state[rm.states[b, :L]], hyp)
        assert bool((rm.states[b, L:] == -1).all())
        # Viterbi's labels are those of the brute-force best path
        vit = torch.tensor([net.labels.index(s.label) for s in rv.segments[b] for _ in range(s.start, s.end)])
        assert torch.equal(vit, vit_labels)
        # the marginal labelling maximises the expected frame accuracy over every labelling
        best = _expected_frame_accuracy(marg, hyp)
        assert best >= _expected_frame_accuracy(marg, vit) - 1e-12
        for lab in itertools.product(range(n_labels), repeat=L):
            assert best >= _expected_frame_accuracy(marg, torch.tensor(lab)) - 1e-12
        # segment scores are the summed log label posteriors
        assert sum(s.score for s in rm.segments[b]) == pytest.approx(float(marg.max(1).values.log().sum()), abs=1e-8)


def test_label_posteriors_sum_to_one_and_check_width(network):
    members, g = network
    net = compile_network(g, members)
    gamma = torch.softmax(torch.randn(2, 4, net.n_states, dtype=torch.float64), -1)
    lp = label_posteriors(net, gamma)
    assert lp.shape == (2, 4, len(net.labels))
    assert torch.allclose(lp.sum(-1), torch.ones(2, 4, dtype=torch.float64))
    with pytest.raises(ValueError, match="state_posteriors"):
        label_posteriors(net, gamma[..., :-1])


class _Blocked(torch.nn.Module):
    """An emission wrapper whose log-density is -inf for state ``blocked`` at frames ``frames``
    (or at every state of those frames with ``blocked=None``)."""

    def __init__(self, inner, frames, blocked):
        super().__init__()
        self.inner, self.frames, self.blocked = inner, frames, blocked
        self.n_features = inner.n_features

    def log_prob(self, x):
        lp = self.inner.log_prob(x).clone()
        if self.blocked is None:
            lp[:, self.frames] = float("-inf")
        else:
            lp[:, self.frames, self.blocked] = float("-inf")
        return lp


def test_minus_inf_frames_give_no_nan(network):
    members, g = network
    net = compile_network(g, members)
    x = torch.randn(2, 5, 1, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    inner = net.model.emission
    try:
        net.model.emission = _Blocked(inner, [2], 0)  # one state impossible at frame 2
        r = recognize_marginal(net, x)
        assert all(seg for seg in r.segments) and bool((r.states >= 0).all())
        assert bool((r.states[:, 2] != 0).all())
        assert bool(torch.isfinite(r.log_prob).all())
        net.model.emission = _Blocked(inner, [2], None)  # every state impossible: no path
        r = recognize_marginal(net, x)
        assert r.segments == [[], []] and bool((r.states == -1).all())
        assert bool(torch.isneginf(r.log_prob).all())
    finally:
        net.model.emission = inner


def test_decode_runs_decoder_option(network):
    members, g = network
    net = compile_network(g, members)
    xs = [torch.randn(L, 1, generator=torch.Generator().manual_seed(L), dtype=torch.float64) for L in (6, 3, 8)]
    post = decode_runs(net, xs, decoder="posterior")
    for x, segs in zip(xs, post):
        assert segs == recognize_marginal(net, x).segments[0]
    assert decode_runs(net, xs) == decode_runs(net, xs, decoder="viterbi")
    with pytest.raises(ValueError, match="decoder"):
        decode_runs(net, xs, decoder="mpm")


def test_marginal_decoder_on_longer_runs_agrees_between_backends(network):
    members, g = network
    net = compile_network(g, members, entry_penalty=0.5)
    X = torch.randn(20, 40, 1, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    lengths = torch.tensor(np.random.default_rng(0).integers(1, 41, 20))
    a = recognize_marginal(net, X, lengths, backend="numba")  # the lane kernels for 20 runs
    b = recognize_marginal(net, X, lengths, backend="torch")
    assert torch.equal(a.states, b.states)
    for sa, sb in zip(a.segments, b.segments):
        assert [(s.label, s.start, s.end, s.node) for s in sa] == [(s.label, s.start, s.end, s.node) for s in sb]
        assert [s.score for s in sa] == pytest.approx([s.score for s in sb], abs=1e-9)
