"""Faults in the simulators: off leaves every corpus byte for byte as it was; each kind is in the
truth (meta["faults"]) with its sensor and interval and shows in the readings exactly there; a
stuck or broken wheel changes the motion and so the other sensors; the draws are reproducible and
apart from the clean streams; NaN readings survive the corpus files."""

from __future__ import annotations

import re

import dataclasses
import hashlib
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from hmm2torch.corpora.io import read_corpus, write_corpus
from hmm2torch.experiments import CONFIG_DIR
from hmm2torch.sim import indoor, rover
from hmm2torch.sim.faults import FaultConfig, RoverFaultConfig, select_faulty_runs

# sha256 of the files write_corpus (CSV) gives for simulate_corpus(n_train=2, n_test=1, seed=0),
# computed with the simulators as they were before faults existed.
GOLDEN = {
    "indoor": {
        "manifest.json": "8637e1a521d75d2ac31ff305f11728ce44dd49da7e2f13e6554c066a37b5a814",
        "runs/test_000.csv": "fdb797d5a9f980f33461fb99b8547ce919168dc270bee4f46ba86ac694d251c8",
        "runs/train_000.csv": "ab85028083ca9ca8877bed295d62d248f45ba182da0acbb2ef9800dee32f151a",
        "runs/train_001.csv": "db67ff0890847b093deabd60cd5fb8a747eeea321b01f9175a0457ed82974f59",
        "segments.csv": "651b6c63ae0be781032f4d5e59cdecf9b248495958d97809f55938c7ca5f3507",
    },
    "rover": {
        "manifest.json": "1372bcde1968f19639cb459a851d4965e566bb867fe854b931b424603983b1ff",
        "runs/test_000.csv": "2903bf48085b0b2a5d57c9822764763dc816358a55a320ba5dd7dfdae5dcbfdb",
        "runs/train_000.csv": "51bfbcd1842c517e8b012315d9eec5e271027a034a70235d458ce7bad6b1c6f5",
        "runs/train_001.csv": "3833b2bfb6af20326ff3b1b0bfa39ee323d4d15cc5d700f01e3714ed2f1d7bfd",
        "segments.csv": "a8e0ae451325a46904da5be21a78a7469ba270644b009774a23d76f75de1f97f",
    },
}
SIMULATORS = {"indoor": indoor, "rover": rover}
# every setting away from its default, faults still off
ODD_SETTINGS = {
    "seed": 7,
    "fraction": 1.0,
    "kinds": ["dropout", "spike"],
    "sensors": ["roll"],
    "events_per_run": [3, 4],
    "dropout_rate": 0.4,
    "dropout_burst_frames": [2, 9],
    "spike_rate": 0.2,
    "dead_reading": "missing",
}


def _digests(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def _written(corpus, path: Path, fmt: str = "csv") -> dict[str, str]:
    write_corpus(corpus, path, fmt=fmt)
    return _digests(path)


@pytest.mark.parametrize("kind", ["indoor", "rover"])
def test_faults_off_keeps_the_corpus_bytes(kind, tmp_path):
    sim = SIMULATORS[kind]
    assert _written(sim.simulate_corpus(2, 1, seed=0), tmp_path / "none") == GOLDEN[kind]
    odd = dict(ODD_SETTINGS, sensors=[] if kind == "indoor" else ["roll"], enabled=False)
    assert _written(sim.simulate_corpus(2, 1, seed=0, faults=odd), tmp_path / "off") == GOLDEN[kind]


def _rover_pair(kinds, runs=("train_000",), n_train=2, seed=3, **settings):
    """The same rover corpus without and with faults of ``kinds`` in ``runs``."""
    faults = dict(enabled=True, runs=list(runs), kinds=list(kinds), events_per_run=[1, 1], **settings)
    return rover.simulate_corpus(n_train, 0, seed=seed), rover.simulate_corpus(n_train, 0, seed=seed, faults=faults)


def _only(run, kind):
    found = [f for f in run.meta["faults"] if f["kind"] == kind]
    assert len(found) == 1, run.meta["faults"]
    return found[0]


def _check_times(run, f, frame_period):
    assert f["start_time"] == pytest.approx(run.time[f["start"]])
    assert f["end_time"] == pytest.approx(run.time[f["end"] - 1] + frame_period)


def _unchanged_elsewhere(clean, faulty, j, a, b):
    """Every reading outside sensor ``j``'s frames ``[a, b)`` equals the clean one."""
    mask = np.ones(clean.frames.shape, dtype=bool)
    mask[a:b, j] = False
    np.testing.assert_array_equal(faulty.frames[mask], clean.frames[mask])


def test_stuck_sensor_repeats_its_reading_over_its_interval():
    clean, faulty = _rover_pair(["stuck"], sensors=["pitch", "current_lm"])
    c, r = clean.runs[0], faulty.runs[0]
    f = _only(r, "stuck")
    j = r.sensor_names.index(f["sensor"])
    assert f["sensor"] in ("pitch", "current_lm")
    assert 5.0 / 0.2 <= f["end"] - f["start"] <= 20.0 / 0.2 or f["end"] == r.n_frames
    np.testing.assert_array_equal(r.frames[f["start"] : f["end"], j], c.frames[f["start"], j])
    assert f["value"] == pytest.approx(c.frames[f["start"], j])
    assert np.ptp(c.frames[f["start"] : f["end"], j]) > 0  # the clean reading did move
    _unchanged_elsewhere(c, r, j, f["start"], f["end"])
    _check_times(r, f, faulty.frame_period)
    assert clean.runs[1].frames.tobytes() == faulty.runs[1].frames.tobytes()
    assert faulty.runs[1].meta["faults"] == []


def test_spikes_are_outliers_exactly_at_their_frames():
    clean, faulty = _rover_pair(["spike"], sensors=["roll", "current_lf"], spike_rate=0.03, spike_frames=[1, 3])
    c, r = clean.runs[0], faulty.runs[0]
    spikes = [f for f in r.meta["faults"] if f["kind"] == "spike"]
    assert {f["sensor"] for f in spikes} == {"roll", "current_lf"}
    expected = np.zeros(r.frames.shape, dtype=bool)
    for f in spikes:
        j = r.sensor_names.index(f["sensor"])
        spec = r.sensors[j]
        expected[f["start"] : f["end"], j] = True
        before = c.frames[f["start"] : f["end"], j]
        jump = r.frames[f["start"] : f["end"], j] - before
        assert np.all(np.abs(jump) >= f["amplitude"] * 0.5 * (spec.high - spec.low) - 1e-9), f
        assert np.all(np.sign(jump) == np.where(before < 0.5 * (spec.low + spec.high), 1, -1))
        assert 0.3 <= f["amplitude"] <= 0.8
        assert np.all((r.frames[:, j] >= spec.low) & (r.frames[:, j] <= spec.high))
    np.testing.assert_array_equal(r.frames != c.frames, expected)
    rate = expected[:, :1].mean()
    assert 0.005 < rate < 0.1  # about spike_rate of the readings


@pytest.mark.parametrize("bursts", [[1, 1], [4, 9]])
def test_dropouts_are_nan_exactly_where_the_truth_says(bursts):
    clean, faulty = _rover_pair(["dropout"], dropout_rate=0.2, dropout_burst_frames=bursts)
    c, r = clean.runs[0], faulty.runs[0]
    truth = np.zeros(r.frames.shape, dtype=bool)
    for f in r.meta["faults"]:
        assert f["kind"] == "dropout"
        j = r.sensor_names.index(f["sensor"])
        assert not truth[max(0, f["start"] - 1) : f["end"] + 1, j].any()  # maximal, disjoint intervals
        truth[f["start"] : f["end"], j] = True
        _check_times(r, f, faulty.frame_period)
    np.testing.assert_array_equal(np.isnan(r.frames), truth)
    np.testing.assert_array_equal(r.frames[~truth], c.frames[~truth])
    assert 0.1 < truth.mean() < 0.3  # about the dropout rate, every sensor
    lengths = [f["end"] - f["start"] for f in r.meta["faults"]]
    # merged runs of independent dropouts average 1 / (1 - rate) frames; bursts at least their length
    assert (np.mean(lengths) < 2.0) if bursts == [1, 1] else (np.mean(lengths) >= 6.0)


def test_drift_is_a_ramp_and_gone_after_its_interval():
    clean, faulty = _rover_pair(["drift"], sensors=["roll"], drift_duration_s=[10.0, 20.0])
    c, r = clean.runs[0], faulty.runs[0]
    f = _only(r, "drift")
    a, b, j = f["start"], f["end"], r.sensor_names.index("roll")
    bias = r.frames[a:b, j] - c.frames[a:b, j]
    ramp = (r.time[a:b] - r.time[a]) * f["rate_per_s"]
    np.testing.assert_allclose(bias, ramp, atol=1e-5)
    assert 0.05 * 90 / 60 - 1e-6 <= abs(f["rate_per_s"]) <= 0.2 * 90 / 60 + 1e-6
    assert abs(bias[-1]) > 0.01
    _unchanged_elsewhere(c, r, j, a, b)


@pytest.mark.parametrize("reading", ["low", "hold", "missing"])
def test_dead_sensor_from_its_start_to_the_end(reading):
    clean, faulty = _rover_pair(["dead"], sensors=["current_rm"], dead_reading=reading)
    c, r = clean.runs[0], faulty.runs[0]
    f = _only(r, "dead")
    a, j = f["start"], r.sensor_names.index("current_rm")
    assert f["end"] == r.n_frames and f["reading"] == reading
    dead = r.frames[a:, j]
    if reading == "missing":
        assert np.isnan(dead).all() and "value" not in f
    else:
        expected = 0.0 if reading == "low" else c.frames[a, j]
        np.testing.assert_array_equal(dead, expected)
        assert f["value"] == pytest.approx(expected)
    _unchanged_elsewhere(c, r, j, a, r.n_frames)


@pytest.mark.parametrize("kind", ["wheel_stuck", "wheel_broken"])
def test_a_faulty_wheel_changes_the_motion_and_the_other_sensors(kind):
    clean, faulty = _rover_pair([kind], runs=("train_001",), wheels=["lf", "rm"])
    c, r = clean.runs[1], faulty.runs[1]
    f = _only(r, kind)
    assert f["wheel"] in ("lf", "rm") and f["sensor"] == f"current_{f['wheel']}"
    a, b = f["start"], f["end"]
    assert b == r.n_frames if kind == "wheel_broken" else b <= r.n_frames
    assert b - a >= 20, "the drawn fault is too short to test"
    # the same run up to the onset ...
    for name in ("x", "y", "heading", "distance"):
        np.testing.assert_array_equal(r.aux[name][: a + 1], c.aux[name][: a + 1])
    np.testing.assert_allclose(r.frames[:a], c.frames[:a], atol=1e-9)
    # ... then slower, turning towards the faulty wheel's side
    side = 1.0 if f["wheel"].startswith("l") else -1.0
    turn = (r.aux["heading"][b - 1] - r.aux["heading"][a]) * side
    assert turn == pytest.approx(np.radians(f["turn_deg_per_m"]) * (r.aux["distance"][b - 1] - r.aux["distance"][a]))
    assert r.aux["distance"][-1] < c.aux["distance"][-1]
    assert np.hypot(r.aux["x"][-1] - c.aux["x"][-1], r.aux["y"][-1] - c.aux["y"][-1]) > 0.05
    names = r.sensor_names
    w = names.index(f["sensor"])
    own = r.frames[a:b, w]
    if kind == "wheel_stuck":
        assert abs(np.median(own) - f["current"]) < 0.3
    else:
        assert np.all(own < 0.2)
    others = [names.index(f"current_{x}") for x in rover.WHEELS if f"current_{x}" != f["sensor"] and x != "rr"]
    assert np.mean(r.frames[a:b, others]) > 1.1 * np.mean(c.frames[a:b, others])  # they carry its share
    for att in ("roll", "pitch"):
        j = names.index(att)
        assert np.abs(r.frames[a + 1 :, j] - c.frames[a + 1 :, j]).max() > 1e-3, att


def test_wheel_faults_keep_rocks_in_place_in_the_world():
    """Rocks stay where the planned line put them: after a stuck wheel turns the rover, a rock's
    label covers exactly the frames where a wheel (placed from the logged pose) is over it, and a
    rock the rover turned away from is not labelled at all; what came before the onset stays."""
    cfg = rover.RoverConfig()
    clean, faulty = _rover_pair(
        ["wheel_stuck"],
        runs=("train_000", "train_001"),
        seed=0,
        wheel_stuck_turn_deg_per_m=[30.0, 30.0],
        wheel_stuck_duration_s=[1000.0, 1000.0],
    )
    axle = np.array([cfg.axle_offset, 0.0, -cfg.axle_offset] * 2)
    lat = np.array([cfg.half_track] * 3 + [-cfg.half_track] * 3)
    gone = 0
    for c, r in zip(clean.runs, faulty.runs):
        onset = _only(r, "wheel_stuck")["start"]
        for seg in c.tracks["global"]:
            if seg.end <= onset:
                assert seg in r.tracks["global"]
        x, y, h = r.aux["x"][:, None], r.aux["y"][:, None], r.aux["heading"][:, None]
        wx, wy = x + axle * np.cos(h) - lat * np.sin(h), y + axle * np.sin(h) + lat * np.cos(h)
        x0, y0, h0 = r.aux["x"][0], r.aux["y"][0], r.aux["heading"][0]
        along = (wx - x0) * np.cos(h0) + (wy - y0) * np.sin(h0)  # each wheel along / across the planned line
        across = -(wx - x0) * np.sin(h0) + (wy - y0) * np.cos(h0)
        for pos, lat_rock, _, radius, kind in r.meta["rocks"]:
            reach = radius + cfg.wheel_radius
            over = np.flatnonzero(((np.abs(along - pos) < reach) & (np.abs(across - lat_rock) < reach)).any(axis=1))
            labelled = [s for s in r.tracks["global"] if s.label == kind]
            if len(over) == 0:
                assert labelled == [] or all(s.end <= onset for s in labelled)
                gone += any(s.label == kind for s in c.tracks["global"])
            else:
                assert any(abs(s.start - over[0]) <= 1 and abs(s.end - over[-1] - 1) <= 1 for s in labelled)
    assert gone >= 1


def test_fault_draws_are_reproducible_and_apart_from_the_clean_draws(tmp_path):
    settings = dict(enabled=True, fraction=0.5, events_per_run=[1, 3])
    a = rover.simulate_corpus(4, 2, seed=1, faults=settings)
    b = rover.simulate_corpus(4, 2, seed=1, faults=settings)
    other = rover.simulate_corpus(4, 2, seed=1, faults=dict(settings, seed=1))
    clean = rover.simulate_corpus(4, 2, seed=1)
    faulty = {r.run_id for r in a.runs if r.meta["faults"]}
    assert sum(i.startswith("train") for i in faulty) == 2 and sum(i.startswith("test") for i in faulty) == 1
    for ra, rb in zip(a.runs, b.runs):
        assert ra.meta == rb.meta
        assert ra.frames.tobytes() == rb.frames.tobytes()
    assert [r.meta["faults"] for r in other.runs] != [r.meta["faults"] for r in a.runs]
    write_corpus(a, tmp_path / "a")
    write_corpus(clean, tmp_path / "clean")
    for r in a.runs:  # runs left clean keep their bytes
        same = (tmp_path / "a" / "runs" / f"{r.run_id}.csv").read_bytes() == (
            tmp_path / "clean" / "runs" / f"{r.run_id}.csv"
        ).read_bytes()
        assert same == (r.run_id not in faulty), r.run_id


def test_selection_takes_a_share_of_each_chosen_split():
    splits = {"train": [f"train_{i:03d}" for i in range(10)], "test": [f"test_{i:03d}" for i in range(5)]}
    cfg = FaultConfig(enabled=True, fraction=0.3)
    chosen = select_faulty_runs(cfg, 0, splits)
    assert sum(r.startswith("train") for r in chosen) == 3 and sum(r.startswith("test") for r in chosen) == 2
    assert chosen == select_faulty_runs(cfg, 0, splits)
    assert chosen != select_faulty_runs(dataclasses.replace(cfg, seed=1), 0, splits)
    train_only = select_faulty_runs(dataclasses.replace(cfg, splits=["train"]), 0, splits)
    assert train_only == {r for r in chosen if r.startswith("train")}
    assert select_faulty_runs(dataclasses.replace(cfg, runs=["test_004"]), 0, splits) == {"test_004"}
    assert select_faulty_runs(dataclasses.replace(cfg, enabled=False), 0, splits) == set()


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_fault_truth_survives_the_corpus_files_and_missing_readings_are_refused_by_name(fmt, tmp_path):
    """Faults that keep every reading finite round-trip exactly, truth included; dropouts are
    written as NaN, which the reader's default policy refuses with the file, row and column."""
    if fmt == "parquet":
        pytest.importorskip("pyarrow")
    _, faulty = _rover_pair(["stuck", "spike"])
    write_corpus(faulty, tmp_path / "c", fmt=fmt)
    back = read_corpus(tmp_path / "c")
    for r, rb in zip(faulty.runs, back.runs):
        np.testing.assert_array_equal(rb.frames, r.frames)
        assert rb.meta["faults"] == r.meta["faults"]
    assert back.generator["faults"]["kinds"] == ["stuck", "spike"]
    _, dropped = _rover_pair(["dropout"], dropout_rate=0.1)
    run = next(r for r in dropped.runs if np.isnan(r.frames).any())
    write_corpus(dropped, tmp_path / "d", fmt=fmt)
    row, col = np.argwhere(np.isnan(run.frames))[0]  # the first missing reading in file order
    with pytest.raises(ValueError, match=re.escape(run.sensor_names[col])) as info:
        read_corpus(tmp_path / "d")
    assert run.run_id in str(info.value)


def test_indoor_sonar_faults():
    settings = dict(enabled=True, fraction=1.0, kinds=["stuck", "dead", "dropout", "spike"], events_per_run=[2, 2])
    clean = indoor.simulate_corpus(1, 0, seed=4)
    faulty = indoor.simulate_corpus(
        1, 0, seed=4, faults=dict(settings, dead_reading="high", dropout_rate=0.02, spike_frames=[1, 3])
    )
    c, r = clean.runs[0], faulty.runs[0]
    events = [f for f in r.meta["faults"] if f["kind"] in ("stuck", "dead")]
    assert len(events) == 2 and len({f["sensor"] for f in events}) == 2
    missing = np.zeros(r.frames.shape, dtype=bool)
    changed = np.zeros(r.frames.shape, dtype=bool)
    for f in r.meta["faults"]:
        j, a, b = r.sensor_names.index(f["sensor"]), f["start"], f["end"]
        changed[a:b, j] = True
        if f["kind"] == "dropout":
            missing[a:b, j] = True
        elif f["kind"] == "spike":
            jump = np.abs(r.frames[a:b, j] - c.frames[a:b, j])
            assert np.all(jump >= f["amplitude"] * 0.5 * (255.0 - 17.0) - 1e-9), f
        elif f["kind"] == "dead":
            assert b == r.n_frames
            assert np.all((r.frames[a:, j] == 255.0) | np.isnan(r.frames[a:, j]))
        else:
            assert np.all((r.frames[a:b, j] == c.frames[a, j]) | np.isnan(r.frames[a:b, j]))
    assert sum(f["kind"] == "spike" for f in r.meta["faults"]) > 10
    np.testing.assert_array_equal(np.isnan(r.frames), missing)
    np.testing.assert_array_equal(r.frames[~changed], c.frames[~changed])
    assert r.tracks == c.tracks and r.meta["door_angles_deg"] == c.meta["door_angles_deg"]


def test_the_yaml_nodes_hold_the_dataclass_defaults_and_reach_the_simulator():
    for name, cls in (("indoor", FaultConfig), ("rover", RoverFaultConfig)):
        node = OmegaConf.to_container(OmegaConf.load(Path(CONFIG_DIR) / "corpus" / f"{name}.yaml"))
        assert node["faults"] == dataclasses.asdict(cls()), name
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose(
            "simulate",
            overrides=[
                "corpus=rover",
                "corpus.n_train=1",
                "corpus.n_test=0",
                "corpus.faults.enabled=true",
                "corpus.faults.fraction=1.0",
                "corpus.faults.kinds=[stuck]",
                "corpus.faults.events_per_run=[1,1]",
            ],
        )
    corpus = instantiate(cfg.corpus)
    assert [f["kind"] for f in corpus.runs[0].meta["faults"]] == ["stuck"]
    assert corpus.generator["faults"]["kinds"] == ["stuck"]


@pytest.mark.parametrize(
    "faults, match",
    [
        ({"enabled": True, "kind": ["stuck"]}, r"faults: unknown settings \['kind'\]"),
        ({"kinds": ["wheel_stuck"]}, r"faults.kinds: unknown kinds \['wheel_stuck'\]"),
        ({"sensors": ["sonar_99"]}, r"faults.sensors: unknown sensors \['sonar_99'\]"),
        ({"runs": ["train_009"]}, r"faults.runs: unknown run ids \['train_009'\]"),
        ({"fraction": 1.5}, r"faults.fraction: must be in \[0, 1\]"),
        ({"dropout_burst_frames": [3, 1]}, r"faults.dropout_burst_frames: must satisfy"),
        ({"dead_reading": "zero"}, r"faults.dead_reading: must be one of"),
        ("yes", r"faults: expected a mapping"),
    ],
)
def test_bad_fault_settings_name_the_setting(faults, match):
    with pytest.raises(ValueError, match=match):
        indoor.simulate_corpus(1, 0, faults=faults)


def test_rover_wheels_must_be_driven():
    with pytest.raises(ValueError, match=r"faults.wheels: \['rr'\] are not driven wheels"):
        rover.simulate_corpus(1, 0, faults={"wheels": ["rr"]})
