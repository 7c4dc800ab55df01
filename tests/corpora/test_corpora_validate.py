"""The validator reports each kind of defect with run, frame and column."""

from __future__ import annotations

import numpy as np

from hmm2torch.corpora import Segment, validate_corpus, validate_path, write_corpus

from corpora_helpers import small_corpus


def kinds(issues):
    return sorted({i.kind for i in issues})


def test_clean_corpus_has_no_issues():
    assert validate_corpus(small_corpus()) == []


def test_each_defect_is_reported_where_it_is():
    c = small_corpus()
    r0, r1, r2 = c.runs
    n0 = r0.n_frames
    r0.tracks["side"] = [Segment(0, 5, "x"), Segment(7, n0, "y")]  # gap 5..7
    r1.tracks["side"] = [Segment(0, 10, "x"), Segment(8, r1.n_frames, "y")]  # overlap at 8
    r2.tracks["other"] = [Segment(0, r2.n_frames, "zebra")]  # unknown label
    r0.frames[3, 1] = np.nan
    r1.frames[6, 0] = 11.5  # above 10 inch
    r2.frames[2, 0] = -1.0
    issues = validate_corpus(c)
    by_kind = {k: [i for i in issues if i.kind == k] for k in kinds(issues)}
    assert kinds(issues) == ["gap", "nan", "out_of_range", "overlap", "unknown_label"]
    assert [(i.run, i.frame, i.track) for i in by_kind["gap"]] == [("r0", 5, "side")]
    assert [(i.run, i.frame, i.track) for i in by_kind["overlap"]] == [("r1", 8, "side")]
    assert [(i.run, i.frame, i.track) for i in by_kind["unknown_label"]] == [("r2", 0, "other")]
    assert [(i.run, i.frame, i.column) for i in by_kind["nan"]] == [("r0", 3, "b")]
    assert sorted((i.run, i.frame, i.column) for i in by_kind["out_of_range"]) == [("r1", 6, "a"), ("r2", 2, "a")]
    assert all(str(i).startswith(f"[{i.kind}]") and i.run in str(i) for i in issues)


def test_gap_at_end_missing_track_bad_time_and_read_errors(tmp_path):
    c = small_corpus()
    r0 = c.runs[0]
    r0.tracks["side"] = r0.tracks["side"][:-1]
    del c.runs[1].tracks["other"]
    c.runs[2].time[4] = c.runs[2].time[3]
    issues = validate_corpus(c)
    assert kinds(issues) == ["gap", "missing_track", "time_order"]
    assert [i.frame for i in issues if i.kind == "time_order"] == [4]
    write_corpus(small_corpus(), tmp_path / "c")
    assert validate_path(tmp_path / "c") == []
    (tmp_path / "c" / "runs" / "r0.csv").write_text("time,a\n1,2\n")
    bad = validate_path(tmp_path / "c")
    assert [i.kind for i in bad] == ["read_error"] and "r0.csv:1: missing columns" in bad[0].message
