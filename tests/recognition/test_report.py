"""The docs sections come from run folders: report.json fragments written by a job, applied by
hmm2-report (sections, table rows, the duration figure, the newest run of each); the typed
config's overrides and round trip; the summary comparison of the before/after guard."""

import importlib.util
import json
import os
import time

import pytest

from hmm2torch.experiments.config import RecognizeConfig, override, plain, to_recognize_config
from hmm2torch.experiments.recognize.report import REPORT_FILE, write_report
from hmm2torch.experiments.report import apply_reports, find_reports, latest_reports, main

from recognition_helpers import recognize_cfg


def _section(body, image=None):
    return {"kind": "section", "path": "docs/r.md", "section": "exp", "body": body, "image": image}


def _row(key, cell):
    return {
        "kind": "row",
        "path": "docs/r.md",
        "section": "sel",
        "header": ["job overrides", "score"],
        "row_key": key,
        "cells": [cell],
        "preamble": "rows by job",
    }


def test_reports_write_sections_rows_and_the_figure(tmp_path):
    root = tmp_path / "repo"
    (root / "docs").mkdir(parents=True)
    (root / "docs" / "r.md").write_text("# title\n\nhand-written text\n")
    runs = tmp_path / "outputs"
    for d in ("a", "b", "c", "multi/0_x=1", "multi/1_x=2"):
        (runs / d).mkdir(parents=True)
    write_report(runs / "a", [_section("first", image="fig.png")])
    (runs / "a" / "fig.png").write_bytes(b"png")
    write_report(runs / "multi" / "0_x=1", [_row("x=1", "10.0")])
    write_report(runs / "multi" / "1_x=2", [_row("x=2", "20.0")])
    assert write_report(runs / "b", []) is None and not (runs / "b" / REPORT_FILE).exists()
    done = apply_reports(find_reports([runs / "a", runs / "multi"]), root)
    assert [s for s, _ in done] == ["exp", "sel", "sel"]
    text = (root / "docs" / "r.md").read_text()
    assert text.startswith("# title\n\nhand-written text\n")
    assert "<!-- generated:exp -->\nfirst\n\n![duration pmfs, exp](img/exp_duration.png)\n" in text
    assert (root / "docs" / "img" / "exp_duration.png").read_bytes() == b"png"
    assert "| `x=1` | 10.0 |\n| `x=2` | 20.0 |" in text and text.count("rows by job") == 1
    write_report(runs / "c", [_section("second")])  # a newer run of the same section
    t = time.time() + 5
    os.utime(runs / "c" / REPORT_FILE, (t, t))
    newest = latest_reports(runs)
    assert runs / "a" / REPORT_FILE not in newest and runs / "c" / REPORT_FILE in newest
    assert main(["--latest", str(runs), "--root", str(root)]) == 0
    text = (root / "docs" / "r.md").read_text()
    assert "<!-- generated:exp -->\nsecond\n<!-- end generated:exp -->" in text and "first" not in text
    with pytest.raises(ValueError, match="no report.json"):
        find_reports([tmp_path / "repo"])
    with pytest.raises(ValueError, match="not a run folder"):
        find_reports([tmp_path / "nowhere"])


def test_override_and_round_trip_through_plain_data(tmp_path):
    cfg = to_recognize_config(recognize_cfg(tmp_path, ["experiment=rover_8"]))
    assert isinstance(cfg, RecognizeConfig) and cfg.validation.folds == 5 and cfg.hmm.n_states == 8
    other = override(cfg, {"em.normalization": "first_order", "hmm.n_states": "3"})
    assert other.em.normalization == "first_order" and other.hmm.n_states == 3
    assert cfg.em.normalization == "second_order"  # the original is left alone
    for bad, key in (({"em.n_iters": 3}, "n_iters"), ({"hmm.n_states": "many"}, "hmm.n_states")):
        with pytest.raises(ValueError, match=key):
            override(cfg, bad)
    again = to_recognize_config(json.loads(json.dumps(plain(cfg))))  # as a checkpoint stores it
    assert again == cfg
    assert isinstance(again.features, dict) and isinstance(again.logger, dict)  # nodes Hydra instantiates


def _compare():
    path = os.path.join(os.path.dirname(__file__), "..", "..", "scripts", "compare_summaries.py")
    spec = importlib.util.spec_from_file_location("compare_summaries", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_summary_comparison_ignores_timings_and_paths_only():
    c = _compare()
    a = {"rates": {"recognized": 80.0}, "timings": {"total_s": 1.0}, "cache": {"dir": "/a", "corpus": False}}
    b = {"rates": {"recognized": 80.0}, "timings": {"total_s": 9.0}, "cache": {"dir": "/b", "corpus": False}}
    assert c.differences(a, b) == []
    b["rates"]["recognized"] = 80.1
    b["cache"]["corpus"] = True
    b["rows"] = [1]
    assert c.differences(a, b) == [
        "cache.corpus: False != True",
        "rates.recognized: 80.0 != 80.1",
        "rows: only in after",
    ]
    assert c.differences({"x": [1.0, float("nan")]}, {"x": [1.0 + 1e-12, float("nan")]}, rtol=1e-9) == []
