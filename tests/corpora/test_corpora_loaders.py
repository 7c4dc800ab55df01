"""Loaders: generic tables, the real wall-following log, aeon .ts files, ROS bags (rosbags)."""

from __future__ import annotations

import numpy as np
import pytest

from hmm2torch.corpora import CorpusFormatError, SegmentDataset, validate_corpus
from hmm2torch.corpora.loaders import DEFAULT_WALL_FOLLOWING, load_rosbag, load_table, load_ts, load_wall_following
from hmm2torch.corpora.summary import corpus_summary


def _write_csv(path, rows):
    path.write_text("\n".join(",".join(map(str, r)) for r in rows) + "\n")


def test_load_table_csv_with_mapping(tmp_path):
    rows = [["t", "raw1", "raw2", "lab"]] + [[0.5 * i, i, 2 * i, "a" if i < 3 else "b"] for i in range(6)]
    _write_csv(tmp_path / "x.csv", rows)
    c = load_table(
        tmp_path / "x.csv",
        {"left": "raw2", "front": "raw1"},
        units={"left": "inch"},
        time_column="t",
        label_columns={"place": "lab"},
    )
    r = c.runs[0]
    assert r.sensor_names == ["left", "front"] and r.sensors[0].unit == "inch"
    np.testing.assert_array_equal(r.frames, np.column_stack([2 * np.arange(6), np.arange(6)]))
    np.testing.assert_array_equal(r.time, 0.5 * np.arange(6))
    assert [(s.start, s.end, s.label) for s in r.tracks["place"]] == [(0, 3, "a"), (3, 6, "b")]
    assert validate_corpus(c) == []


def test_load_table_errors_name_file_and_line(tmp_path):
    _write_csv(tmp_path / "x.csv", [["a", "b"], [1, 2], [3, "oops"]])
    with pytest.raises(CorpusFormatError, match=r"x\.csv:3: column 'b': 'oops' is not a number"):
        load_table(tmp_path / "x.csv", ["a", "b"])
    with pytest.raises(CorpusFormatError, match=r"x\.csv:1: missing columns \['c'\]"):
        load_table(tmp_path / "x.csv", ["a", "c"])
    (tmp_path / "y.csv").write_text("a,b\n1,2\n3\n")
    with pytest.raises(CorpusFormatError, match=r"y\.csv:3: expected 2 fields, got 1"):
        load_table(tmp_path / "y.csv", ["a"])


def test_load_table_parquet(tmp_path):
    pa = pytest.importorskip("pyarrow")
    import pyarrow.parquet as pq

    pq.write_table(pa.table({"s": [1.0, 2.0, 3.0], "lab": ["x", "x", "y"]}), tmp_path / "x.parquet")
    c = load_table(tmp_path / "x.parquet", {"sensor": "s"}, label_columns={"k": "lab"}, frame_period=0.1)
    np.testing.assert_array_equal(c.runs[0].frames[:, 0], [1, 2, 3])
    assert [s.label for s in c.runs[0].tracks["k"]] == ["x", "y"]
    pq.write_table(pa.table({"s": ["1", "zz"]}), tmp_path / "bad.parquet")
    with pytest.raises(CorpusFormatError, match=r"bad\.parquet: row 1: column 's'"):
        load_table(tmp_path / "bad.parquet", ["s"])


@pytest.mark.skipif(not DEFAULT_WALL_FOLLOWING.exists(), reason="shared wall-following data not present")
def test_wall_following_log():
    c = load_wall_following()
    r = c.runs[0]
    assert r.n_frames == 5456 and len(r.sensors) == 24 and r.sensors[0].unit == "m"
    assert len(r.tracks["command"]) == 396
    counts = {lab: int((r.frame_labels("command") == lab).sum()) for lab in c.label_sets["command"]}
    assert counts == {"Move-Forward": 2205, "Sharp-Right-Turn": 2097, "Slight-Right-Turn": 826, "Slight-Left-Turn": 328}
    assert 0.12 < corpus_summary(c)["max_range_share"] < 0.16
    assert validate_corpus(c) == []


TS = """# a comment
@problemName toy
@timeStamps false
@missing false
@univariate false
@dimensions 2
@equalLength false
@classLabel true up down
@data
1,2,3:4,5,6:up
7,8:9,10:down
1,2,3,4:5,6,7,8:up
"""


def test_ts_files_become_per_class_segment_corpora(tmp_path):
    (tmp_path / "a_TRAIN.ts").write_text(TS)
    (tmp_path / "a_TEST.ts").write_text(TS.split("@data")[0] + "@data\n0,1:2,3:down\n")
    c = load_ts({"train": tmp_path / "a_TRAIN.ts", "test": tmp_path / "a_TEST.ts"})
    assert [r.n_frames for r in c.runs] == [3, 2, 4, 2]
    np.testing.assert_array_equal(c.runs[0].frames, [[1, 4], [2, 5], [3, 6]])
    assert len(SegmentDataset(c, "up", "class", split="train")) == 2
    assert validate_corpus(c) == []


@pytest.mark.parametrize(
    "line, message",
    [
        ("1,2:3,4:sideways", r"bad\.ts:10: class 'sideways' not declared"),
        ("1,2:3:up", r"bad\.ts:10: dimensions have different lengths"),
        ("1,x:3,4:up", r"bad\.ts:10: dimension 0: non-numeric"),
        ("1,2:up", r"bad\.ts:10: 1 dimensions, header says 2"),
    ],
)
def test_bad_ts_lines_are_named(tmp_path, line, message):
    (tmp_path / "bad.ts").write_text(TS.split("@data")[0] + "@data\n" + line + "\n")
    with pytest.raises(CorpusFormatError, match=message):
        load_ts(tmp_path / "bad.ts")


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_rosbag_topics_resampled_onto_frame_clock(tmp_path, storage):
    pytest.importorskip("rosbags")
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    Vector3, Float64, String = (
        ts.types[n] for n in ("geometry_msgs/msg/Vector3", "std_msgs/msg/Float64", "std_msgs/msg/String")
    )
    bag = tmp_path / "bag"
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    t0 = 1_700_000_000 * 10**9
    with Writer(bag, version=9, storage_plugin=plugin) as w:
        c_vec = w.add_connection("/imu", Vector3.__msgtype__, typestore=ts)
        c_cur = w.add_connection("/current", Float64.__msgtype__, typestore=ts)
        c_lab = w.add_connection("/label", String.__msgtype__, typestore=ts)
        for k in range(20):  # 10 Hz attitude
            w.write(
                c_vec,
                t0 + k * 100_000_000,
                ts.serialize_cdr(Vector3(x=float(k), y=-float(k), z=0.0), Vector3.__msgtype__),
            )
        for k in range(8):  # 4 Hz current
            w.write(c_cur, t0 + k * 250_000_000, ts.serialize_cdr(Float64(data=10.0 + k), Float64.__msgtype__))
        for k, lab in [(0, "flat"), (10, "rock")]:
            w.write(c_lab, t0 + k * 100_000_000, ts.serialize_cdr(String(data=lab), String.__msgtype__))
    c = load_rosbag(
        bag,
        {"/imu": {"roll": "x", "pitch": "y"}, "/current": {"i": "data"}},
        frame_period=0.2,
        label_topic=("/label", "data"),
        units={"roll": "deg", "i": "A"},
    )
    r = c.runs[0]
    assert r.sensor_names == ["roll", "pitch", "i"] and r.sensors[0].unit == "deg"
    np.testing.assert_allclose(r.time, 0.2 * np.arange(10), atol=1e-9)
    np.testing.assert_allclose(r.frames[:, 0], 2 * np.arange(10))  # latest 10 Hz sample at each 0.2 s tick
    np.testing.assert_allclose(r.frames[:, 1], -2 * np.arange(10))
    np.testing.assert_allclose(r.frames[:, 2], 10 + np.floor(0.2 * np.arange(10) / 0.25 + 1e-9))
    assert [(s.start, s.end, s.label) for s in r.tracks["label"]] == [(0, 5, "flat"), (5, 10, "rock")]
    with pytest.raises(CorpusFormatError, match=r"topics \['/nope'\] not in the bag"):
        load_rosbag(bag, {"/nope": {"a": "x"}}, frame_period=0.2)
    with pytest.raises(CorpusFormatError, match="field 'w'"):
        load_rosbag(bag, {"/imu": {"a": "w"}}, frame_period=0.2)
