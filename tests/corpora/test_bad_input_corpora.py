"""Bad corpus files get a ValueError (CorpusFormatError) naming the file, and the run, key or
line where it applies; the validator reports them instead of crashing; writing fails before
anything is written."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from hmm2torch.corpora import CorpusError, CorpusFormatError, read_corpus, validate_path, write_corpus
from hmm2torch.corpora.loaders import load_table, read_ts

from corpora_helpers import assert_same, small_corpus


def _raises(match, fn, *a, **k):
    with pytest.raises(CorpusFormatError, match=match) as info:
        fn(*a, **k)
    assert isinstance(info.value, ValueError)
    return info.value


@pytest.fixture
def written(tmp_path):
    root = tmp_path / "c"
    write_corpus(small_corpus(), root)
    return root


def _manifest(root):
    return json.loads((root / "manifest.json").read_text())


def _set_manifest(root, m):
    (root / "manifest.json").write_text(m if isinstance(m, str) else json.dumps(m))


@pytest.mark.parametrize(
    "doc,match",
    [
        ("null", r"manifest\.json: the top level must be a JSON object, got null"),
        ("[1, 2]", r"manifest\.json: the top level must be a JSON object, got a list"),
        ('"text"', r"manifest\.json: the top level must be a JSON object, got a string"),
    ],
)
def test_manifest_of_the_wrong_shape(written, doc, match):
    _set_manifest(written, doc)
    _raises(match, read_corpus, written)


@pytest.mark.parametrize(
    "edit,match",
    [
        (lambda m: m["runs"][1].pop("file"), r"manifest\.json: runs\[1\] \(run 'r1'\): missing key 'file'"),
        (lambda m: m["runs"][0].pop("id"), r"manifest\.json: runs\[0\]: missing key 'id'"),
        (
            lambda m: m["runs"][2].__setitem__("file", 3),
            r"runs\[2\] \(run 'r2'\): 'file' must be a non-empty string, "
            r"got a number",
        ),
        (
            lambda m: m["runs"][0].__setitem__("n_frames", "20"),
            r"runs\[0\] \(run 'r0'\): 'n_frames' must be a "
            r"non-negative integer",
        ),
        (lambda m: m["runs"][0].__setitem__("meta", [1]), r"runs\[0\] \(run 'r0'\): 'meta' must be an object"),
        (lambda m: m.__setitem__("runs", None), r"manifest\.json: 'runs' must be a list, got null"),
        (lambda m: m["runs"].__setitem__(1, "r1"), r"manifest\.json: runs\[1\] must be an object, got a string"),
        (lambda m: m.__setitem__("sensors", {"a": 1}), r"manifest\.json: 'sensors' must be a list, got an object"),
        (lambda m: m["sensors"].__setitem__(0, None), r"manifest\.json: sensors\[0\] must be an object, got null"),
        (
            lambda m: m["sensors"][0].__setitem__("name", 7),
            r"manifest\.json: bad 'sensors' entry: .*'name' must be a "
            r"string",
        ),
        (lambda m: m["sensors"][0].__setitem__("low", "zero"), r"manifest\.json: bad 'sensors' entry: .*'low' must be"),
        (lambda m: m.__setitem__("label_sets", ["x"]), r"manifest\.json: 'label_sets' must be an object"),
        (
            lambda m: m["label_sets"].__setitem__("side", "xy"),
            r"manifest\.json: label_sets\['side'\] must be a list of "
            r"strings",
        ),
        (lambda m: m.__setitem__("splits", []), r"manifest\.json: 'splits' must be an object"),
        (
            lambda m: m["splits"].__setitem__("train", "r0"),
            r"manifest\.json: splits\['train'\] must be a list of run ids",
        ),
        (lambda m: m["splits"].__setitem__("train", ["r9"]), r"manifest\.json: .*split 'train' names unknown runs"),
        (
            lambda m: m.__setitem__("aux", [{"unit": "m"}]),
            r"manifest\.json: aux\[0\] must be an object with a string "
            r"'name'",
        ),
        (lambda m: m.__setitem__("frame_period", "fast"), r"manifest\.json: 'frame_period' must be a number or null"),
        (lambda m: m.__setitem__("name", None), r"manifest\.json: 'name' must be a string, got null"),
        (lambda m: m.pop("label_sets"), r"manifest\.json: missing key 'label_sets'"),
        (lambda m: m.__setitem__("format_version", 7), r"manifest\.json: format_version 7 not supported"),
    ],
)
def test_manifest_entries_of_the_wrong_type(written, edit, match):
    m = _manifest(written)
    edit(m)
    _set_manifest(written, m)
    _raises(match, read_corpus, written)


def test_non_utf8_manifest_names_file_and_line(written):
    text = (written / "manifest.json").read_bytes()
    bad = text.replace(b'"toy"', b'"t\xffy"', 1)
    (written / "manifest.json").write_bytes(bad)
    line = bad[: bad.index(b"\xff")].count(b"\n") + 1
    _raises(rf"manifest\.json:{line}: not a UTF-8 text file \(byte 0xff at offset \d+", read_corpus, written)


def test_non_utf8_run_csv_names_file_and_line(written):
    f = written / "runs" / "r1.csv"
    lines = f.read_bytes().split(b"\n")
    lines[3] = b"\xc3\x28" + lines[3]
    f.write_bytes(b"\n".join(lines))
    _raises(r"runs/r1\.csv:4: not a UTF-8 text file \(byte 0xc3", read_corpus, written)


def test_non_utf8_segments_csv(written):
    f = written / "segments.csv"
    f.write_bytes(f.read_bytes() + b"r0,side,0,1,\xe9t\xe9,0,0\n")
    _raises(r"segments\.csv:\d+: not a UTF-8 text file", read_corpus, written)


def test_missing_files_name_the_file_and_run(written, tmp_path):
    os.remove(written / "runs" / "r2.csv")
    _raises(r"runs/r2\.csv: cannot open \(No such file", read_corpus, written)
    os.remove(written / "segments.csv")
    _raises(r"segments\.csv: cannot open", read_corpus, written)
    _raises(r"nowhere/manifest\.json: cannot open", read_corpus, tmp_path / "nowhere")
    write_corpus(small_corpus(), written, overwrite=True)
    m = _manifest(written)
    m["runs"][0]["file"] = "runs"  # a directory
    _set_manifest(written, m)
    _raises(r"c/runs: is a directory, expected a file \(run 'r0'\)|c/runs: is a directory", read_corpus, written)


@pytest.mark.parametrize("damage", ["truncate", "garbage", "empty"])
def test_truncated_or_corrupt_parquet(tmp_path, damage):
    pytest.importorskip("pyarrow")
    root = tmp_path / "c"
    write_corpus(small_corpus(), root, fmt="parquet")
    f = root / "runs" / "r1.parquet"
    data = f.read_bytes()
    f.write_bytes(
        {"truncate": data[: len(data) // 2], "garbage": b"PAR1" + b"\x00" * 64 + b"PAR1", "empty": b""}[damage]
    )
    _raises(r"runs/r1\.parquet: not a readable Parquet file", read_corpus, root)
    issues = validate_path(root)
    assert [(i.kind, i.run) for i in issues if i.kind == "read_error"] == [("read_error", "r1")]
    assert "r1.parquet" in issues[0].message


def test_missing_parquet_run(tmp_path):
    pytest.importorskip("pyarrow")
    root = tmp_path / "c"
    write_corpus(small_corpus(), root, fmt="parquet")
    os.remove(root / "runs" / "r0.parquet")
    _raises(r"runs/r0\.parquet: cannot open \(no such file\)", read_corpus, root)


def test_validate_path_reports_unreadable_files(written):
    f = written / "runs" / "r1.csv"
    f.write_bytes(b"\xff\xfe" + f.read_bytes())
    issues = validate_path(written)
    errors = [i for i in issues if i.kind == "read_error"]
    assert len(errors) == 1 and errors[0].run == "r1" and "r1.csv:1: not a UTF-8" in errors[0].message
    # the other runs are still validated (clean: nothing else reported)
    assert issues == errors
    for doc in ("null", "[]", '{"format_version": 1, "name": "x", "sensors": [], "label_sets": {}, "runs": [{}]}'):
        _set_manifest(written, doc)
        issues = validate_path(written)
        assert len(issues) == 1 and issues[0].kind == "read_error" and "manifest.json" in issues[0].message
    (written / "manifest.json").write_bytes(b"\xff")
    [issue] = validate_path(written)
    assert issue.kind == "read_error" and "manifest.json:1: not a UTF-8" in issue.message


def test_meta_that_cannot_be_json_names_run_and_key(tmp_path):
    c = small_corpus()
    c.runs[1].meta["calibration"] = object()
    with pytest.raises(
        CorpusError,
        match=r"run 'r1': meta\['calibration'\] cannot be written as JSON "
        r"\(builtins.object is not JSON serialisable\)",
    ):
        write_corpus(c, tmp_path / "c")
    assert not os.listdir(tmp_path)  # nothing written
    c = small_corpus()
    c.runs[0].meta[(1, 2)] = "pair"
    with pytest.raises(CorpusError, match=r"run 'r0': meta key \(1, 2\) is not a string"):
        write_corpus(c, tmp_path / "c")
    c = small_corpus()
    c.generator["rng"] = np.random.default_rng(0)
    with pytest.raises(CorpusError, match=r"corpus 'toy': generator\['rng'\] cannot be written as JSON"):
        write_corpus(c, tmp_path / "c")
    # an existing corpus is not touched by a failing overwrite
    good = small_corpus(seed=3)
    write_corpus(good, tmp_path / "c")
    with pytest.raises(CorpusError, match="generator"):
        write_corpus(c, tmp_path / "c", overwrite=True)
    assert sorted(os.listdir(tmp_path)) == ["c"]
    assert_same(good, read_corpus(tmp_path / "c"))


def test_loaders_name_the_file(tmp_path):
    f = tmp_path / "t.csv"
    f.write_bytes(b"a,b\n1,2\n3,\xff\n")
    _raises(r"t\.csv:3: not a UTF-8 text file", load_table, f, ["a", "b"])
    ts = tmp_path / "x.ts"
    ts.write_bytes(b"@problemName x\n@classLabel true a b\n@data\n1,2:\xff\n")
    _raises(r"x\.ts:4: not a UTF-8 text file", read_ts, ts)
    _raises(r"missing\.csv: cannot open", load_table, tmp_path / "missing.csv", ["a"])
