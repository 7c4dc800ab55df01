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


# ----------------------------------------------------------------------------------------
# floors: nesting, field sizes, non-regular files, non-finite readings


def _no_hang(seconds=20):
    """Fail (instead of blocking the suite) when the body waits on a file for ``seconds``."""
    import signal

    def boom(*_):
        raise AssertionError("the reader blocked on a non-regular file")

    signal.signal(signal.SIGALRM, boom)
    signal.alarm(seconds)


def _cancel_alarm():
    import signal

    signal.alarm(0)


def test_deeply_nested_manifest_is_refused_without_recursion(written):
    m = _manifest(written)
    m["runs"][0]["meta"] = {"deep": json.loads("[" * 50 + "]" * 50)}  # within the bound: loads
    _set_manifest(written, m)
    assert read_corpus(written).runs[0].meta == m["runs"][0]["meta"]
    text = (written / "manifest.json").read_text()
    _set_manifest(written, text.replace('"meta": ', '"meta": ' + "[" * 5000 + "]" * 5000 + ', "x": ', 1))
    e = _raises(r"manifest\.json: JSON nested \d+ levels deep \(at most 64 accepted\)", read_corpus, written)
    assert not isinstance(e, RecursionError)


def test_integers_over_the_digit_limit_name_the_file(written):
    text = (written / "manifest.json").read_text()
    _set_manifest(written, text.replace('"seed": ', '"seed": ' + "7" * 5000 + ', "x": ', 1))
    _raises(r"manifest\.json: invalid JSON \(ValueError: Exceeds the limit", read_corpus, written)
    _set_manifest(written, text)
    seg = (written / "segments.csv").read_text().splitlines()
    parts = seg[1].split(",")
    parts[2] = "9" * 5000
    (written / "segments.csv").write_text("\n".join([seg[0], ",".join(parts), *seg[2:]]) + "\n")
    e = _raises(r"segments\.csv:2: start/end must be integers, got '9999", read_corpus, written)
    assert len(str(e)) < 400


def test_nan_literal_in_json_is_refused(written):
    text = (written / "manifest.json").read_text()
    _set_manifest(written, text.replace('"seed": ', '"seed": NaN, "x": ', 1))
    _raises(r"manifest\.json: invalid JSON \(ValueError: NaN is not a JSON number\)", read_corpus, written)


@pytest.mark.parametrize("target", ["segments.csv", "run"])
def test_csv_field_over_the_size_limit_names_file_and_line(written, target):
    import csv

    limit = csv.field_size_limit()
    path = written / "segments.csv" if target == "segments.csv" else sorted((written / "runs").iterdir())[0]
    lines = path.read_text().splitlines()
    lines[1] = "x" * (limit + 10) + lines[1][1:]
    path.write_text("\n".join(lines) + "\n")
    e = _raises(rf"{path.name}:2: malformed CSV \(field larger than field limit \({limit}\)\)", read_corpus, written)
    assert len(str(e)) < 400
    issues = validate_path(written)
    assert [i.kind for i in issues] == ["read_error"] and path.name in issues[0].message


def test_csv_field_over_the_limit_in_the_loaders_names_the_file(tmp_path):
    import csv

    p = tmp_path / "t.csv"
    p.write_text("a,b\n1," + "2" * (csv.field_size_limit() + 1) + "\n")
    _raises(r"t\.csv: malformed CSV \(field larger than field limit", load_table, p, ["a", "b"])


@pytest.mark.parametrize("name", ["segments.csv", "manifest.json", "run"])
def test_fifo_in_place_of_a_file_is_refused_not_waited_on(written, name):
    path = written / name if name != "run" else sorted((written / "runs").iterdir())[0]
    path.unlink()
    os.mkfifo(path)
    _no_hang()
    try:
        e = _raises(rf"{path.name}: not a regular file \(a FIFO, socket or device\)", read_corpus, written)
        assert [i.kind for i in validate_path(written)] == ["read_error"]
    finally:
        _cancel_alarm()
    assert str(path) in str(e)


def test_fifo_as_htk_labels_or_parquet_is_refused(tmp_path):
    from hmm2torch.corpora.io import read_htk_labels, read_parquet_table

    for name in ("a.lab", "b.parquet"):
        os.mkfifo(tmp_path / name)
    _no_hang()
    try:
        _raises(r"a\.lab: not a regular file", read_htk_labels, tmp_path / "a.lab", 0.1)
        _raises(r"b\.parquet: not a regular file", read_parquet_table, tmp_path / "b.parquet")
    finally:
        _cancel_alarm()


@pytest.mark.parametrize("frame_period", [0, -1.0, float("nan"), float("inf"), "0.1", None, True])
def test_htk_frame_period_must_be_a_positive_finite_number(tmp_path, frame_period):
    from hmm2torch.corpora.io import read_htk_labels

    (tmp_path / "a.lab").write_text("0 10000000 door\n")
    with pytest.raises(ValueError, match=r"^frame_period: expected a finite number of seconds > 0"):
        read_htk_labels(tmp_path / "a.lab", frame_period)
    assert read_htk_labels(tmp_path / "a.lab", 0.5)[0].end == 2


@pytest.mark.parametrize(
    "cell,what",
    [
        ("", r"empty cell \(a missing reading\)"),
        ("nan", r"NaN \(a missing reading\)"),
        ("NaN", r"NaN \(a missing reading\)"),
        ("inf", r"inf is not a finite number"),
        ("-Infinity", r"-inf is not a finite number"),
        ("abc", r"'abc' is not a number"),
        ("1e999", r"inf is not a finite number"),
    ],
)
def test_non_finite_cell_in_a_run_names_file_line_and_column(written, cell, what):
    run = sorted((written / "runs").iterdir())[0]
    lines = run.read_text().splitlines()
    header = lines[0].split(",")
    col = 2  # a sensor column
    row = lines[3].split(",")
    row[col] = cell
    lines[3] = ",".join(row)
    run.write_text("\n".join(lines) + "\n")
    _raises(rf"{run.name}:4: column '{header[col]}': {what}", read_corpus, written)


def test_non_finite_cells_in_time_and_aux_columns_are_refused_too(written):
    run = sorted((written / "runs").iterdir())[0]
    lines = run.read_text().splitlines()
    row = lines[2].split(",")
    row[0] = "nan"
    row[-1] = "inf"
    lines[2] = ",".join(row)
    run.write_text("\n".join(lines) + "\n")
    _raises(rf"{run.name}:3: column 'time': NaN", read_corpus, written)


def test_non_finite_cell_in_parquet_names_file_row_and_column(tmp_path):
    pytest.importorskip("pyarrow")
    c = small_corpus()
    c.runs[1].frames[4, 1] = np.inf
    root = tmp_path / "p"
    write_corpus(c, root, fmt="parquet")
    _raises(
        rf"{c.runs[1].run_id}\.parquet: row 4: column '{c.sensors[1].name}': inf is not a finite", read_corpus, root
    )


def test_check_cells_reports_the_first_bad_cell_in_file_order():
    from hmm2torch.corpora.io import check_cells

    cols = {"a": np.array([0.0, 1.0, np.nan]), "b": np.array([0.0, np.inf, 2.0])}
    with pytest.raises(CorpusFormatError, match=r"^f\.csv:3: column 'b': inf"):
        check_cells("f.csv", cols)
    with pytest.raises(CorpusFormatError, match=r"^f\.parquet: row 2: column 'a': NaN"):
        check_cells("f.parquet", {"a": cols["a"]}, first_line=None)
    check_cells("f.csv", {"a": np.zeros(3)})


def test_validate_corpus_reports_inf_in_aux_columns_and_time():
    from hmm2torch.corpora import validate_corpus

    c = small_corpus()
    run = c.runs[0]
    name = next(iter(run.aux))
    run.aux[name][3] = np.inf
    run.time[5] = -np.inf
    issues = validate_corpus(c)
    found = {(i.kind, i.column, i.frame) for i in issues}
    assert ("out_of_range", name, 3) in found
    assert ("out_of_range", "time", 5) in found


def test_corpus_state_of_the_wrong_types_names_the_source():
    import torch

    from hmm2torch.corpora.io import corpus_from_state, corpus_state

    st = corpus_state(small_corpus())
    assert_same(corpus_from_state(st, "cache.pt"), small_corpus())
    bad = dict(st, runs=[dict(st["runs"][0], frames=[[1.0]])] + st["runs"][1:])
    with pytest.raises(CorpusError, match=r"^cache\.pt: run '.*' frames must be a float tensor"):
        corpus_from_state(bad, "cache.pt")
    frames = st["runs"][0]["frames"].clone()
    frames[2, 0] = float("nan")
    bad = dict(st, runs=[dict(st["runs"][0], frames=frames)] + st["runs"][1:])
    with pytest.raises(CorpusError, match=r"^cache\.pt: run '.*': row 2: column '.*': NaN"):
        corpus_from_state(bad, "cache.pt")
    with pytest.raises(CorpusError, match=r"^cache\.pt: the corpus state lacks 'runs'"):
        corpus_from_state({k: v for k, v in st.items() if k != "runs"}, "cache.pt")
    assert torch.is_tensor(st["runs"][0]["frames"])


@pytest.mark.parametrize(
    "kw,match",
    [
        ({"low": "x"}, r"sensor 'a': 'low' must be a number or None, got 'x'"),
        ({"high": float("nan")}, r"sensor 'a': 'high' is NaN"),
        ({"low": 2.0, "high": 1.0}, r"sensor 'a': low 2\.0 > high 1\.0"),
        ({"unit": None}, r"sensor 'a': 'unit' must be a string"),
        ({"no_echo": True}, r"sensor 'a': 'no_echo' must be a number or None"),
    ],
)
def test_sensor_specs_of_the_wrong_type_are_refused(kw, match):
    from hmm2torch.corpora.core import SensorSpec

    args = {"name": "a", "unit": "m", **kw}
    with pytest.raises(CorpusError, match=match):
        SensorSpec(**args)


def test_table_corpus_low_of_the_wrong_type_is_refused(tmp_path):
    from hmm2torch.corpora.loaders import table_corpus

    (tmp_path / "t.csv").write_text("a,label\n" + "".join(f"{i},x\n" for i in range(10)))
    with pytest.raises(ValueError, match=r"^low: expected a number or None .*, got 'x'"):
        table_corpus(str(tmp_path / "t.csv"), label_column="label", low="x")
