"""Fault-aware places: relabelling from the simulators' fault truth, the pair grammar, models of
a place under a fault trained from the faulty segments, the pair decoded online and the
streaming fault alarm (class, sensor, onset)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from deploy_helpers import WITHOUT_TORCH, run_python
from hmm2torch.corpora.core import Corpus, Run, Segment, SensorSpec
from hmm2torch.deploy import Detector, FaultAlarm, OddsAlarm
from hmm2torch.deploy.bridge import from_network
from hmm2torch.features import Derivative, FeaturePipeline, SelectSensors
from hmm2torch.recognition.faults import (
    fault_classes,
    fault_factor_models,
    fault_grammar,
    fault_switches,
    fault_label,
    fault_states,
    fit_fault_factors,
    split_fault_label,
    with_fault_places,
    with_onset_components,
)
from hmm2torch.recognition.grammar import parse_grammar
from hmm2torch.recognition.network import compile_network


def _corpus():
    sensors = [SensorSpec("s0", "m"), SensorSpec("s1", "m")]
    runs = []
    for i, faults in enumerate(
        [
            [
                {"kind": "stuck", "sensor": "s0", "start": 15, "end": 35},
                {"kind": "dropout", "sensor": "s1", "start": 2, "end": 3},
            ],
            [],
            [
                {"kind": "dead", "sensor": "s1", "start": 50, "end": 60},
                {"kind": "stuck", "sensor": "s0", "start": 3, "end": 4},
            ],
        ]
    ):
        runs.append(
            Run(
                f"r{i}",
                np.zeros((60, 2)),
                np.arange(60) * 0.1,
                sensors,
                tracks={"place": [Segment(0, 20, "a"), Segment(20, 40, "b"), Segment(40, 60, "a")]},
                meta={"faults": faults},
            )
        )
    return Corpus("toy", sensors, {"place": ["a", "b"]}, runs, splits={"train": ["r0", "r1"], "test": ["r2"]})


def test_labels_round_trip_and_are_grammar_names():
    lab = fault_label("R.door", "wheel_stuck", "current_fl")
    assert lab == "R.door.fault.wheel_stuck.current_fl"
    assert split_fault_label(lab) == ("R.door", "wheel_stuck", "current_fl")
    assert split_fault_label("R.door") == ("R.door", None, None)
    assert list(parse_grammar(f"(R.door | {lab})+").models) == ["R.door", lab]
    with pytest.raises(ValueError, match=r"^sensor: '3x'"):
        fault_label("a", "stuck", "3x")


def test_relabelled_track_follows_the_truth():
    c = with_fault_places(_corpus(), "place", min_frames=2)
    states = fault_states(c.run("r0"))
    assert states[14] is None and states[15] == ("stuck", "s0") and states[35] is None  # dropouts are no state
    assert [(s.start, s.end, s.label) for s in c.run("r0").tracks["place"]] == [
        (0, 15, "a"),
        (15, 20, "a.fault.stuck.s0"),
        (20, 35, "b.fault.stuck.s0"),
        (35, 40, "b"),
        (40, 60, "a"),
    ]
    # a one-frame fault is shorter than min_frames: the place's label
    assert [s.label for s in c.run("r2").tracks["place"]] == ["a", "b", "a", "a.fault.dead.s1"]
    assert c.label_sets["place"] == ["a", "b", "a.fault.stuck.s0", "b.fault.stuck.s0", "a.fault.dead.s1"]
    assert fault_classes(c, "place") == {"a": [("stuck", "s0")], "b": [("stuck", "s0")]}
    g = fault_grammar("(a | b)+", fault_classes(c, "place"))
    assert g == (
        "((a | a.fault.stuck.s0 | a a.fault.stuck.s0 | a.fault.stuck.s0 a) | "
        "(b | b.fault.stuck.s0 | b b.fault.stuck.s0 | b.fault.stuck.s0 b))+"
    )
    assert set(parse_grammar(g).models) == {"a", "b", "a.fault.stuck.s0", "b.fault.stuck.s0"}
    clean = _corpus()
    for r in c.runs:  # the frames are untouched
        np.testing.assert_array_equal(r.frames, clean.run(r.run_id).frames)


def test_alarm_from_segments_latches_and_rearms():
    alarm = FaultAlarm(min_frames=3, frame_period=0.5)
    segs = [
        ("a", 0, 10),
        ("a.fault.stuck.s0", 10, 12),  # a blip: no alarm
        ("a", 12, 20),
        ("b.fault.stuck.s0", 20, 30),
        ("a.fault.stuck.s0", 30, 40),  # the same fault in the next place: latched
        ("a", 40, 50),
        ("a.fault.dead.s1", 50, 60),
    ]
    got = alarm.segments(segs)
    assert [(a.kind, a.sensor, a.onset, a.onset_time, a.raised_at) for a in got] == [
        ("stuck", "s0", 20, 10.0, 22),
        ("dead", "s1", 50, 25.0, 52),
    ]
    assert FaultAlarm(min_frames=3).segments([("a", 0, 100)]) == []
    # frames before first_frame do not count: a fault decided from frame 0 alarms from frame 1 on
    stuck = [("a.fault.stuck.s0", 0, 3), ("a", 3, 10), ("a.fault.stuck.s0", 10, 14)]
    got = [(a.onset, a.raised_at) for a in FaultAlarm(min_frames=3).segments(stuck)]
    assert got == [(0, 2), (10, 12)]  # re-armed by the 7 working frames between
    got = [(a.onset, a.raised_at) for a in FaultAlarm(min_frames=3, first_frame=1).segments(stuck)]
    assert got == [(10, 12)]  # frames 1-2 alone are a blip
    longer = [("a.fault.stuck.s0", 0, 5)]
    got = [(a.onset, a.raised_at) for a in FaultAlarm(min_frames=3, first_frame=1).segments(longer)]
    assert got == [(1, 3)]
    with pytest.raises(ValueError, match="^min_frames"):
        FaultAlarm(min_frames=0)
    with pytest.raises(ValueError, match="^frame_period"):
        FaultAlarm(frame_period=0.0)
    with pytest.raises(ValueError, match="^first_frame"):
        FaultAlarm(first_frame=-1)


def test_the_hosts_label_parsing_is_the_recognition_jobs():
    from hmm2torch.deploy.host import FAULT_SEP as HOST_SEP
    from hmm2torch.deploy.host import fault_state
    from hmm2torch.recognition.faults import FAULT_SEP

    assert HOST_SEP == FAULT_SEP
    for label in ("door", fault_label("door", "stuck", "sonar_3"), fault_label("big_hill", "wheel_broken", "left")):
        _, kind, sensor = split_fault_label(label)
        assert fault_state(label) == (None if kind is None else (kind, sensor))


def _fit_models(corpus, track, pipe):
    """One 2-state left-right HMM2 per label, trained by the recognition job's EM on its segments."""
    from hmm2torch.experiments.config import HMMConfig, PlaceEMConfig
    from hmm2torch.experiments.recognize.train import train_track_models

    models, _ = train_track_models(
        corpus,
        track,
        pipe,
        HMMConfig(n_states=2),
        PlaceEMConfig(n_iter=4, embedded_iter=0),
        min_length=3,
        progress_bar=False,
    )
    return models


def _simulate(n_runs, stuck_runs, seed):
    """Runs of places a (level 0) / b (level 3) on two sensors; in ``stuck_runs`` sensor s0 is
    stuck at 8 from a random frame on for 40 frames (the truth in meta)."""
    rng = np.random.default_rng(seed)
    sensors = [SensorSpec("s0", "m"), SensorSpec("s1", "m")]
    runs = []
    for i in range(n_runs):
        segs, t, lab = [], 0, "a"
        while t < 200:
            n = int(rng.integers(25, 45))
            segs.append(Segment(t, min(200, t + n), lab))
            t, lab = t + n, "b" if lab == "a" else "a"
        level = np.concatenate([np.full(s.length, 0.0 if s.label == "a" else 3.0) for s in segs])
        x = level[:, None] + rng.normal(scale=0.4, size=(200, 2))
        faults = []
        if i in stuck_runs:
            start = int(rng.integers(40, 120))
            x[start : start + 40, 0] = 8.0 + rng.normal(scale=0.05, size=40)
            faults.append({"kind": "stuck", "sensor": "s0", "start": start, "end": start + 40})
        runs.append(Run(f"r{i}", x, np.arange(200) * 0.1, sensors, tracks={"place": segs}, meta={"faults": faults}))
    ids = [r.run_id for r in runs]
    return Corpus("sim", sensors, {"place": ["a", "b"]}, runs, splits={"train": ids[:-2], "test": ids[-2:]})


HOST_ALARM = (
    WITHOUT_TORCH
    + """
host = load_host(sys.argv[1])
det = host.load_detector(sys.argv[1] + "/det.json", runtime="onnx")
out = []
for path in sys.argv[2:]:
    x = np.load(path)
    det.reset()
    alarm = host.FaultAlarm(min_frames=5, frame_period=det.meta["frame_period_s"])
    odds = host.OddsAlarm(threshold=2.0, min_frames=2, frame_period=det.meta["frame_period_s"]).attach(det)
    raised, by_odds = [], []
    for t in range(x.shape[0]):
        events = det.push(x[t])
        raised += alarm.watch(det, events)
        by_odds += odds.watch(det, events)
    events = det.flush()
    raised += alarm.watch(det, events)
    by_odds += odds.watch(det, events)
    odds.detach(det)
    assert not det.frame_hooks
    out.append([[list(a) for a in raised], [list(a) for a in by_odds]])
print_json(out)
"""
)


def _host_alarms(rec, tmp_path, runs: list[str]) -> list:
    """The alarms of the exported detector's own host (numpy and onnxruntime, torch and hmm2torch
    blocked) on the saved runs ``runs`` (.npy paths): per run [FaultAlarm alarms, OddsAlarm alarms]."""
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    from hmm2torch.deploy import export

    export(rec, str(tmp_path / "art"), "det", max_lag=30, onnx_window=1)
    return run_python(HOST_ALARM, [tmp_path / "art", *runs], cwd=tmp_path)


@pytest.mark.parametrize("switch", [0.0, 0.05])
def test_fault_models_trained_from_faulty_runs_decode_the_pair_and_raise_the_alarm(tmp_path, switch):
    corpus = with_fault_places(_simulate(9, stuck_runs={1, 3, 4, 6, 8}, seed=5), "place", min_frames=5)
    classes = fault_classes(corpus, "place")
    assert classes == {"a": [("stuck", "s0")], "b": [("stuck", "s0")]}
    pipe = FeaturePipeline([SelectSensors(["s0", "s1"])])
    pipe.bind(["s0", "s1"])
    pipe.fit([torch.zeros(4, 2)])
    models = _fit_models(corpus, "place", pipe)
    assert set(models) == {"a", "b", "a.fault.stuck.s0", "b.fault.stuck.s0"}
    grammar = parse_grammar(fault_grammar("(a | b)+", classes))
    # switch > 0: a fault starting or ending inside a place may also switch there in place
    net = compile_network(grammar, models, switches=fault_switches(classes, switch))
    rec = from_network(net, pipe, "place", [{"name": "s0"}, {"name": "s1"}], frame_period=0.1)
    seen = []
    for run in corpus.split_runs("test"):
        truth = [f for f in run.meta["faults"] if f["kind"] == "stuck"]
        det = Detector(rec.decoder(max_lag=30))
        alarm = FaultAlarm(min_frames=5, frame_period=0.1)
        odds = OddsAlarm(threshold=2.0, min_frames=2, frame_period=0.1)
        x = torch.as_tensor(run.frames, dtype=torch.float32)
        raised, by_odds = [], []
        for t in range(x.shape[0]):
            events = det.push(x[t])
            raised += alarm.watch(det, events)
            by_odds += odds.watch(det, events)  # one frame per push: every frame, unattached
        raised += alarm.watch(det, det.flush())
        places = [split_fault_label(lab)[0] for lab, _, _ in rec.segments(x)]
        assert set(places) <= {"a", "b"}
        assert len(raised) == len(truth)  # one alarm per injected fault, none on a clean run
        for a, f in zip(raised, truth):
            assert (a.kind, a.sensor) == ("stuck", "s0")
            assert abs(a.onset - f["start"]) <= 2
            assert a.raised_at - f["start"] <= 20  # within 2 s at 10 Hz
        assert [(a.kind, a.sensor) for a in by_odds] == [("stuck", "s0")] * len(truth)
        for a, f in zip(by_odds, truth):
            assert abs(a.onset - f["start"]) <= 2 and a.raised_at - f["start"] <= 20
        seen.append([[list(a) for a in raised], [list(a) for a in by_odds]])
        np.save(tmp_path / f"{run.run_id}.npy", x.numpy())
    # the exported detector's own host raises the same alarms with numpy and onnxruntime alone
    runs = [str(tmp_path / f"{r.run_id}.npy") for r in corpus.split_runs("test")]
    assert _host_alarms(rec, tmp_path, runs) == seen
    assert all(any(run[k] for run in seen) for k in (0, 1))  # the comparison covers raised alarms of both


def _torch_alarms(rec, x):
    det = Detector(rec.decoder(max_lag=30))
    alarm = FaultAlarm(min_frames=5, frame_period=0.1)
    odds = OddsAlarm(threshold=2.0, min_frames=2, frame_period=0.1)
    raised, by_odds = [], []
    for t in range(x.shape[0]):
        events = det.push(x[t])
        raised += alarm.watch(det, events)
        by_odds += odds.watch(det, events)
    raised += alarm.watch(det, det.flush())
    return raised, by_odds


def test_onset_components_take_the_jump_to_a_dead_reading(tmp_path):
    """A sensor that dies jumps to its dead reading: its derivative at the onset frame is far
    out of the factor's density (exactly constant afterwards, the narrowest of all), so that a
    clean place takes that frame; with onset components the pair model takes it, the decoder
    stays in the true place through the onset, and the exported host (numpy and onnxruntime,
    two components per state) raises the alarms the torch detector raises."""
    from hmm2torch.experiments.config import HMMConfig, PlaceEMConfig
    from hmm2torch.experiments.recognize.train import train_track_models

    clean = _simulate(9, stuck_runs=set(), seed=7)
    rng = np.random.default_rng(3)
    for i in (1, 3, 4, 6, 8):  # s0 dies (reads -6 exactly) from a random frame to the end
        run = clean.runs[i]
        start = int(rng.integers(60, 140))
        run.frames[start:, 0] = -6.0
        run.meta["faults"] = [{"kind": "dead", "sensor": "s0", "start": start, "end": 200}]
    corpus = with_fault_places(clean, "place", min_frames=5)
    pipe = FeaturePipeline([SelectSensors(["s0", "s1"]), Derivative(keep=True)])
    pipe.fit(corpus.split_runs("train"))
    places, _ = train_track_models(
        corpus,
        "place",
        pipe,
        HMMConfig(n_states=2),
        PlaceEMConfig(n_iter=4, embedded_iter=0),
        labels=["a", "b"],
        min_length=3,
        progress_bar=False,
    )
    factors = fit_fault_factors(corpus.split_runs("train"), pipe, kinds=("dead",), var_floor=1e-5)
    assert set(factors) == {("dead", "s0")}
    members = {**places, **fault_factor_models(places, factors)}
    classes = {"a": [("dead", "s0")], "b": [("dead", "s0")]}
    grammar = parse_grammar(fault_grammar("(a | b)+", classes))
    run = corpus.split_runs("test")[-1]  # r8: dead from its onset on
    onset = run.meta["faults"][0]["start"]
    truth = [None] * run.n_frames
    for seg in run.tracks["place"]:
        truth[seg.start : seg.end] = [split_fault_label(seg.label)[0]] * seg.length
    x = torch.as_tensor(run.frames, dtype=torch.float32)
    decoded = {}
    for with_onset in (False, True):
        models = with_onset_components(members, factors, ["dead"]) if with_onset else members
        net = compile_network(grammar, models, switches=fault_switches(classes, 0.05))
        rec = from_network(net, pipe, "place", [{"name": "s0"}, {"name": "s1"}], frame_period=0.1)
        labels = [None] * run.n_frames
        for lab, a, b in rec.segments(x):
            labels[a:b] = [lab] * (b - a)
        decoded[with_onset] = labels
    place = truth[onset]
    assert decoded[False][onset] in ("a", "b")  # without: a clean place takes the jump
    assert decoded[True][onset] == fault_label(place, "dead", "s0")
    after = decoded[True][onset:]
    assert all(split_fault_label(lab)[1:] == ("dead", "s0") for lab in after)
    right = [split_fault_label(lab)[0] == t for lab, t in zip(decoded[True], truth)]
    assert np.mean(right) >= 0.95
    # the exported detector (two components per state) raises the torch detector's alarms
    raised, by_odds = _torch_alarms(rec, x)
    assert [(a.kind, a.sensor) for a in raised] == [("dead", "s0")] and abs(raised[0].onset - onset) <= 1
    np.save(tmp_path / "r8.npy", x.numpy())
    assert _host_alarms(rec, tmp_path, [str(tmp_path / "r8.npy")]) == [
        [[list(a) for a in raised], [list(a) for a in by_odds]]
    ]
