"""A hybrid recogniser (network emission in a compiled network) through the deployment path:
TorchScript and ONNX artefacts equal the eager decoder, online pushes equal offline decoding."""

import pytest
import torch

from hmm2torch.deploy import Recogniser, export, load_detector
from hmm2torch.features import FeaturePipeline, Normalize
from hmm2torch.neural import build_neural_emission
from hmm2torch.recognition.grammar import parse_grammar
from hmm2torch.recognition.network import compile_network
from hmm2torch.training.hybrid import Seg, build_hybrid_models, frame_train

RAW = ["s0", "s1", "s2"]


def _hybrid(seed=0, encoding="ple", bins="quantile"):
    g = torch.Generator().manual_seed(seed)
    segs, xs, t, k = [], [], 0, 0
    while t < 300:
        L = int(torch.randint(4, 15, (1,), generator=g))
        segs.append(Seg(t, t + L, "abc"[k % 3]))
        xs.append(torch.randn(L, 3, generator=g) * 0.8 + torch.tensor([2.0, -1.0, 0.5]) * (k % 3))
        t, k = t + L, k + 1
    raw = torch.cat(xs)
    pipe = FeaturePipeline([Normalize()])
    pipe.bind(RAW)
    pipe.fit([raw])
    feats = pipe(raw).double()
    em = build_neural_emission(
        6, 3, hidden=16, layers=1, encoding=encoding, bins=bins, n_bins=4, ring_pool=[3], seed=seed
    )
    hm = build_hybrid_models(em, ["a", "b", "c"], 2)
    frame_train(hm, [(feats, segs)], None, n_rounds=1, max_epochs=3, lr=1e-2)
    gr = parse_grammar("(a | b | c)+", models=["a", "b", "c"])
    net = hm.attach(compile_network(gr, hm.models, entry_penalty=-0.5))
    rec = Recogniser(
        pipe,
        net.model,
        net.model_of_state,
        list(net.labels),
        [{"name": n, "unit": "m"} for n in RAW],
        frame_period=0.1,
        decode_params=net.decode_params,
        segment_pairs=net.entry_pair,
    )
    return rec, raw


@pytest.mark.parametrize("encoding, bins", [("ple", "quantile"), ("steps", "tree")])
def test_torchscript_and_onnx_artefacts_equal_eager(tmp_path, encoding, bins):
    rec, raw = _hybrid(encoding=encoding, bins=bins)
    x = raw[:230]
    labels, states, score = rec.decode(x)
    ref = [tuple(s) for s in rec.segments(x)]
    paths = export(rec, str(tmp_path), "det", max_lag=60, onnx_window=8 if _have_onnx() else None)
    ts = torch.jit.load(paths["torchscript"])
    l2, s2, sc2, seg2 = ts(x)
    assert torch.equal(l2, labels) and torch.equal(s2, states)
    assert abs(float(sc2) - float(score)) <= 1e-6 * max(1.0, abs(float(score)))
    det = load_detector(paths["metadata"], runtime="torchscript")
    ev = det.run(x.numpy(), chunk=7)  # online pushes of 7 frames
    assert [(e.label, e.start, e.end) for e in ev] == ref
    if _have_onnx():
        det = load_detector(paths["metadata"], runtime="onnx")
        ev = det.run(x.numpy(), chunk=13)
        assert [(e.label, e.start, e.end) for e in ev] == ref


def _have_onnx() -> bool:
    try:
        import onnx  # noqa: F401
        import onnxruntime  # noqa: F401

        return True
    except ImportError:
        return False
