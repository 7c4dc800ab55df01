"""Scorer on hand-built cases: every kind of error, tolerance, the insertion width rule."""

import numpy as np
import pytest

from hmm2torch.recognition.paper import paper_table
from hmm2torch.recognition.scoring import (
    Event,
    align,
    confusion_rows,
    distance_width,
    format_confusion,
    format_global,
    score,
)

L = ["door", "tee"]


def kinds(pairs):
    return [p.kind for p in pairs]


def test_correct_substitution_deletion_insertion():
    ref = [Event("door", 10, 20), Event("tee", 40, 60), Event("door", 80, 90)]
    hyp = [Event("door", 11, 21), Event("door", 42, 58), Event("tee", 120, 140)]
    assert sorted(kinds(align(ref, hyp))) == ["correct", "deletion", "insertion", "substitution"]
    t = score([("r", ref, hyp)], L)
    assert t.totals == {"seen": 3, "recognized": 1, "substituted": 1, "deleted": 1, "inserted": 1}
    assert t.confusion["tee"]["door"] == 1 and t.deleted["door"] == 1 and t.inserted["tee"] == 1


def test_tolerance_and_no_overlap():
    ref = [Event("door", 10, 20)]
    hyp = [Event("door", 22, 30)]
    assert sorted(kinds(align(ref, hyp, tolerance=0))) == ["deletion", "insertion"]
    assert kinds(align(ref, hyp, tolerance=3)) == ["correct"]


def test_insertion_width_rule_with_distance():
    dist = np.arange(100) * 0.1  # 10 cm per frame
    w = distance_width(dist)
    ref = [Event("door", 10, 20)]
    narrow = Event("tee", 50, 55)  # 50 cm
    wide = Event("tee", 60, 70)  # 100 cm
    pairs = align(ref, [Event("door", 10, 20), narrow, wide], width=w, min_insertion_width=0.8)
    assert kinds(pairs) == ["correct", "ignored", "insertion"]
    t = score([("r", ref, [Event("door", 10, 20), narrow, wide])], L, min_insertion_width=0.8, widths={"r": w})
    assert t.totals["inserted"] == 1 and t.ignored_insertions == 1


def test_two_hypotheses_on_one_reference():
    ref = [Event("door", 10, 30)]
    hyp = [Event("tee", 10, 14), Event("door", 15, 30)]
    assert kinds(align(ref, hyp)) == ["insertion", "correct"]


def test_ignored_reference():
    ref = [Event("door", 10, 20), Event("skip", 40, 50)]
    hyp = [Event("door", 10, 20), Event("tee", 41, 49)]
    t = score([("r", ref, hyp)], L, ignore=["skip"])
    assert t.totals == {"seen": 1, "recognized": 1, "substituted": 0, "deleted": 0, "inserted": 0}


def test_order_does_not_matter_and_unknown_label():
    ref = [Event("tee", 40, 60), Event("door", 10, 20)]  # unsorted on purpose
    hyp = [Event("tee", 41, 60), Event("door", 10, 20)]
    assert score([("r", ref, hyp)], L).totals["recognized"] == 2
    with pytest.raises(ValueError, match="label"):
        score([("r", [Event("xx", 0, 5)], [])], L)


def test_table_orientation_paper():
    t = paper_table("rover_8")
    assert t.totals == {"seen": 135, "recognized": 118, "substituted": 15, "deleted": 2, "inserted": 90}
    rows = confusion_rows(t, {"big_rock_left": "BL"})
    # rows recognised, columns true: the paper's first row BL = 19 3 1 - - | 9
    assert rows[1][:7] == ["BL", "19", "3", "1", "0", "0", "9"]
    assert rows[-2][1:6] == ["25", "31", "32", "21", "26"]
    assert t.per_label_recognition()["big_rock_left"] == pytest.approx(76.0)
    ind = paper_table("indoor")
    assert ind.totals["seen"] == 144 and ind.totals["substituted"] == 13 and ind.totals["deleted"] == 1
    assert "rows: recognised" in format_confusion(t)
    assert "Inserted" in format_global(t)


def test_save(tmp_path):
    t = score([("r", [Event("door", 0, 5)], [Event("door", 0, 5)])], L)
    paths = t.save(tmp_path, "x")
    assert all((tmp_path / p.split("/")[-1]).exists() for p in paths)
