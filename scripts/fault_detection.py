"""Rover fault detection with fault-aware places (``hmm2torch.recognition.faults``): simulate a
rover corpus with stuck sensors in some runs, train one model per (situation, sensor state) seen in
training (the recognition job's EM on the relabelled segments), decode every test run online and
raise the streaming fault alarm; print detection, false alarms and situation frame accuracy.

    python scripts/fault_detection.py --n-train 20 --n-test 10 --seeds 0
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np


def run_seed(args: argparse.Namespace, seed: int) -> dict:
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    from hmm2torch.deploy import Detector, FaultAlarm
    from hmm2torch.deploy.bridge import from_network
    from hmm2torch.experiments.config import HMMConfig, PlaceEMConfig
    from hmm2torch.experiments.recognize.train import train_track_models
    from hmm2torch.recognition.faults import (
        fault_classes,
        fault_grammar,
        split_fault_label,
        with_fault_places,
    )
    from hmm2torch.recognition.grammar import parse_grammar
    from hmm2torch.recognition.network import compile_network
    from hmm2torch.sim import rover

    conf = Path(__file__).resolve().parents[1] / "conf"
    n_train_faulty = int(round(args.train_fraction * args.n_train))
    n_test_faulty = int(round(args.fraction * args.n_test))
    faulty_runs = [f"train_{i:03d}" for i in range(n_train_faulty)] + [f"test_{i:03d}" for i in range(n_test_faulty)]
    faults = dict(
        enabled=True,
        runs=faulty_runs,
        kinds=list(args.kinds),
        sensors=list(args.sensors),
        events_per_run=[1, 1],
        stuck_duration_s=[args.duration, args.duration * 2],
    )
    corpus = rover.simulate_corpus(args.n_train, args.n_test, seed=seed, faults=faults)
    pipe = instantiate(OmegaConf.load(conf / "features" / "rover_all.yaml"), _convert_="all")
    pipe.fit(corpus.split_runs("train"))
    track = "global"
    pairs = with_fault_places(corpus, track, kinds=args.kinds, min_frames=args.min_length)
    trainable = [
        lab
        for lab in pairs.label_sets[track]
        if any(
            s.label == lab and s.length >= args.min_length for r in pairs.split_runs("train") for s in r.tracks[track]
        )
    ]
    classes = {
        place: [st for st in states if f"{place}.fault.{st[0]}.{st[1]}" in trainable]
        for place, states in fault_classes(pairs, track).items()
    }
    t0 = time.perf_counter()
    models, _ = train_track_models(
        pairs,
        track,
        pipe,
        HMMConfig(n_states=args.n_states),
        PlaceEMConfig(n_iter=args.n_iter, embedded_iter=0),
        labels=trainable,
        min_length=args.min_length,
        progress_bar=False,
    )
    train_s = time.perf_counter() - t0
    rec_cfg = OmegaConf.load(conf / "recognition" / "rover.yaml")
    grammar = parse_grammar(fault_grammar(str(rec_cfg.grammar[track]), classes), models=list(models))
    net = compile_network(grammar, models, entry_penalty=args.entry_penalty)
    sensors = [{"name": s.name, "unit": s.unit} for s in corpus.sensors]
    rec = from_network(net, pipe, track, sensors, frame_period=corpus.frame_period)
    fp = float(corpus.frame_period)
    window = int(round(args.within_s / fp))
    n_faults = detected = false_alarms = clean_runs = clean_alarms = 0
    acc = {"faulty": [], "clean": []}
    for run in corpus.split_runs("test"):
        truth = [f for f in run.meta.get("faults", []) if f["kind"] in args.kinds]
        det = Detector(rec.decoder(max_lag=args.max_lag))
        alarm = FaultAlarm(min_frames=args.min_frames, frame_period=fp)
        raised = []
        labels = []
        for t in range(run.n_frames):
            ev = det.push(run.frames[t])
            raised += alarm.watch(det, ev)
            labels += ev
        ev = det.flush()
        raised += alarm.watch(det, ev)
        labels += ev
        hit = set()
        for a in raised:
            match = [
                i
                for i, f in enumerate(truth)
                if (a.kind, a.sensor) == (f["kind"], f["sensor"]) and f["start"] <= a.raised_at <= f["start"] + window
            ]
            if match:
                hit.add(match[0])
            else:
                false_alarms += 1
        if args.verbose:
            print(
                f"{run.run_id}: truth "
                + str([(f["kind"], f["sensor"], f["start"], f["end"]) for f in truth])
                + " alarms "
                + str([(a.kind, a.sensor, a.onset, a.raised_at) for a in raised])
            )
        n_faults += len(truth)
        detected += len(hit)
        if not truth:
            clean_runs += 1
            clean_alarms += len(raised)
        decoded = np.empty(run.n_frames, dtype=object)
        for e in labels:
            decoded[e.start : e.end] = split_fault_label(e.label)[0]
        acc["faulty" if truth else "clean"].append(float(np.mean(decoded == run.frame_labels(track))))
    return {
        "seed": seed,
        "models": len(models),
        "fault_classes": sum(len(v) for v in classes.values()),
        "faults": n_faults,
        "detected": detected,
        "false_alarms": false_alarms,
        "clean_runs": clean_runs,
        "clean_alarms": clean_alarms,
        "frame_acc_faulty": float(np.mean(acc["faulty"])) if acc["faulty"] else float("nan"),
        "frame_acc_clean": float(np.mean(acc["clean"])) if acc["clean"] else float("nan"),
        "train_s": train_s,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n-train", type=int, default=20)
    p.add_argument("--n-test", type=int, default=10)
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--fraction", type=float, default=0.5, help="share of the test runs with a fault")
    p.add_argument("--train-fraction", type=float, default=1.0, help="share of the training runs with a fault")
    p.add_argument("--kinds", nargs="+", default=["stuck"])
    p.add_argument("--sensors", nargs="+", default=["roll", "current_lf"])
    p.add_argument("--duration", type=float, default=20.0, help="shortest stuck fault, s (longest: twice)")
    p.add_argument("--n-states", type=int, default=5)
    p.add_argument("--n-iter", type=int, default=8)
    p.add_argument("--min-length", type=int, default=5, help="frames: shorter fault parts keep the place label")
    p.add_argument("--min-frames", type=int, default=5, help="frames a fault state lasts before the alarm")
    p.add_argument("--max-lag", type=int, default=5)
    p.add_argument("--entry-penalty", type=float, default=0.0)
    p.add_argument("--within-s", type=float, default=2.0, help="an alarm counts when raised this soon after onset")
    p.add_argument("--verbose", action="store_true", help="print each test run's faults and alarms")
    args = p.parse_args()
    rows = [run_seed(args, s) for s in args.seeds]
    keys = list(rows[0])
    print("| " + " | ".join(keys) + " |")
    print("|" + "---|" * len(keys))
    for r in rows:
        print("| " + " | ".join(f"{v:.3f}" if isinstance(v, float) else str(v) for v in r.values()) + " |")


if __name__ == "__main__":
    main()
