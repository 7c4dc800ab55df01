"""Exported artefacts equal the eager model (labels identical, scores within 1e-5), load in a
process that never imported hmm2torch, and reject corrupt or mismatched files."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch

from helpers import RAW, make_recogniser, sample_frames
from hmm2torch.deploy import Detector, Recogniser, export, load_detector, load_torchscript, read_metadata

CASES = [("diag", 1, torch.float64), ("diag", 2, torch.float32), ("full", 2, torch.float64),
         ("full", 1, torch.float32), ("spherical", 2, torch.float32)]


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
    assert close(float(score), ref_score)      # (diag/spherical float64: bit-identical)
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
    assert set(meta["files"]) == {"torchscript", "onnx"}


def test_fresh_process_without_hmm2torch(exported, tmp_path):
    rec, paths = exported
    x = sample_frames(rec, 200, seed=9)
    torch.save(x, tmp_path / "x.pt")
    script = (
        "import sys, json, torch\n"
        f"m = torch.jit.load({paths['torchscript']!r})\n"
        f"x = torch.load({str(tmp_path / 'x.pt')!r})\n"
        "labels, states, score, segs = m(x)\n"
        "ev = []\n"
        "for t in range(x.shape[0]):\n"
        "    ev += m.push(x[t])\n"
        "ev += m.flush()\n"
        "assert 'hmm2torch' not in sys.modules, 'hmm2torch was imported'\n"
        "print(json.dumps({'labels': labels.tolist(), 'score': float(score), 'names': list(m.label_names),"
        " 'events': [list(e) for e in ev]}))\n")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env,
                         cwd=str(tmp_path), timeout=120)
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout.strip().splitlines()[-1])
    ref_l, _, ref_score, ref_seg = eager(rec, x)
    assert out["labels"] == ref_l.tolist()
    assert close(out["score"], ref_score)
    assert [tuple(e[:3]) for e in out["events"]] == ref_seg
    assert out["names"] == rec.label_names


@pytest.mark.parametrize("window", [1, 8])
def test_onnx_equals_eager(window, tmp_path):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    rec = make_recogniser("diag", m=2, dtype=torch.float32, seed=5)
    x = sample_frames(rec, 230, seed=6)      # not a multiple of the window: a short last window
    _, _, ref_score, ref_seg = eager(rec, x)
    paths = export(rec, str(tmp_path), "det", max_lag=60, onnx_window=window)
    det = load_detector(paths["metadata"], runtime="onnx")
    for chunk in (1, 13):
        ev = det.run(x.numpy(), chunk=chunk)
        assert [(e.label, e.start, e.end) for e in ev] == ref_seg
        assert close(det.score(), ref_score)
        assert det.n_forced == 0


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
