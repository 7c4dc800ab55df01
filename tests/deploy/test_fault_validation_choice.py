"""The validation choice of ``scripts/fault_detection.py``: false alarms bound first, then
detections less false alarms per clean run, ties to the more conservative alarm."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

from deploy_helpers import WITHOUT_TORCH, run_python

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "fault_detection.py"


def _script():
    spec = importlib.util.spec_from_file_location("fault_detection", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _counts(detected, faults, clean_alarms, clean_runs, wrong=0):
    return {
        "detected": detected,
        "faults": faults,
        "clean_alarms": clean_alarms,
        "clean_runs": clean_runs,
        "wrong": wrong,
    }


def test_validation_points_in_order():
    mod = _script()
    points = {  # name -> (counts, min_frames, penalty)
        "loud": (_counts(4, 4, 2, 12, 2), 2, 0.0),  # 1.7 false / 10: over the bound
        "one_false": (_counts(4, 4, 1, 12, 1), 3, 0.0),  # 4/4 - 1/12
        "quiet_small": (_counts(3, 4, 0, 12), 3, 0.0),  # 3/4: less than 1 - 1/12
        "quiet_large": (_counts(3, 4, 0, 12), 8, 0.0),  # a tie: the larger min_frames
        "quiet_large_neg": (_counts(3, 4, 0, 12), 8, -10.0),  # and the more negative penalty
    }
    keys = {k: mod.validation_key(c, m, p, 1.0) for k, (c, m, p) in points.items()}
    order = sorted(keys, key=keys.get, reverse=True)
    assert order == ["one_false", "quiet_large_neg", "quiet_large", "quiet_small", "loud"]
    # every point over the bound: the fewest false alarms wins
    over = {k: mod.validation_key(c, m, p, 0.5) for k, (c, m, p) in points.items() if k in ("loud", "one_false")}
    assert max(over, key=over.get) == "one_false"
    # a false alarm per clean run weighs as a missed fault per faulty run
    a = mod.validation_key(_counts(4, 4, 1, 10), 2, 0.0, 1.0)
    b = mod.validation_key(_counts(3, 4, 0, 10), 2, 0.0, 1.0)
    assert a > b  # 1 - 0.1 > 0.75
    c = mod.validation_key(_counts(4, 4, 3, 10), 2, 0.0, 10.0)  # 1 - 0.3 < 0.75
    assert c < b


def test_alarm_rules_on_validation_ties_go_to_the_more_conservative():
    mod = _script()

    class Args:
        alarm = ["consecutive", "odds"]
        min_frames = [5, 2]
        thresholds = [0.0, -4.0]
        odds_frames = [2, 1]

    points = mod.alarm_points(Args())
    assert points == [
        ("consecutive", 2),
        ("consecutive", 5),
        ("odds", -4.0, 1),
        ("odds", -4.0, 2),
        ("odds", 0.0, 1),
        ("odds", 0.0, 2),
    ]
    same = _counts(3, 4, 0, 10)
    keys = {p: mod.validation_key(same, mod.conservative(p), -10.0, 1.0) for p in points if p[0] == "odds"}
    assert max(keys, key=keys.get) == ("odds", 0.0, 2)  # a tie: the larger threshold, then min_frames
    better = mod.validation_key(_counts(4, 4, 0, 10), mod.conservative(("odds", -4.0, 1)), -10.0, 1.0)
    assert better > max(keys.values())  # a detection more wins over conservatism
    assert mod.alarm_name(("odds", -4.0, 2)) == "odds > -4 for 2 frames"


def test_ties_on_alarms_go_to_the_more_accurate_model_set():
    mod = _script()
    same = _counts(3, 4, 0, 10)
    plain = mod.validation_key(same, 8, -10.0, 1.0, accuracy=0.80)
    adapted = mod.validation_key(same, 5, -10.0, 1.0, accuracy=0.85)
    assert adapted > plain  # before the alarm's conservatism
    assert mod.validation_key(_counts(4, 4, 0, 10), 2, 0.0, 1.0, accuracy=0.5) > adapted  # detections first
    noisy = mod.validation_key(_counts(3, 4, 0, 10, wrong=1), 8, -10.0, 1.0, accuracy=0.99)
    assert noisy < plain  # fewer wrong alarms before accuracy


@pytest.mark.slow
def test_the_script_runs_with_gains_and_onset_components(monkeypatch, capsys):
    """A tiny end-to-end run of the script with the current-gain maps and onset components chosen
    on validation against none: it prints the transforms and one table row with its choice."""
    mod = _script()
    argv = (
        "x --seeds 0 --n-train 6 --n-val 4 --val-fraction 0.5 --n-test 2 --factor-runs 4 --sensors roll current_lf "
        "--wheels lf --n-iter 1 --penalties -10 --alarm consecutive --min-frames 8 --factor-var-floor 1e-5 "
        "--shift off gain --shift-kinds wheel_stuck wheel_broken --transform-sensors current_lm current_rm "
        "--onset-kinds dead --entry first --switch 0.01 --verbose"
    ).split()
    monkeypatch.setattr(sys, "argv", argv)
    mod.main()
    out = capsys.readouterr().out
    transforms = [line for line in out.splitlines() if " transform " in line]
    assert transforms and all("current_lm" in line and "roll" not in line.split(":", 1)[1] for line in transforms)
    rows = [line for line in out.splitlines() if line.startswith("| 0 |")]
    assert len(rows) == 1 and ("'gain'" in rows[0] or "'off'" in rows[0])


@pytest.mark.slow
def test_a_situation_network_leaves_the_alarms_as_they_are(monkeypatch, capsys):
    """``--situation-shift``: the situations come from a second network (current gains, onset
    components), while the alarms and the validation choice are those of the run without it."""
    import hmm2torch.experiments.recognize.train as train

    trained: dict = {}  # both runs fit the same place models: the second takes the first's
    fit = train.train_track_models

    def train_once(*args, **kwargs):
        key = tuple(kwargs.get("labels") or ())
        if key not in trained:
            trained[key] = fit(*args, **kwargs)
        return trained[key]

    monkeypatch.setattr(train, "train_track_models", train_once)
    mod = _script()
    base = (
        "x --seeds 0 --n-train 6 --n-val 4 --val-fraction 0.5 --n-test 2 --factor-runs 4 --sensors roll current_lf "
        "--wheels lf --n-iter 1 --penalties -10 --alarm consecutive --min-frames 5 8 --factor-var-floor 1e-5 "
        "--shift off --shift-kinds wheel_stuck wheel_broken --transform-sensors current_lm current_rm "
        "--entry first --switch 0.01 --verbose"
    )
    outputs = []
    for extra in ("", " --situation-shift gain --situation-onset-kinds dead"):
        monkeypatch.setattr(sys, "argv", (base + extra).split())
        mod.main()
        outputs.append(capsys.readouterr().out.splitlines())
    alarms = [[line for line in out if line.startswith(("test_", "seed 0 chosen"))] for out in outputs]
    assert alarms[0] and alarms[0] == alarms[1]
    assert not any(" transform " in line for line in outputs[0])
    assert any(" transform " in line for line in outputs[1])
    rows = [[line for line in out if line.startswith("| 0 |")] for out in outputs]
    assert len(rows[0]) == len(rows[1]) == 1
    assert "| alarm network |" in rows[0][0] and "| shift gain, onset dead |" in rows[1][0]


HOST_PAIR = (
    WITHOUT_TORCH
    + """
root = sys.argv[1]
host = load_host(root + "/alarm")
alarm_det = host.load_detector(root + "/alarm/detector.json", runtime="onnx")
situation_det = host.load_detector(root + "/situations/detector.json", runtime="onnx")
rule = json.load(open(root + "/alarm/alarm_rule.json"))
rule_class = getattr(host, rule.pop("rule"))
out = []
for path in sys.argv[2:]:
    x = np.load(path)
    alarm_det.reset()
    situation_det.reset()
    alarm = rule_class(**rule)
    raised, labels = [], np.empty(x.shape[0], dtype=object)
    for t in range(x.shape[0]):
        raised += alarm.watch(alarm_det, alarm_det.push(x[t]))
        for e in situation_det.push(x[t]):
            labels[e.start : e.end] = e.label.split(".fault.")[0]
    raised += alarm.watch(alarm_det, alarm_det.flush())
    for e in situation_det.flush():
        labels[e.start : e.end] = e.label.split(".fault.")[0]
    out.append([[[a.kind, a.sensor, a.onset, a.raised_at] for a in raised], [str(v) for v in labels]])
print_json(out)
"""
)


@pytest.mark.slow
def test_the_exported_alarm_and_situation_detectors_give_the_scripts_test_decoding(tmp_path, capsys):
    """``--export-dir``: the alarm network's detector with its chosen rule and the situation
    network's detector, run by their own host (numpy and onnxruntime, torch and hmm2torch
    blocked), raise the script's test alarms and decode its faulty test runs' situations."""
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    import json

    import numpy as np

    mod = _script()
    argv = (
        "--seeds 0 --n-train 6 --n-val 4 --val-fraction 0.5 --n-test 4 --factor-runs 4 --sensors roll current_lf "
        "--wheels lf --n-iter 1 --penalties -10 --alarm consecutive --min-frames 5 8 --factor-var-floor 1e-5 "
        "--shift off --shift-kinds wheel_stuck wheel_broken --transform-sensors current_lm current_rm "
        "--situation-shift gain --situation-onset-kinds dead --entry first --switch 0.01 --verbose "
        f"--export-dir {tmp_path / 'art'}"
    ).split()
    mod.main(argv)
    lines = capsys.readouterr().out.splitlines()
    root = tmp_path / "art" / "seed0"
    rule = json.loads((root / "alarm" / "alarm_rule.json").read_text())
    chosen = [line for line in lines if line.startswith("seed 0 chosen on validation")][0]
    assert rule["rule"] == "FaultAlarm" and chosen.endswith(f"min_frames {rule['min_frames']}")
    corpus, _ = mod.simulate_runs(mod.parse_args(argv), 0)
    runs = corpus.split_runs("test")
    paths = []
    for run in runs:
        paths.append(str(tmp_path / f"{run.run_id}.npy"))
        np.save(paths[-1], np.asarray(run.frames, dtype=np.float32))
    host = run_python(HOST_PAIR, [root, *paths], cwd=tmp_path, timeout=300)
    decoded_lines = 0
    for run, (alarms, labels) in zip(runs, host):
        line = [x for x in lines if x.startswith(f"{run.run_id}: truth ")]
        assert len(line) == 1
        assert line[0].split(" alarms(", 1)[1].split(") ", 1)[1] == repr([tuple(a) for a in alarms])
        decoded = [x for x in lines if x.startswith(f"seed 0 test {run.run_id} decoded: ")]
        if decoded:  # the faulty runs' situations, frame for frame
            decoded_lines += 1
            assert decoded[0].split(" decoded: ", 1)[1] == mod.label_runs(labels)
    assert decoded_lines == 2
    assert any(alarms for alarms, _ in host)  # the faulty runs raise alarms to compare
