"""Export checks its optional packages before any work and writes its folder atomically: a failure
at any point leaves the target folder as it was (absent, or with its old files byte for byte)."""

from __future__ import annotations

import importlib
import os
import sys

import pytest
from omegaconf import OmegaConf

from deploy_helpers import make_recogniser
from hmm2torch.deploy import export
from hmm2torch.experiments.export import check_packages

export_module = importlib.import_module("hmm2torch.deploy.export")  # the package's `export` is the function


def _snapshot(folder):
    return {
        os.path.relpath(os.path.join(d, f), folder): open(os.path.join(d, f), "rb").read()
        for d, _, files in os.walk(folder)
        for f in files
    }


def test_onnx_export_without_onnx_is_refused_before_any_work(tmp_path, monkeypatch):
    rec = make_recogniser("diag", m=1)
    monkeypatch.setitem(sys.modules, "onnx", None)  # the package is not importable
    with pytest.raises(ValueError, match=r"onnx_window: .*needs onnx .*hmm2torch\[deploy\]"):
        export(rec, str(tmp_path / "art"), "det", onnx_window=8)
    assert sorted(os.listdir(tmp_path)) == []


def test_the_job_checks_onnx_and_onnxruntime_first(monkeypatch):
    cfg = OmegaConf.create({"onnx": {"window": 10}, "check": {"enabled": True}})
    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    with pytest.raises(SystemExit, match=r"onnx.window=10: .*needs onnxruntime"):
        check_packages(cfg)
    check_packages(OmegaConf.create({"onnx": {"window": 10}, "check": {"enabled": False}}))  # onnx alone
    check_packages(OmegaConf.create({"onnx": {"window": None}, "check": {"enabled": True}}))  # TorchScript only


def _fail(*args, **kwargs):
    raise RuntimeError("disk full")


def test_a_failure_midway_leaves_no_folder_and_no_temporary(tmp_path, monkeypatch):
    rec = make_recogniser("diag", m=1)
    monkeypatch.setattr(export_module, "stamp_metadata", _fail)  # after the .pt and the host copy
    with pytest.raises(RuntimeError, match="disk full"):
        export(rec, str(tmp_path / "art"), "det", onnx_window=None)
    assert sorted(os.listdir(tmp_path)) == []


def test_a_failure_midway_leaves_an_existing_folder_as_it_was(tmp_path, monkeypatch):
    rec = make_recogniser("diag", m=1)
    out = tmp_path / "art"
    export(rec, str(out), "det", onnx_window=None)
    (out / "notes.txt").write_text("mine")
    before = _snapshot(out)
    monkeypatch.setattr(export_module, "stamp_metadata", _fail)
    with pytest.raises(RuntimeError, match="disk full"):
        export(make_recogniser("diag", m=1, seed=5), str(out), "det", onnx_window=None)
    assert _snapshot(out) == before
    assert sorted(os.listdir(tmp_path)) == ["art"]


def test_a_new_folder_appears_whole_and_readable(tmp_path):
    rec = make_recogniser("diag", m=1)
    paths = export(rec, str(tmp_path / "sub" / "art"), "det", onnx_window=None)
    out = tmp_path / "sub" / "art"
    assert sorted(os.listdir(out)) == ["det.json", "det.pt", "detector_host.py"]
    assert {os.path.dirname(p) for p in paths.values()} == {str(out)}
    assert oct(os.stat(out).st_mode & 0o777) == "0o755"
    assert sorted(os.listdir(tmp_path / "sub")) == ["art"]
