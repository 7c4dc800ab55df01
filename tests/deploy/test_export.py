"""Exported artefacts equal the eager model (labels identical, scores within 1e-5), run through
the copied host in a process that never imported hmm2torch (the ONNX one in a process where torch
cannot be imported), and reject corrupt or mismatched files."""

from __future__ import annotations

import json
import os

import pytest
import torch

from deploy_helpers import RAW, WITHOUT_TORCH, make_recogniser, run_python, sample_frames
from hmm2torch.deploy import Detector, Recogniser, export, load_detector, load_torchscript, read_metadata

CASES = [
    ("diag", 1, torch.float64),
    ("diag", 2, torch.float32),
    ("full", 2, torch.float64),
    ("full", 1, torch.float32),
    ("spherical", 2, torch.float32),
]


def close(a: float, b: float) -> bool:
    return abs(a - b) <= 1e-5 * max(1.0, abs(b))


def eager(rec, x):
    labels, states, score = rec.decode(x)
    return labels, states, float(score), [tuple(s) for s in rec.segments(x)]


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    rec = make_recogniser("full", m=2, dtype=torch.float32)
    out = tmp_path_factory.mktemp("art")
    return rec, export(rec, str(out), "det", max_lag=40, onnx_window=8)


@pytest.mark.parametrize("cov,m,dtype", CASES)
def test_torchscript_equals_eager(cov, m, dtype, tmp_path):
    rec = make_recogniser(cov, m=m, dtype=dtype, seed=3)
    x = sample_frames(rec, 250, seed=4)
    ref_l, ref_s, ref_score, ref_seg = eager(rec, x)
    paths = export(rec, str(tmp_path), "det", max_lag=60, onnx_window=None)
    mod, meta = load_torchscript(paths["torchscript"])
    labels, states, score, segs = mod(x)
    assert torch.equal(labels, ref_l) and torch.equal(states, ref_s)
    assert close(float(score), ref_score)  # (diag/spherical float64: bit-identical)
    names = meta["label_names"]
    assert [(names[l], s, e) for l, s, e in segs.tolist()] == ref_seg
    # the streaming call of the artefact gives the same features and score
    det = Detector(mod)
    ev = det.run(x, chunk=5)
    assert [(e.label, e.start, e.end) for e in ev] == ref_seg
    assert close(det.score(), ref_score)


def test_metadata(exported):
    rec, paths = exported
    meta = read_metadata(paths["metadata"])
    assert meta["sensor_names"] == RAW and meta["units"] == ["m"] * 4
    assert meta["label_names"] == rec.label_names
    assert meta["frame_rate_hz"] == pytest.approx(4.0)
    assert {"torch", "python"} <= set(meta["versions"])
    assert set(meta["files"]) == {"torchscript", "onnx", "host"}
    for path in paths.values():  # written through hmm2torch.io_utils.atomic_write
        assert os.stat(path).st_mode & 0o777 == 0o644, path


def test_fresh_process_without_hmm2torch(exported, tmp_path):
    rec, paths = exported
    x = sample_frames(rec, 200, seed=9)
    torch.save(x, tmp_path / "x.pt")
    art = os.path.dirname(paths["torchscript"])
    out = run_python(
        "import sys, json, torch\n"
        f"sys.path.insert(0, {art!r})\n"
        "from detector_host import load_detector\n"
        f"det = load_detector({paths['torchscript']!r})\n"
        f"x = torch.load({str(tmp_path / 'x.pt')!r})\n"
        "labels, states, score, segs = det.decoder(x)\n"
        "ev = []\n"
        "for t in range(x.shape[0]):\n"
        "    ev += det.push(x[t])\n"
        "ev += det.flush()\n"
        "assert not [m for m in sys.modules if m.startswith('hmm2torch')], 'hmm2torch was imported'\n"
        "print(json.dumps({'labels': labels.tolist(), 'score': float(score), 'names': det.label_names,"
        " 'events': [list(e) for e in ev]}))\n",
        cwd=tmp_path,
    )
    ref_l, _, ref_score, ref_seg = eager(rec, x)
    assert out["labels"] == ref_l.tolist()
    assert close(out["score"], ref_score)
    assert [tuple(e[:3]) for e in out["events"]] == ref_seg
    assert out["names"] == rec.label_names


NO_TORCH = (
    WITHOUT_TORCH
    + """
host = load_host(sys.argv[1])
try:
    import torch  # noqa: F401
    raise SystemExit("torch could be imported")
except ImportError:
    pass
x = np.load(sys.argv[2])
out = {}
for w in ("w1", "w8"):
    det = host.load_detector(sys.argv[1] + f"/{w}.json", runtime="onnx")
    ev = []
    for t in range(x.shape[0]):
        ev += det.push(x[t])
    ev += det.flush()
    out[w] = {"events": [list(e) for e in ev], "forced": det.n_forced, "score": det.score()}
print_json(out)
"""
)


@pytest.mark.parametrize("max_lag", [5, 400])
def test_onnx_host_without_torch(max_lag, tmp_path):
    """The copied host runs the ONNX artefact with numpy + onnxruntime alone (torch and hmm2torch
    blocked): the features equal the torch StreamingDecoder's (window 1: also the frame each was
    emitted at; window 8: emitted at the end of a window), short lags with forced decisions included."""
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    import numpy as np

    rec = make_recogniser("diag", m=2, dtype=torch.float64, seed=21)
    x = sample_frames(rec, 300, seed=22)
    for w in (1, 8):
        export(rec, str(tmp_path), f"w{w}", max_lag=max_lag, onnx_window=w)
    np.save(tmp_path / "x.npy", x.numpy())
    out = run_python(NO_TORCH, [tmp_path, tmp_path / "x.npy"], cwd=tmp_path)
    det = Detector(rec.decoder(max_lag=max_lag))
    ref = det.run(x)
    assert (det.n_forced > 0) == (max_lag == 5)
    assert [tuple(e) for e in out["w1"]["events"]] == [tuple(e) for e in ref]
    assert [tuple(e[:3]) for e in out["w8"]["events"]] == [tuple(e[:3]) for e in ref]
    for w in ("w1", "w8"):
        assert out[w]["forced"] == det.n_forced
        assert close(out[w]["score"], det.score())


@pytest.mark.parametrize("window", [1, 8])
def test_onnx_equals_eager(window, tmp_path):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    rec = make_recogniser("diag", m=2, dtype=torch.float32, seed=5)
    x = sample_frames(rec, 230, seed=6)  # not a multiple of the window: a short last window
    _, _, ref_score, ref_seg = eager(rec, x)
    paths = export(rec, str(tmp_path), "det", max_lag=60, onnx_window=window)
    det = load_detector(paths["metadata"], runtime="onnx")
    for chunk in (1, 13):
        ev = det.run(x.numpy(), chunk=chunk)
        assert [(e.label, e.start, e.end) for e in ev] == ref_seg
        assert close(det.score(), ref_score)
        assert det.n_forced == 0


def test_regression_slope_features_stream_and_export_like_eager(tmp_path):
    """A Derivative over 6 frames needs 5 frames of history: the streaming decoder, the TorchScript
    artefact and the ONNX window (with its context rows) give the offline segments and score."""
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    rec = make_recogniser("diag", m=2, dtype=torch.float32, seed=8, derivative_window=6)
    x = sample_frames(rec, 230, seed=9)
    _, _, ref_score, ref_seg = eager(rec, x)
    assert rec.decoder(max_lag=60).context_rows == 5
    assert [(e.label, e.start, e.end) for e in Detector(rec.decoder(max_lag=60)).run(x, chunk=7)] == ref_seg
    paths = export(rec, str(tmp_path), "det", max_lag=60, onnx_window=8)
    mod, _ = load_torchscript(paths["torchscript"])
    assert [(e.label, e.start, e.end) for e in Detector(mod).run(x, chunk=5)] == ref_seg
    det = load_detector(paths["metadata"], runtime="onnx")
    for chunk in (1, 13):
        ev = det.run(x.numpy(), chunk=chunk)
        assert [(e.label, e.start, e.end) for e in ev] == ref_seg
        assert close(det.score(), ref_score)


# ----------------------------------------------------------------------------------------
# bad artefacts


def test_corrupt_torchscript(exported, tmp_path):
    _, paths = exported
    data = open(paths["torchscript"], "rb").read()
    bad = tmp_path / "trunc.pt"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="trunc.pt"):
        load_torchscript(str(bad))
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a zip file at all")
    with pytest.raises(ValueError, match="junk.pt"):
        load_torchscript(str(junk))
    with pytest.raises(ValueError, match="no file"):
        load_torchscript(str(tmp_path / "missing.pt"))


def test_wrong_version_and_foreign_module(exported, tmp_path):
    _, paths = exported
    extra = {"metadata.json": ""}
    m = torch.jit.load(paths["torchscript"], _extra_files=extra)
    meta = json.loads(extra["metadata.json"])
    meta["format_version"] = 999
    p = tmp_path / "v999.pt"
    m.save(str(p), _extra_files={"metadata.json": json.dumps(meta)})
    with pytest.raises(ValueError, match=r"v999.pt.*version 999"):
        load_torchscript(str(p))
    other = torch.jit.script(torch.nn.Linear(2, 2))
    q = tmp_path / "linear.pt"
    other.save(str(q))
    with pytest.raises(ValueError, match="linear.pt.*not a hmm2torch-detector"):
        load_torchscript(str(q))


def test_mismatched_sensors(exported):
    _, paths = exported
    with pytest.raises(ValueError, match="expects 4 sensors"):
        load_torchscript(paths["torchscript"], n_inputs=5)
    with pytest.raises(ValueError, match="in this order"):
        load_torchscript(paths["metadata"], sensors=["s1", "s0", "s2", "s3"])
    det = load_detector(paths["torchscript"])
    with pytest.raises(ValueError, match="frames"):
        det.push(torch.zeros(3, 5))


def test_metadata_mismatch_and_corrupt_json(exported, tmp_path):
    _, paths = exported
    meta = json.load(open(paths["metadata"]))
    meta["files"]["torchscript"]["sha256"] = "0" * 64
    d = os.path.dirname(paths["metadata"])
    p = os.path.join(d, "tampered.json")
    json.dump(meta, open(p, "w"))
    with pytest.raises(ValueError, match="SHA-256"):
        load_torchscript(p)
    c = tmp_path / "broken.json"
    c.write_text("{not json")
    with pytest.raises(ValueError, match="broken.json"):
        read_metadata(str(c))


def test_corrupt_onnx(exported, tmp_path):
    pytest.importorskip("onnxruntime")
    rec, paths = exported
    import shutil

    d = tmp_path / "copy"
    shutil.copytree(os.path.dirname(paths["metadata"]), d)
    onnx_path = d / "det.onnx"
    onnx_path.write_bytes(onnx_path.read_bytes()[:100])
    with pytest.raises(ValueError, match="det.onnx.*SHA-256"):
        load_detector(str(d / "det.json"), runtime="onnx")
    with pytest.raises(ValueError, match="runtime"):
        load_detector(paths["metadata"], runtime="tvm")


def test_checkpoint_round_trip_and_corrupt(tmp_path):
    rec = make_recogniser("full", m=2, dtype=torch.float32, seed=7)
    p = rec.save(str(tmp_path / "rec.pt"))
    back = Recogniser.load(p)
    x = sample_frames(rec, 150, seed=8)
    a, b = rec.decode(x), back.decode(x)
    assert torch.equal(a[0], b[0]) and float(a[2]) == float(b[2])
    (tmp_path / "bad.pt").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="bad.pt"):
        Recogniser.load(str(tmp_path / "bad.pt"))
    torch.save({"format": "something-else"}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="other.pt.*not a hmm2torch-recogniser"):
        Recogniser.load(str(tmp_path / "other.pt"))
