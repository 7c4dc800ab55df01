"""The missing-reading policy of every reader: ``missing="error"`` (default) refuses a missing
reading with file, line / row and column; ``"marginalise"`` keeps a missing sensor reading as NaN
and counts it; inf, a missing time stamp or aux value and non-numeric text are refused under both."""

from __future__ import annotations

import re

import numpy as np
import pytest

from corpora_helpers import small_corpus
from hmm2torch.corpora import CorpusError, CorpusFormatError, read_corpus, write_corpus
from hmm2torch.corpora.io import (
    check_cells,
    check_corpus_readings,
    corpus_from_state,
    corpus_state,
    missing_counts,
    read_csv_table,
)
from hmm2torch.corpora.loaders import load_table, load_ts, table_corpus


def _edit_cell(path, line, col, text):
    lines = path.read_text().splitlines()
    row = lines[line - 1].split(",")
    row[col] = text
    lines[line - 1] = ",".join(row)
    path.write_text("\n".join(lines) + "\n")


@pytest.fixture
def written(tmp_path):
    root = tmp_path / "c"
    write_corpus(small_corpus(), root)
    return root


@pytest.mark.parametrize("cell", ["", "?", "nan", "NaN", "NA"])
def test_read_corpus_marginalise_keeps_missing_sensor_readings_and_counts_them(written, cell):
    run = written / "runs" / "r1.csv"
    header = run.read_text().splitlines()[0].split(",")
    _edit_cell(run, 4, header.index("b"), cell)
    _edit_cell(run, 7, header.index("a"), cell)
    with pytest.raises(CorpusFormatError, match=r"r1\.csv:4: column 'b': .*a missing reading"):
        read_corpus(written)
    c = read_corpus(written, missing="marginalise")
    r = c.run("r1")
    assert np.isnan(r.frames[2, 1]) and np.isnan(r.frames[5, 0])
    assert np.isnan(r.frames).sum() == 2
    clean = small_corpus().run("r1").frames
    keep = ~np.isnan(r.frames)
    np.testing.assert_array_equal(r.frames[keep], clean[keep])
    assert missing_counts(c) == {"r0": 0, "r1": 2, "r2": 0}


@pytest.mark.parametrize(
    "col, cell, what",
    [
        ("a", "inf", r"column 'a': inf is not a finite number"),
        ("a", "-1e999", r"column 'a': -inf is not a finite number"),
        ("a", "abc", r"column 'a': 'abc' is not a number"),
        ("time", "", r"column 'time': empty cell \(a missing reading\)"),
        ("time", "nan", r"column 'time': NaN \(a missing reading\)"),
        ("distance", "?", r"column 'distance': '\?' \(a missing reading\)"),
    ],
)
def test_marginalise_still_refuses_inf_text_and_missing_time_or_aux(written, col, cell, what):
    run = written / "runs" / "r0.csv"
    header = run.read_text().splitlines()[0].split(",")
    _edit_cell(run, 5, header.index(col), cell)
    with pytest.raises(CorpusFormatError, match=rf"r0\.csv:5: {what}"):
        read_corpus(written, missing="marginalise")


def test_policy_value_is_checked_by_name(written):
    for bad in ("ignore", None, True, "Marginalise"):
        with pytest.raises(ValueError, match=r"^missing: expected one of \['error', 'marginalise'\]"):
            read_corpus(written, missing=bad)


def test_parquet_nulls_and_nan_are_missing_readings(tmp_path):
    pa = pytest.importorskip("pyarrow")
    import pyarrow.parquet as pq

    c = small_corpus()
    root = tmp_path / "p"
    write_corpus(c, root, fmt="parquet")
    f = root / "runs" / "r0.parquet"
    t = pq.read_table(f)
    b = t.column("b").to_pylist()
    b[3] = None
    a = t.column("a").to_pylist()
    a[6] = float("nan")
    t = t.set_column(t.column_names.index("b"), "b", pa.array(b, type=pa.float64()))
    t = t.set_column(t.column_names.index("a"), "a", pa.array(a, type=pa.float64()))
    pq.write_table(t, f)
    with pytest.raises(CorpusFormatError, match=r"r0\.parquet: row 3: column 'b': NaN"):
        read_corpus(root)
    back = read_corpus(root, missing="marginalise")
    assert missing_counts(back)["r0"] == 2
    assert np.isnan(back.run("r0").frames[3, 1]) and np.isnan(back.run("r0").frames[6, 0])


def test_check_cells_counts_allowed_missing_and_refuses_inf_and_other_columns():
    cols = {"a": np.array([0.0, np.nan, np.nan]), "b": np.array([0.0, 1.0, np.nan])}
    assert check_cells("f.csv", cols, missing="marginalise") == 3
    assert check_cells("f.csv", {"a": np.zeros(3)}) == 0
    with pytest.raises(CorpusFormatError, match=r"^f\.csv:4: column 'b': NaN"):
        check_cells("f.csv", cols, missing="marginalise", may_miss={"a"})
    with pytest.raises(CorpusFormatError, match=r"^f\.csv:3: column 'a': inf"):
        check_cells("f.csv", {"a": np.array([0.0, np.inf])}, missing="marginalise")


def test_in_memory_corpus_readings_name_run_frame_and_column():
    c = small_corpus()
    c.runs[1].frames[7, 1] = np.nan
    with pytest.raises(CorpusFormatError, match=r"^corpus 'toy': run 'r1': frame 7: column 'b': NaN"):
        check_corpus_readings(c)
    assert check_corpus_readings(c, "marginalise") == {"r0": 0, "r1": 1, "r2": 0}
    c.runs[2].frames[3, 0] = -np.inf
    with pytest.raises(CorpusFormatError, match=r"run 'r2': frame 3: column 'a': -inf is not a finite"):
        check_corpus_readings(c, "marginalise", source="sim")
    c = small_corpus()
    c.runs[0].aux["distance"][2] = np.nan
    with pytest.raises(CorpusFormatError, match=r"run 'r0': frame 2: column 'distance': NaN"):
        check_corpus_readings(c, "marginalise")


def test_corpus_state_keeps_missing_readings_only_when_asked():
    c = small_corpus()
    c.runs[0].frames[2, 0] = np.nan
    st = corpus_state(c)
    with pytest.raises(CorpusError, match=r"^cache\.pt: run 'r0': row 2: column 'a': NaN"):
        corpus_from_state(st, "cache.pt")
    back = corpus_from_state(st, "cache.pt", missing="marginalise")
    assert missing_counts(back) == {"r0": 1, "r1": 0, "r2": 0}


def test_read_csv_table_may_miss_limits_the_columns(tmp_path):
    f = tmp_path / "t.csv"
    f.write_text("time,x\n0,1\n1,\n2,3\n")
    with pytest.raises(CorpusFormatError, match=r"t\.csv:3: column 'x': empty cell"):
        read_csv_table(f)
    header, table = read_csv_table(f, missing="marginalise", may_miss={"x"})
    assert header == ["time", "x"] and np.isnan(table[1, 1]) and np.isnan(table).sum() == 1
    f.write_text("time,x\n0,1\n,2\n")
    with pytest.raises(CorpusFormatError, match=r"t\.csv:3: column 'time': empty cell"):
        read_csv_table(f, missing="marginalise", may_miss={"x"})


def test_own_tables_follow_the_policy(tmp_path):
    f = tmp_path / "run.csv"
    f.write_text("t,s1,s2,label\n0,1,2,a\n0.5,?,3,a\n1.0,4,,b\n1.5,5,6,b\n")
    with pytest.raises(CorpusFormatError, match=r"run\.csv:3: column 's1': NaN"):
        load_table(f, ["s1", "s2"], time_column="t", label_columns={"label": "label"})
    c = load_table(f, ["s1", "s2"], time_column="t", label_columns={"label": "label"}, missing="marginalise")
    assert np.isnan(c.runs[0].frames[1, 0]) and np.isnan(c.runs[0].frames[2, 1])
    assert missing_counts(c) == {"run": 2}
    f.write_text("t,s1,s2,label\n0,1,2,a\n,2,3,a\n1.0,inf,5,b\n")
    with pytest.raises(CorpusFormatError, match=r"run\.csv:3: column 't': NaN"):
        load_table(f, ["s1", "s2"], time_column="t", missing="marginalise")
    f.write_text("t,s1,s2,label\n0,1,2,a\n0.5,2,3,a\n1.0,inf,5,b\n1.5,1,1,b\n2,1,1,b\n")
    with pytest.raises(CorpusFormatError, match=r"run\.csv:4: column 's1': inf is not a finite"):
        load_table(f, ["s1", "s2"], time_column="t", missing="marginalise")
    g = tmp_path / "g.csv"
    rows = [f"{0.5 * k},{'' if k == 7 else k},{k % 3},{'a' if k < 5 else 'b'}" for k in range(10)]
    g.write_text("t,s1,s2,label\n" + "\n".join(rows) + "\n")
    with pytest.raises(CorpusFormatError, match=r"g\.csv:9: column 's1'"):
        table_corpus(g, time_column="t", label_column="label", sensors=["s1", "s2"])
    c = table_corpus(g, time_column="t", label_column="label", sensors=["s1", "s2"], missing="marginalise")
    assert sum(missing_counts(c).values()) == 1


TS = """@problemName toy
@univariate false
@dimensions 2
@equalLength false
@classLabel true up down
@data
1,2,3:4,5,6:up
7,?:9,10:down
"""


def test_ts_missing_values(tmp_path):
    f = tmp_path / "a.ts"
    f.write_text(TS)
    with pytest.raises(CorpusFormatError, match=r"a\.ts:8: dimension 0, value 1: a missing value"):
        load_ts(f)
    c = load_ts(f, missing="marginalise")
    assert np.isnan(c.runs[1].frames[1, 0]) and missing_counts(c) == {"all_00000": 0, "all_00001": 1}
    f.write_text(TS.replace("9,10", "9,Infinity"))
    with pytest.raises(CorpusFormatError, match=r"a\.ts:8: dimension 1, value 1: inf is not a finite"):
        load_ts(f, missing="marginalise")


@pytest.mark.parametrize("storage", ["sqlite3"])
def test_rosbag_columns_that_start_late_follow_the_policy(tmp_path, storage):
    pytest.importorskip("rosbags")
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    from hmm2torch.corpora.loaders import load_rosbag

    ts = get_typestore(Stores.ROS2_HUMBLE)
    Float64 = ts.types["std_msgs/msg/Float64"]
    bag = tmp_path / "bag"
    t0 = 1_700_000_000 * 10**9
    with Writer(bag, version=9, storage_plugin=StoragePlugin.SQLITE3) as w:
        c_a = w.add_connection("/a", Float64.__msgtype__, typestore=ts)
        c_b = w.add_connection("/b", Float64.__msgtype__, typestore=ts)
        for k in range(10):
            w.write(c_a, t0 + k * 100_000_000, ts.serialize_cdr(Float64(data=float(k)), Float64.__msgtype__))
        for k in range(3, 10):  # /b starts 0.3 s late
            value = float("nan") if k == 6 else 10.0 + k
            w.write(c_b, t0 + k * 100_000_000, ts.serialize_cdr(Float64(data=value), Float64.__msgtype__))
    topics = {"/a": {"a": "data"}, "/b": {"b": "data"}}
    with pytest.raises(CorpusFormatError, match=re.escape("frame 0 (t=0 s): column 'b': no message yet")):
        load_rosbag(bag, topics, frame_period=0.1)
    c = load_rosbag(bag, topics, frame_period=0.1, missing="marginalise")
    b = c.runs[0].frames[:, 1]
    assert np.isnan(b[:3]).all() and np.isnan(b[6]) and np.isfinite(np.delete(b, [0, 1, 2, 6])).all()
    assert missing_counts(c) == {"bag": 4}
    with pytest.raises(CorpusFormatError, match=r"frame 2 \(t=0\.6 s\): column 'b': NaN in the message"):
        load_rosbag(bag, topics, frame_period=0.1, start=0.4)


def test_validation_follows_the_policy(written):
    from hmm2torch.corpora import validate_path

    run = written / "runs" / "r2.csv"
    header = run.read_text().splitlines()[0].split(",")
    _edit_cell(run, 6, header.index("a"), "")
    issues = validate_path(written)
    assert [(i.kind, i.run) for i in issues if i.kind == "read_error"] == [("read_error", "r2")]
    assert "r2.csv:6: column 'a'" in issues[0].message
    issues = validate_path(written, missing="marginalise")
    assert not [i for i in issues if i.kind in ("read_error", "nan")]
    c = read_corpus(written, missing="marginalise")
    from hmm2torch.corpora import validate_corpus

    assert [(i.kind, i.run, i.frame, i.column) for i in validate_corpus(c) if i.kind == "nan"] == [
        ("nan", "r2", 4, "a")
    ]
