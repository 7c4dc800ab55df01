"""NeuralEmission / FrozenClassifierEmission: scores against hand computations, context windows,
padding, bad input, HMM2 integration (gradients through the torch recursion), checkpoints, export."""

import numpy as np
import pytest
import torch
from torch import nn

from hmm2torch.neural import (
    EmissionView,
    FrozenClassifierEmission,
    IndexedEmission,
    NeuralEmission,
    build_neural_emission,
    context_windows,
    emission_from_config,
    ring_min_pool,
)
from hmm2torch.training.build import build_model


def _em(**kw):
    args = dict(network="mlp", hidden=8, layers=1, dropout=0.0, context=(1, 1), seed=0)
    args.update(kw)
    em = build_neural_emission(3, 2, **args)
    em.eval()
    return em


def test_scaled_likelihood_formula():
    em = _em(alpha=0.7)
    em.set_priors(torch.tensor([5.0, 1.0, 2.0]), smoothing=0.0)
    x = torch.randn(2, 6, 2, dtype=torch.float64)
    z = context_windows(em.encode(x), 1, 1)
    want = torch.log_softmax(em.network(z).double(), -1) - 0.7 * torch.log(torch.tensor([5.0, 1.0, 2.0]) / 8.0)
    assert torch.allclose(em.log_prob(x), want, atol=1e-6)
    # (T, D) is one sequence, (D,) one frame (its window replicates it)
    assert torch.allclose(em.log_prob(x[0]), em.log_prob(x[:1])[0])
    one = em.log_prob(x[0, 3])
    assert one.shape == (3,) and torch.allclose(one, em.log_prob(x[0, 3:4].expand(3, 2))[1])


def test_context_windows_replicate_edges_and_respect_lengths():
    z = torch.arange(10.0).reshape(1, 5, 2)
    w = context_windows(z, 2, 1)
    assert w.shape == (1, 5, 4, 2)
    assert w[0, 0, :, 0].tolist() == [0.0, 0.0, 0.0, 2.0]  # frames 0, 0, 0, 1
    assert w[0, 4, :, 0].tolist() == [4.0, 6.0, 8.0, 8.0]  # frames 2, 3, 4, 4
    w2 = context_windows(z, 2, 1, torch.tensor([3]))
    assert w2[0, 2, :, 0].tolist() == [0.0, 2.0, 4.0, 4.0]  # frame 3 is padding: not read


def test_padded_batch_equals_each_run_alone():
    em = _em(context=(2, 2))
    g = torch.Generator().manual_seed(1)
    a, b = torch.randn(7, 2, generator=g, dtype=torch.float64), torch.randn(4, 2, generator=g, dtype=torch.float64)
    X = torch.zeros(2, 7, 2, dtype=torch.float64)
    X[0], X[1, :4] = a, b
    L = torch.tensor([7, 4])
    with em.sequence_lengths(L):
        lp = em.log_prob(X)
    assert torch.allclose(lp[0], em.log_prob(a), atol=1e-6)
    assert torch.allclose(lp[1, :4], em.log_prob(b), atol=1e-6)
    # without lengths the last frames of the shorter run see the zero padding (documented)
    assert not torch.allclose(em.log_prob(X)[1, 3], em.log_prob(b)[3])


def test_ring_min_pool():
    x = torch.tensor([[5.0, 1.0, 4.0, 3.0, 2.0]])
    out = ring_min_pool(x, [3])
    assert out[0, 5:].tolist() == [1.0, 1.0, 1.0, 2.0, 2.0]  # sensor 0 sees 4 (wrap), 0, 1


def test_bad_input():
    with pytest.raises(ValueError, match="network"):
        NeuralEmission(nn.Linear(2, 4), 3, 2)  # 4 outputs for 3 states ((B,T,W,E) -> W*?)

    class Wide(nn.Module):
        def forward(self, z):
            return torch.zeros(z.shape[0], z.shape[1], 5)

    with pytest.raises(ValueError, match="network: outputs 5 scores"):
        NeuralEmission(Wide(), 3, 2)
    em = _em()
    with pytest.raises(ValueError, match="x: expected frames of width 2"):
        em.log_prob(torch.zeros(1, 4, 3))
    with pytest.raises(ValueError, match="network: produced NaN"):
        em.log_prob(torch.full((1, 4, 2), float("nan")))
    with pytest.raises(ValueError, match="lengths"):
        em.log_prob(torch.zeros(2, 4, 2), torch.tensor([4, 9]))
    with pytest.raises(ValueError, match="context"):
        build_neural_emission(3, 2, context=(-1, 0))
    with pytest.raises(ValueError, match="counts"):
        em.set_priors(torch.ones(4))
    with pytest.raises(NotImplementedError):
        em.sample(torch.zeros(3, dtype=torch.long))


def test_em_hooks_do_nothing():
    em = _em()
    before = {k: v.clone() for k, v in em.state_dict().items()}
    st = em.init_stats()
    assert st == {}
    em.accumulate(st, torch.zeros(4, 2), torch.ones(4, 3) / 3)
    assert em.update(st, variance_floor=0.1, min_occupancy=1.0) == {}
    assert all(torch.equal(v, em.state_dict()[k]) for k, v in before.items())


def test_hmm2_with_network_gradients_through_torch_recursion():
    em = _em()
    model = build_model(em, 3, topology="left_right", end="exit")
    x = torch.randn(2, 8, 2, dtype=torch.float64)
    ll = model.log_likelihood(x, torch.tensor([8, 6]), backend="torch")
    ref = model.log_likelihood(x, torch.tensor([8, 6]), backend="numba") if hasattr(torch, "float64") else ll
    assert torch.allclose(ll.detach(), ref, atol=1e-8)
    ll.sum().backward()
    grads = [p.grad for p in em.network.parameters()]
    assert all(g is not None for g in grads) and any(float(g.abs().sum()) > 0 for g in grads)
    vit = model.viterbi(x)
    assert vit.states.shape == (2, 8)


def test_checkpoint_roundtrip(tmp_path):
    em = _em(encoding="ple", n_bins=4, alpha=0.5, ring_pool=[1])
    em.fit_normalization(torch.randn(50, 2, dtype=torch.float64))
    em.set_priors(torch.tensor([3.0, 2.0, 1.0]))
    path = tmp_path / "em.pt"
    torch.save({"config": em.to_config(), "state": em.state_dict()}, path)
    st = torch.load(path, weights_only=True)
    em2 = emission_from_config(st["config"], st["state"]).eval()
    x = torch.randn(1, 9, 2, dtype=torch.float64)
    assert torch.equal(em.log_prob(x), em2.log_prob(x))
    with pytest.raises(ValueError, match="network_config"):
        NeuralEmission(nn.Sequential(nn.Flatten(-2), nn.Linear(6, 3)), 3, 2, context=(1, 1)).to_config()
    with pytest.raises(ValueError, match="network: fails"):
        NeuralEmission(nn.Linear(6, 3), 3, 2, context=(1, 1))


def test_torchscript_and_onnx_equal_eager(tmp_path):
    for kw in (
        dict(encoding="ple", n_bins=4, context=(2, 0)),
        dict(network="conv", channels=4, hidden=8, context=(1, 1)),
    ):
        em = _em(**kw)
        em.fit_normalization(torch.randn(40, 2, dtype=torch.float64))
        x = torch.randn(1, 12, 2, dtype=torch.float64)
        scripted = torch.jit.script(em.scorer())
        assert torch.allclose(scripted(x), em.log_prob(x), atol=1e-12)
        ort = pytest.importorskip("onnxruntime")
        pytest.importorskip("onnx")
        path = str(tmp_path / "s.onnx")
        torch.onnx.export(
            em.scorer(), (x,), path, input_names=["x"], output_names=["y"], dynamic_axes={"x": {1: "T"}}, dynamo=False
        )
        sess = ort.InferenceSession(path)
        x2 = torch.randn(1, 7, 2, dtype=torch.float64)
        y2 = sess.run(None, {"x": x2.numpy()})[0]
        np.testing.assert_allclose(y2, em.log_prob(x2).detach().numpy(), atol=1e-6)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no GPU")
def test_cuda():
    em = _em().cuda()
    model = build_model(em, 3, topology="left_right", end="exit").cuda()
    x = torch.randn(2, 8, 2, dtype=torch.float64, device="cuda")
    assert model.log_likelihood(x, backend="torch").device.type == "cuda"


def test_views_and_indexed_emission():
    em = build_neural_emission(5, 2, hidden=8, layers=1).eval()
    v = EmissionView(em, 2, 3)
    x = torch.randn(1, 4, 2, dtype=torch.float64)
    assert torch.equal(v.log_prob(x), em.log_prob(x)[..., 2:5])
    ix = IndexedEmission(em, torch.tensor([4, 0, 0]))
    assert torch.equal(ix.log_prob(x), em.log_prob(x)[..., [4, 0, 0]])
    with pytest.raises(ValueError, match="offset"):
        EmissionView(em, 3, 3)
    with pytest.raises(ValueError, match="index"):
        IndexedEmission(em, torch.tensor([5]))


def test_frozen_classifier_emission():
    from sklearn.linear_model import LogisticRegression

    rng = np.random.default_rng(0)
    X = np.concatenate([rng.normal(-2, 1, (40, 2)), rng.normal(2, 1, (40, 2))])
    y = np.array(["a"] * 40 + ["b"] * 40)
    clf = LogisticRegression().fit(X, y)
    em = FrozenClassifierEmission(clf, 2, ["b", "a", "a"], alpha=0.5, floor=1e-6)
    em.set_priors(torch.tensor([1.0, 1.0, 2.0]), smoothing=0.0)
    x = torch.from_numpy(X[:5]).reshape(1, 5, 2)
    p = clf.predict_proba(X[:5])
    want = np.log(np.maximum(p[:, [1, 0, 0]], 1e-6)) - 0.5 * np.log(np.array([0.25, 0.25, 0.5]))
    np.testing.assert_allclose(em.log_prob(x)[0].numpy(), want, atol=1e-12)
    model = build_model(em, 3, topology="ergodic", end="free")
    assert torch.isfinite(model.log_likelihood(x)).all()
    with pytest.raises(ValueError, match="x: expected frames of width 2"):
        em.log_prob(torch.zeros(1, 3, 4))
    with pytest.raises(ValueError, match="x: contains NaN"):
        em.log_prob(torch.full((1, 3, 2), float("nan")))
    with pytest.raises(ValueError, match="state_classes"):
        FrozenClassifierEmission(clf, 2, ["c"])
    with pytest.raises(ValueError, match="classifier"):
        FrozenClassifierEmission(object(), 2, ["a"])

    class NaNClf:
        classes_ = np.array(["a", "b"])

        def predict_proba(self, X):
            return np.full((X.shape[0], 2), np.nan)

    with pytest.raises(ValueError, match="classifier: predict_proba returned NaN"):
        FrozenClassifierEmission(NaNClf(), 2, ["a", "b"]).log_prob(torch.zeros(1, 2, 2))


def test_ensemble_is_the_members_mean_posterior_and_exports():
    from hmm2torch.neural import Ensemble

    em = _em(network="ensemble", members=3, member="mlp", encoding="ple", n_bins=4)
    em.fit_normalization(torch.randn(40, 2, dtype=torch.float64))
    assert isinstance(em.network, Ensemble) and len(em.network.members) == 3
    x = torch.randn(2, 7, 2, dtype=torch.float64)
    z = context_windows(em.encode(x), 1, 1)
    probs = torch.stack([torch.softmax(m(z).double(), -1) for m in em.network.members]).mean(0)
    assert torch.allclose(em.log_posteriors(x), probs.log(), atol=1e-5)
    # members start from different draws; member_logits stacks their raw scores
    w = [m.net[0].weight for m in em.network.members]
    assert not torch.equal(w[0], w[1])
    ml = em.member_logits(x)
    assert ml.shape == (3, 2, 7, 3) and torch.allclose(ml[1], em.network.members[1](z))
    assert _em().member_logits(x).shape == (1, 2, 7, 3)
    scripted = torch.jit.script(em.scorer())
    assert torch.allclose(scripted(x), em.log_prob(x), atol=1e-12)
    em2 = emission_from_config(em.to_config(), em.state_dict()).eval()
    assert torch.equal(em2.log_prob(x), em.log_prob(x))
    same = _em(members=3, encoding="ple", n_bins=4)  # members > 1 wraps the named network
    assert isinstance(same.network, Ensemble) and same.to_config()["network"]["member"] == "mlp"
    assert torch.equal(same.network.members[2].net[0].weight, em.network.members[2].net[0].weight)
    with pytest.raises(ValueError, match="member"):
        _em(network="ensemble", members=2, member="ensemble")
    with pytest.raises(ValueError, match="members"):
        _em(network="ensemble", members=0)


def _gini_split_brute_force(v, c, min_leaf):
    """The best single split of (v, c) by weighted Gini impurity, by trying every threshold."""
    best, best_t = None, None
    for t in np.unique(v)[:-1]:
        t_next = np.unique(v)[np.unique(v) > t][0]
        left, right = c[v <= t], c[v > t]
        if left.size < min_leaf or right.size < min_leaf:
            continue
        cost = sum(s.size - (np.bincount(s) ** 2).sum() / s.size for s in (left, right))
        if best is None or cost < best - 1e-12:
            best, best_t = cost, 0.5 * (t + t_next)
    return best_t


def test_tree_bin_edges_split_where_brute_force_gini_does():
    from hmm2torch.neural import tree_bin_edges

    rng = np.random.default_rng(0)
    for trial in range(5):
        v = np.round(rng.normal(size=40), 1)
        c = (v + rng.normal(scale=0.7, size=40) > 0).astype(int) + (v > 1.0)
        edges = tree_bin_edges(v, c, n_bins=2, min_leaf=3)
        assert edges.shape == (3,) and edges[0] == v.min() and edges[-1] == v.max()
        assert edges[1] == pytest.approx(_gini_split_brute_force(v, c, 3))
    # a clean threshold is an edge; a pure feature has no split (the top bins repeat the maximum)
    v = np.linspace(0, 1, 30)
    edges = tree_bin_edges(v, (v > 0.62).astype(int), n_bins=4)
    assert np.any(np.isclose(edges, 0.5 * (v[v <= 0.62].max() + v[v > 0.62].min())))
    assert np.all(np.diff(edges) >= 0)
    flat = tree_bin_edges(v, np.zeros(30, dtype=int), n_bins=4)
    assert np.array_equal(flat, np.array([0.0, 1.0, 1.0, 1.0, 1.0]))


def test_tree_bins_need_targets_and_round_trip():
    em = _em(encoding="ple", n_bins=4, bins="tree", context=(0, 0))
    x = torch.randn(60, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    y = (x[:, 0] > 0.3).long() * 2  # a pure split of feature 0 (state 1 never seen)
    with pytest.raises(ValueError, match="targets"):
        em.fit_normalization(x)
    em.fit_normalization(x, y)
    z = ((x - em.input_mean) / em.input_std)[:, 0]
    cut = 0.5 * (z[x[:, 0] <= 0.3].max() + z[x[:, 0] > 0.3].min())
    assert bool(torch.isclose(em.bin_edges[0], cut.double()).any())
    st = {"config": em.to_config(), "state": em.state_dict()}
    assert st["config"]["bins"] == "tree"
    em2 = emission_from_config(st["config"], st["state"]).eval()
    assert torch.equal(em.log_prob(x), em2.log_prob(x))
    assert torch.allclose(torch.jit.script(em.scorer())(x.unsqueeze(0))[0], em.log_prob(x), atol=1e-12)
    with pytest.raises(ValueError, match="bins"):
        _em(encoding="ple", bins="kmeans")


def test_steps_encoding_is_hard_indicators_at_the_interior_edges_and_exports(tmp_path):
    em = _em(encoding="steps", n_bins=4, bins="tree", context=(1, 0))
    assert em.encoded_features == 2 * 4  # the frame and 3 interior edges per feature
    x = torch.randn(80, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    y = (x[:, 0] > 0.3).long() * 2  # a pure split of feature 0
    em.fit_normalization(x, y)
    z = (x - em.input_mean) / em.input_std
    enc = em.encode(x).double()
    inner = em.bin_edges[:, 1:-1]
    for d in range(2):
        for k in range(3):
            assert torch.equal(enc[:, 2 + 3 * d + k], (z[:, d] > inner[d, k]).double())
    cut = 0.5 * (z[x[:, 0] <= 0.3, 0].max() + z[x[:, 0] > 0.3, 0].min())
    assert bool(torch.isclose(inner[0], cut).any())  # a step at the tree's threshold
    em2 = emission_from_config(em.to_config(), em.state_dict()).eval()
    assert em2.encoding == "steps" and torch.equal(em.log_prob(x), em2.log_prob(x))
    xb = x[:12].unsqueeze(0)
    assert torch.allclose(torch.jit.script(em.scorer())(xb), em.log_prob(xb), atol=1e-12)
    ort = pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    path = str(tmp_path / "steps.onnx")
    torch.onnx.export(
        em.scorer(), (xb,), path, input_names=["x"], output_names=["y"], dynamic_axes={"x": {1: "T"}}, dynamo=False
    )
    y2 = ort.InferenceSession(path).run(None, {"x": x[None, :7].numpy()})[0]
    np.testing.assert_allclose(y2, em.log_prob(x[None, :7]).detach().numpy(), atol=1e-6)


def test_emission_scale_multiplies_the_scores_exports_and_round_trips():
    """``scale`` multiplies the scaled likelihoods (network and frozen classifier alike), the
    exported scorer and a rebuilt emission carry it, and a non-positive scale is refused."""
    from sklearn.linear_model import LogisticRegression

    em = _em(alpha=0.5)
    em.set_priors(torch.tensor([1.0, 2.0, 3.0]))
    x = torch.randn(1, 9, 2, dtype=torch.float64)
    base = em.log_prob(x).detach()
    em.scale = 2.5
    assert torch.allclose(em.log_prob(x), 2.5 * base, atol=1e-12)
    assert torch.allclose(torch.jit.script(em.scorer())(x), 2.5 * base, atol=1e-12)
    again = emission_from_config(em.to_config(), em.state_dict())
    assert again.scale == 2.5 and torch.allclose(again.log_prob(x), 2.5 * base, atol=1e-12)
    for bad in (0.0, -1.0, float("inf")):
        with pytest.raises(ValueError, match="scale"):
            _em(scale=bad)
        with pytest.raises(ValueError, match="scale"):
            emission_from_config({**em.to_config(), "scale": bad})
    rng = np.random.default_rng(0)
    X = np.concatenate([rng.normal(-1, 1, (30, 2)), rng.normal(1, 1, (30, 2))])
    clf = LogisticRegression().fit(X, np.array(["a"] * 30 + ["b"] * 30))
    frozen = FrozenClassifierEmission(clf, 2, ["a", "b"], alpha=0.0)
    xf = torch.from_numpy(X[:4])[None]
    want = 3.0 * frozen.log_prob(xf)
    frozen.scale = 3.0
    assert torch.allclose(frozen.log_prob(xf), want) and frozen.to_config()["scale"] == 3.0
    with pytest.raises(ValueError, match="scale"):
        FrozenClassifierEmission(clf, 2, ["a", "b"], scale=0.0)


@pytest.mark.parametrize("decoder", ["viterbi", "posterior"])
def test_a_large_emission_scale_decodes_the_per_frame_argmax(decoder):
    """One-state label models under a grammar of any label sequence: as the emission scale grows
    the decoded labelling becomes the per-frame argmax of the scores (the oracle), which the
    unit-scale decode is not on these runs (the transitions smooth single frames away)."""
    from hmm2torch.recognition.grammar import parse_grammar
    from hmm2torch.recognition.hybrid import decode_runs, drop_self_edges
    from hmm2torch.recognition.network import compile_network
    from hmm2torch.training.hybrid import build_hybrid_models

    labels = ["a", "b", "c"]
    em = build_neural_emission(3, 2, hidden=8, layers=1, seed=3)
    em.eval()
    hm = build_hybrid_models(em, labels, 1)
    for m in hm.models.values():  # long stays: leaving after a frame costs about 4.6 nats
        m.set_params(**_stay_params(m, 0.99))
    g = drop_self_edges(parse_grammar("(a | b | c)+", models=labels))
    net = hm.attach(compile_network(g, hm.models))
    xs = [torch.randn(40, 2, dtype=torch.float64) * 3.0, torch.randn(17, 2, dtype=torch.float64) * 3.0]

    def frames(segs, T):
        out = [""] * T
        for s in segs:
            out[s.start : s.end] = [s.label] * (s.end - s.start)
        return out

    argmax = [[labels[k] for k in em.log_prob(x[None])[0].argmax(-1).tolist()] for x in xs]
    assert any(len(set(a)) > 1 for a in argmax)
    em.scale = 1.0
    unit = [frames(s, x.shape[0]) for s, x in zip(decode_runs(net, xs, em, decoder=decoder), xs)]
    assert unit != argmax
    em.scale = 1e5
    large = [frames(s, x.shape[0]) for s, x in zip(decode_runs(net, xs, em, decoder=decoder), xs)]
    assert large == argmax


def _stay_params(model, stay: float) -> dict:
    """Transition probabilities of a one-state exit model that stays with probability ``stay``
    after one frame and after longer stays alike."""
    from hmm2torch.training.hybrid import transition_probs

    p = transition_probs(model)
    return {
        "start_probs": p["start_probs"],
        "trans1": torch.full_like(p["trans1"], stay),
        "trans2": torch.full_like(p["trans2"], stay),
        "exit1": torch.full_like(p["exit1"], 1.0 - stay),
        "exit2": torch.full_like(p["exit2"], 1.0 - stay),
    }


def test_expert_product_is_the_normalised_product_and_refuses_export():
    """ExpertProductEmission: log_softmax(log p_net + w log p_forest) - alpha log p(q), times the
    scale; weight 0 is the network's own scores; it has no exportable or savable form (the
    online detector's scorer refuses it by name)."""
    from sklearn.ensemble import RandomForestClassifier

    from hmm2torch.emissions.views import IndexedEmission
    from hmm2torch.neural import ExpertProductEmission

    rng = np.random.default_rng(1)
    X = rng.normal(0, 1, (90, 2))
    y = np.array(["a", "b", "c"])[(X[:, 0] > 0).astype(int) + (X[:, 1] > 1).astype(int)]
    forest = FrozenClassifierEmission(RandomForestClassifier(5, random_state=0).fit(X, y), 2, ["a", "b", "c"])
    em = _em(alpha=0.5)
    em.set_priors(torch.tensor([1.0, 2.0, 3.0]))
    x = torch.from_numpy(X[:7])[None]
    net_lp, forest_lp = em.log_posteriors(x).detach(), forest.log_posteriors(x)
    prod = ExpertProductEmission(em, forest, 0.7, scale=2.0)
    want = 2.0 * (torch.log_softmax(net_lp + 0.7 * forest_lp, -1) - 0.5 * em.log_prior)
    assert torch.allclose(prod.log_prob(x), want, atol=1e-12)
    assert torch.allclose(prod.log_posteriors(x).exp().sum(-1), torch.ones(1, 7, dtype=torch.float64))
    assert torch.allclose(ExpertProductEmission(em, forest, 0.0).log_prob(x), em.log_prob(x), atol=1e-12)
    view = IndexedEmission(prod, torch.tensor([2, 0]))
    assert torch.allclose(view.log_prob(x), want[..., [2, 0]], atol=1e-12)
    with pytest.raises(ValueError, match="scorer"):
        prod.scorer()
    with pytest.raises(ValueError, match="to_config"):
        prod.to_config()
    with pytest.raises(ValueError, match="weight"):
        ExpertProductEmission(em, forest, -1.0)
    with pytest.raises(ValueError, match="expert"):
        ExpertProductEmission(em, FrozenClassifierEmission(forest.classifier, 2, ["a", "b"]), 1.0)
    with pytest.raises(ValueError, match="network"):
        ExpertProductEmission(forest, forest, 1.0)
