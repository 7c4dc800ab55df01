"""Own data from the command line: ``corpus=table`` (CSV / Parquet) and ``corpus=rosbag`` composed
with Hydra's compose API, instantiated as ``scripts/recognize.py`` does, and one tiny recognition
job; the shared wall-following log through ``corpus=table`` equals the bespoke loader's corpus."""

import json

import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from hydra.errors import InstantiationException
from omegaconf import OmegaConf, open_dict
from omegaconf.errors import MissingMandatoryValue

from hmm2torch.corpora import CorpusFormatError, Run, Segment, SensorSpec, validate_corpus
from hmm2torch.corpora.loaders import cut_run_in_time, table_corpus
from hmm2torch.experiments import CONFIG_DIR
from hmm2torch.experiments import recognize as E

CONF = CONFIG_DIR
WF = E.resolve_data_path("../shared/data/wall-following/sensor_readings_24.csv")
WF_LABELS = ["Move-Forward", "Sharp-Right-Turn", "Slight-Right-Turn", "Slight-Left-Turn"]
# the overrides docs/corpora.md ("Your own data") gives for the wall-following log
WF_OVERRIDES = [
    "corpus=table",
    "features=table",
    "recognition=table",
    f"corpus.path={WF}",
    "corpus.sensor_prefix=S",
    "corpus.label_column=OUTPUT",
    "corpus.track=command",
    f"corpus.labels=[{','.join(WF_LABELS)}]",
    "corpus.rate_hz=9",
    "corpus.unit=m",
    "corpus.low=0",
    "corpus.high=5.1",
    "corpus.no_echo=5.0",
    "corpus.ring_step_deg=-15",
    'recognition.grammar="(Move-Forward | Sharp-Right-Turn | Slight-Right-Turn | Slight-Left-Turn)+"',
    "hmm.n_states=3",
    "min_segment_length=3",
    "em.embedded_iter=0",
]


def _compose(overrides, out=None):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose("recognize", overrides=list(overrides))
    with open_dict(cfg):
        cfg.output_dir = str(out) if out is not None else "unused"
    return cfg


def _write_table(path, n_runs=1, T=240, seed=0, time_column=True):
    """A CSV of two sensors whose mean follows alternating labels a/b (segments of 20-40 frames)."""
    rng = np.random.default_rng(seed)
    labels, lab = [], "a"
    while len(labels) < T:
        labels += [lab] * int(rng.integers(20, 40))
        lab = "b" if lab == "a" else "a"
    labels = labels[:T]
    level = np.where(np.array(labels) == "a", 0.0, 3.0)
    x = level[:, None] + rng.normal(scale=0.5, size=(T, 2))
    head = "t,sonar_1,sonar_2,other,lab" if time_column else "sonar_1,sonar_2,other,lab"
    rows = [
        f"{0.5 * i:g},{x[i, 0]:.6f},{x[i, 1]:.6f},7,{labels[i]}"
        if time_column
        else f"{x[i, 0]:.6f},{x[i, 1]:.6f},7,{labels[i]}"
        for i in range(T)
    ]
    path.write_text(head + "\n" + "\n".join(rows) + "\n")
    return labels, x


def _frame_labels(run, track):
    return list(run.frame_labels(track))


@pytest.mark.skipif(not WF.exists(), reason="shared wall-following data not beside the repository")
def test_wall_following_through_corpus_table_equals_the_bespoke_loader():
    cfg = _compose(WF_OVERRIDES)
    ours = E.load_corpus(cfg)
    ref = E.wall_following_corpus(WF, train_fraction=0.6, snap=True)
    assert {s: len(ids) for s, ids in ours.splits.items()} == {"train": 1, "test": 1}
    assert ours.label_sets == ref.label_sets and ours.sensors == ref.sensors
    assert ours.frame_period == ref.frame_period
    for split in ("train", "test"):
        (a,), (b,) = ours.split_runs(split), ref.split_runs(split)
        assert a.n_frames == b.n_frames
        np.testing.assert_array_equal(a.frames, b.frames)
        np.testing.assert_array_equal(a.time, b.time)
        assert a.tracks == b.tracks and a.meta["frames"] == b.meta["frames"]
    assert validate_corpus(ours) == []
    # the recognition config resolves against the corpus: one track, every label scored
    assert list(cfg.recognition.tracks) == ["command"] and list(cfg.recognition.scored_labels) == WF_LABELS


def test_tiny_table_job_runs_into_tmp_path(tmp_path, capsys):
    _write_table(tmp_path / "log.csv")
    cfg = _compose(
        [
            "corpus=table",
            "features=table",
            "recognition=table",
            f"corpus.path={tmp_path / 'log.csv'}",
            "corpus.time_column=t",
            "corpus.sensor_prefix=sonar_",
            "corpus.label_column=lab",
            "corpus.labels=[a,b]",
            "corpus.train_fraction=0.5",
            "corpus.validation_fraction=0.2",
            'recognition.grammar="(a | b)+"',
            "recognition.operating_point={entry_penalty:[0.0,-5.0]}",
            "hmm.n_states=2",
            "em.n_iter=2",
            "em.embedded_iter=0",
        ],
        tmp_path / "out",
    )
    OmegaConf.resolve(cfg)
    res = E.run(cfg)
    out = capsys.readouterr().out
    assert "operating point chosen on 1 validation runs" in out
    corpus = res.corpus
    assert corpus.sensor_names == ["sonar_1", "sonar_2"] and sorted(corpus.splits) == ["test", "train", "validation"]
    t = res.table.totals
    assert t["seen"] == len(corpus.split_runs("test")[0].tracks["label"])
    assert t["recognized"] + t["substituted"] + t["deleted"] == t["seen"]
    assert t["recognized"] >= 0.5 * t["seen"]  # two well separated levels
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert s["validation"]["runs"] == ["log_validation"] and (tmp_path / "out" / "checkpoint.pt").exists()


def test_time_split_with_validation_partitions_each_file(tmp_path):
    labels, x = _write_table(tmp_path / "a.csv", seed=1)
    _write_table(tmp_path / "b.csv", seed=2)
    c = table_corpus(
        str(tmp_path / "*.csv"),
        time_column="t",
        sensors={"left": "sonar_1", "right": "sonar_2"},
        label_column="lab",
        train_fraction=0.5,
        validation_fraction=0.25,
        snap=True,
    )
    assert c.splits == {
        "train": ["a_train", "b_train"],
        "validation": ["a_validation", "b_validation"],
        "test": ["a_test", "b_test"],
    }
    parts = [c.run(f"a_{s}") for s in ("train", "validation", "test")]
    np.testing.assert_allclose(np.concatenate([p.frames for p in parts]), x, atol=1e-6)
    assert sum((_frame_labels(p, "label") for p in parts), []) == labels
    starts = {0} | {k for k in range(1, len(labels)) if labels[k] != labels[k - 1]}
    assert parts[0].meta["frames"][1] in starts and parts[1].meta["frames"][1] in starts  # cut at label changes
    assert c.label_sets == {"label": ["a", "b"]} and c.frame_period is None
    np.testing.assert_allclose(parts[1].time[0], 0.5 * parts[0].n_frames)
    assert validate_corpus(c) == []


def test_split_by_file_and_segment_file(tmp_path):
    for k, n in enumerate(["r1", "r2", "r3"]):
        _write_table(tmp_path / f"{n}.csv", T=60, seed=k, time_column=False)
    # segments in seconds at 10 Hz: r1 and r2 one split each, r3 left partly to fill_label
    (tmp_path / "segs.csv").write_text(
        "file,start,end,label\nr1.csv,0,2.5,stop\nr1.csv,2.5,6,go\nr2,0,6,go\nr3,1,3,stop\n"
    )
    c = table_corpus(
        files={"train": [str(tmp_path / "r1.csv"), str(tmp_path / "r2.csv")], "test": str(tmp_path / "r3*.csv")},
        sensors=["sonar_1"],
        rate_hz=10,
        segments=str(tmp_path / "segs.csv"),
        fill_label="go",
        track="motion",
        labels=["stop", "go"],
    )
    assert c.splits == {"train": ["r1", "r2"], "test": ["r3"]} and c.frame_period == pytest.approx(0.1)
    assert [(s.start, s.end, s.label) for s in c.run("r1").tracks["motion"]] == [(0, 25, "stop"), (25, 60, "go")]
    assert [(s.start, s.end, s.label) for s in c.run("r3").tracks["motion"]] == [
        (0, 10, "go"),
        (10, 30, "stop"),
        (30, 60, "go"),
    ]
    assert c.label_sets == {"motion": ["stop", "go"]}
    # frame units, one data file, no file column
    (tmp_path / "f.csv").write_text("start,end,label\n0,30,stop\n30,60,go\n")
    d = table_corpus(
        str(tmp_path / "r1.csv"),
        sensors=["sonar_1"],
        segments=str(tmp_path / "f.csv"),
        segment_units="frame",
        train_fraction=0.5,
    )
    assert [r.n_frames for r in d.runs] == [30, 30] and d.run("r1_test").tracks["label"][0].label == "go"


def test_parquet_table_and_relative_paths_from_the_start_dir(tmp_path, monkeypatch):
    pa = pytest.importorskip("pyarrow")
    import pyarrow.parquet as pq

    T = 50
    pq.write_table(
        pa.table(
            {
                "imu_x": np.arange(T, dtype=float),
                "imu_y": -np.arange(T, dtype=float),
                "state": ["up"] * 20 + ["down"] * 30,
            }
        ),
        tmp_path / "ride.parquet",
    )
    monkeypatch.chdir(tmp_path)
    cfg = _compose(
        [
            "corpus=table",
            "corpus.path=ride.parquet",
            "corpus.sensor_prefix=imu_",
            "corpus.label_column=state",
            "corpus.labels=[up,down]",
            "corpus.frame_period=0.05",
            "corpus.snap=false",
            "corpus.train_fraction=0.5",
        ]
    )
    c = instantiate(cfg.corpus)
    assert c.sensor_names == ["imu_x", "imu_y"] and [r.n_frames for r in c.runs] == [25, 25]
    np.testing.assert_array_equal(c.run("ride_test").frames[:, 0], np.arange(25, 50))
    assert [s.label for s in c.run("ride_train").tracks["label"]] == ["up", "down"]


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"sensors": ["sonar_1", "nope"], "label_column": "lab"}, r"sensors: .*log\.csv has no columns \['nope'\]"),
        (
            {"sensor_prefix": "laser", "label_column": "lab"},
            r"sensor_prefix: no column of .*log\.csv starts with 'laser'",
        ),
        ({"label_column": "label"}, r"label_column: .*log\.csv has no column 'label'"),
        ({"label_column": "lab", "time_column": "stamp"}, r"time_column: .*log\.csv has no column 'stamp'"),
        ({"label_column": "lab", "labels": ["a"]}, r"labels: .*log\.csv has label 'b' .*not one of \['a'\]"),
        ({"label_column": "lab", "train_fraction": 1.2}, r"train_fraction: must be in \(0, 1\), got 1.2"),
        ({"label_column": "lab", "train_fraction": 0.8, "validation_fraction": 0.3}, r"validation_fraction: must be"),
        ({"label_column": "lab", "train_fraction": 0.001}, r"split 'train': empty part of run 'log'"),
        ({"label_column": "lab", "train_fraction": "half"}, r"train_fraction: must be a number"),
        ({}, r"label_column / segments: give exactly one"),
        ({"label_column": "lab", "rate_hz": 0}, r"rate_hz: must be a number > 0"),
    ],
)
def test_bad_table_settings_name_the_key_and_file(tmp_path, kwargs, message):
    _write_table(tmp_path / "log.csv")
    with pytest.raises(ValueError, match=message):
        table_corpus(str(tmp_path / "log.csv"), **{"snap": False, **kwargs})


def test_bad_files_and_segments_name_the_key_and_file(tmp_path):
    _write_table(tmp_path / "log.csv")
    with pytest.raises(ValueError, match=r"files\.test: '.*nothing\*\.csv' matches no file"):
        table_corpus(
            files={"train": str(tmp_path / "log.csv"), "test": str(tmp_path / "nothing*.csv")}, label_column="lab"
        )
    with pytest.raises(ValueError, match=r"files: needs a 'test' split"):
        table_corpus(files={"train": str(tmp_path / "log.csv")}, label_column="lab")
    with pytest.raises(ValueError, match=r"files: unknown splits \['dev'\]"):
        table_corpus(files={"train": [], "test": [], "dev": []}, label_column="lab")
    with pytest.raises(ValueError, match=r"files\.train: no file given"):
        table_corpus(files={"train": [], "test": str(tmp_path / "log.csv")}, label_column="lab")
    with pytest.raises(ValueError, match=r"path: .*missing\.csv does not exist"):
        table_corpus(str(tmp_path / "missing.csv"), label_column="lab")
    with pytest.raises(ValueError, match=r"path / files: give exactly one"):
        table_corpus(label_column="lab")
    (tmp_path / "s.csv").write_text("start,end,label\n0,10,a\n")
    with pytest.raises(ValueError, match=r"segments: 220 frames of .*log\.csv are in no segment of .*s\.csv"):
        table_corpus(
            str(tmp_path / "log.csv"), time_column="t", sensor_prefix="sonar_", segments=str(tmp_path / "s.csv")
        )
    (tmp_path / "s.csv").write_text("start,end,label\n0,200,a\n100,50,b\n")
    with pytest.raises(CorpusFormatError, match=r"s\.csv:3: end 50.0 must be after start 100.0"):
        table_corpus(
            str(tmp_path / "log.csv"), time_column="t", sensor_prefix="sonar_", segments=str(tmp_path / "s.csv")
        )
    (tmp_path / "s.csv").write_text("start,stop,label\n0,200,a\n")
    with pytest.raises(CorpusFormatError, match=r"s\.csv:1: segment file needs columns start, end, label"):
        table_corpus(
            str(tmp_path / "log.csv"), time_column="t", sensor_prefix="sonar_", segments=str(tmp_path / "s.csv")
        )
    (tmp_path / "s.csv").write_text("file,start,end,label\nother.csv,0,200,a\n")
    with pytest.raises(CorpusFormatError, match=r"s\.csv:2: file 'other\.csv' is not one of the data files"):
        table_corpus(
            str(tmp_path / "log.csv"), time_column="t", sensor_prefix="sonar_", segments=str(tmp_path / "s.csv")
        )
    cfg = _compose(["corpus=table"])
    with pytest.raises(MissingMandatoryValue, match=r"Missing mandatory value: corpus\.path"):
        instantiate(cfg.corpus)


@pytest.mark.parametrize("fraction", [0.3, 0.6, 0.9])
def test_cut_run_in_time_matches_the_recognition_split(fraction):
    rng = np.random.default_rng(int(10 * fraction))
    bounds = [0, *np.sort(rng.choice(np.arange(1, 200), size=15, replace=False)).tolist(), 200]
    segs = [Segment(a, b, "ab"[k % 2]) for k, (a, b) in enumerate(zip(bounds[:-1], bounds[1:]))]
    run = Run(
        "r",
        rng.normal(size=(200, 2)),
        np.arange(200) * 0.1,
        [SensorSpec("a", ""), SensorSpec("b", "")],
        tracks={"t": segs},
        aux={"d": np.arange(200, dtype=float)},
    )
    for snap in (True, False):
        mine = cut_run_in_time(run, [fraction], ["train", "test"], "t", snap=snap)
        theirs = E.split_in_time(run, fraction, snap=snap)
        assert [p.run_id for p in mine] == [p.run_id for p in theirs]
        assert [p.tracks for p in mine] == [p.tracks for p in theirs] and [p.meta for p in mine] == [
            p.meta for p in theirs
        ]
        for p, q in zip(mine, theirs):
            np.testing.assert_array_equal(p.frames, q.frames)
            np.testing.assert_array_equal(p.aux["d"], q.aux["d"])


# ----------------------------------------------------------------------------- ROS bags
def _write_range_bag(path, storage="sqlite3"):
    """A bag (ROS 2 sqlite3 / MCAP, or ROS 1): /sonar (sensor_msgs/Range) received every 0.1 s but
    stamped every 0.2 s (header.stamp), range = k; /label (std_msgs/String, no header) 'flat',
    then 'rock' at 1.0 s."""
    from rosbags.typesys import Stores, get_typestore

    ros1 = storage == "ros1"
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    Range, Header, Time, String = (
        ts.types[n]
        for n in ("sensor_msgs/msg/Range", "std_msgs/msg/Header", "builtin_interfaces/msg/Time", "std_msgs/msg/String")
    )
    if ros1:
        from rosbags.rosbag1 import Writer

        writer, serialize = Writer(path), ts.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        writer, serialize = Writer(path, version=9, storage_plugin=plugin), ts.serialize_cdr
    t0 = 1_700_000_000 * 10**9
    with writer as w:
        c_sonar = w.add_connection("/sonar", Range.__msgtype__, typestore=ts)
        c_lab = w.add_connection("/label", String.__msgtype__, typestore=ts)
        for k in range(10):
            stamp = t0 + k * 200_000_000
            hdr = dict(stamp=Time(sec=stamp // 10**9, nanosec=stamp % 10**9), frame_id="sonar")
            msg = Range(
                header=Header(seq=k, **hdr) if ros1 else Header(**hdr),
                radiation_type=0,
                field_of_view=0.3,
                min_range=0.1,
                max_range=5.0,
                range=float(k),
            )
            w.write(c_sonar, t0 + k * 100_000_000, serialize(msg, Range.__msgtype__))
        for t, lab in [(0, "flat"), (1_000_000_000, "rock")]:
            w.write(c_lab, t0 + t, serialize(String(data=lab), String.__msgtype__))


@pytest.mark.parametrize("storage", ["sqlite3", "mcap", "ros1"])
def test_corpus_rosbag_takes_header_stamps(tmp_path, storage):
    pytest.importorskip("rosbags")
    bag = tmp_path / ("ride.bag" if storage == "ros1" else "ride")
    _write_range_bag(bag, storage)
    base = [
        "corpus=rosbag",
        f"corpus.path={bag}",
        "corpus.topics={/sonar:{front:range}}",
        "corpus.frame_period=0.2",
        "corpus.label_topic=/label",
        "corpus.labels=[flat,rock]",
        "corpus.units={front:m}",
        "corpus.train_fraction=0.5",
    ]
    c = E.load_corpus(_compose(base))
    train, test = c.split_runs("train")[0], c.split_runs("test")[0]
    assert (train.run_id, test.run_id) == ("ride_train", "ride_test") and train.sensors[0].unit == "m"
    frames = np.concatenate([train.frames[:, 0], test.frames[:, 0]])
    np.testing.assert_allclose(np.concatenate([train.time, test.time]), 0.2 * np.arange(10), atol=1e-9)
    np.testing.assert_allclose(frames, np.arange(10))  # header clock: one message per 0.2 s frame
    assert _frame_labels(train, "label") + _frame_labels(test, "label") == ["flat"] * 5 + ["rock"] * 5
    assert train.n_frames == 5 and train.meta["header_stamp_topics"] == ["/sonar"]
    # receive time: the same messages arrive twice as fast (range k at 0.1 k s)
    r = E.load_corpus(_compose(base + ["corpus.time=receive", "corpus.snap=false"]))
    got = np.concatenate([x.frames[:, 0] for x in r.runs])
    np.testing.assert_allclose(got, [0, 2, 4, 6, 8])  # 0.9 s of messages: 5 frames
    # Hydra wraps the loader's ValueError, keeping its message
    with pytest.raises(InstantiationException, match=r"time: must be 'header' or 'receive'"):
        E.load_corpus(_compose(base + ["corpus.time=bag"]))
    with pytest.raises(InstantiationException, match=r"labels: .*ride(\.bag)? has label 'rock'"):
        E.load_corpus(_compose(base + ["corpus.labels=[flat]"]))


def test_relative_paths_are_taken_from_base_dir_not_the_current_directory(tmp_path, monkeypatch):
    (tmp_path / "base").mkdir()
    (tmp_path / "cwd").mkdir()
    _write_table(tmp_path / "base" / "log.csv")
    _write_table(tmp_path / "cwd" / "log.csv", T=40)  # another table under the same name
    monkeypatch.chdir(tmp_path / "cwd")
    kw = dict(time_column="t", sensor_prefix="sonar_", label_column="lab", labels=["a", "b"], snap=False)
    from_base = table_corpus("log.csv", base_dir=tmp_path / "base", **kw)
    absolute = table_corpus(str(tmp_path / "base" / "log.csv"), **kw)
    from_cwd = table_corpus("log.csv", **kw)  # no base_dir: the current directory
    assert from_base.generator["sources"] == [str(tmp_path / "base" / "log.csv")]
    assert from_cwd.generator["sources"] == [str(tmp_path / "cwd" / "log.csv")]
    for a, b in zip(from_base.runs, absolute.runs):
        np.testing.assert_array_equal(a.frames, b.frames)
    assert sum(r.n_frames for r in from_cwd.runs) == 40 != sum(r.n_frames for r in from_base.runs)
    with pytest.raises(ValueError, match=r"path: .*missing\.csv does not exist .*taken from .*base"):
        table_corpus("missing.csv", base_dir=tmp_path / "base", label_column="lab")


def test_the_job_passes_hydras_original_cwd_as_base_dir(tmp_path, monkeypatch):
    from hydra.core.hydra_config import HydraConfig

    (tmp_path / "start").mkdir()
    (tmp_path / "job").mkdir()
    _write_table(tmp_path / "start" / "log.csv")
    overrides = ["corpus=table", "corpus.path=log.csv", "corpus.time_column=t", "corpus.sensor_prefix=sonar_"]
    overrides += ["corpus.label_column=lab", "corpus.labels=[a,b]"]
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose("recognize", overrides=overrides, return_hydra_config=True)
    with open_dict(cfg):
        cfg.hydra.runtime.cwd = str(tmp_path / "start")  # where the command was started
    monkeypatch.chdir(tmp_path / "job")  # hydra.job.chdir=true moved the job here
    HydraConfig.instance().set_config(cfg)
    try:
        c = E.load_corpus(cfg)
    finally:
        HydraConfig.instance().cfg = None
    assert c.generator["sources"] == [str(tmp_path / "start" / "log.csv")]


def test_corpora_import_neither_hydra_nor_omegaconf():
    import ast
    from pathlib import Path

    import hmm2torch.corpora

    for path in sorted(Path(hmm2torch.corpora.__file__).parent.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            names += [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            assert not [n for n in names if n.split(".")[0] in ("hydra", "omegaconf")], path


@pytest.mark.parametrize("cell", ["", "nan", "inf", "?"])
def test_a_bad_cell_in_a_table_is_refused_with_file_line_and_column(tmp_path, cell):
    from hmm2torch.corpora.loaders import load_table

    path = tmp_path / "log.csv"
    _write_table(path, T=60)
    lines = path.read_text().splitlines()
    fields = lines[7].split(",")
    fields[2] = cell  # sonar_2 of file line 8
    lines[7] = ",".join(fields)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"log\.csv.*8.*sonar_2"):
        load_table(path, ["sonar_1", "sonar_2"], time_column="t", label_columns={"place": "lab"})
