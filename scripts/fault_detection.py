"""Rover fault detection with fault-aware places (``hmm2torch.recognition.faults``): simulate a
rover corpus with one sensor or wheel fault in some runs, build a model per (situation, sensor
state), decode every run online and raise the streaming fault alarm; print per seed the faults
injected, those detected with the right sensor within ``--within-s`` of onset, false alarms per
10 clean test runs and situation frame accuracy on faulty and clean test runs.

Models (``--models``): ``factor`` (default) trains the situation models on the clean frames and
builds each (situation, fault) model from them with a sensor-state factor fitted on the faulty
training frames of that fault, pooled over situations (``fault_factor_models``; the training runs
and ``--factor-runs`` more simulated faulty training runs with two faults each, a seed of their
own, used for the factors only); ``pair`` trains
one model per (situation, fault) pair on its own segments. The fault entry penalty, the
alarm's ``min_frames`` and, where several are given, the factor variance floor, the side-exit
probability (``side_exits``), whether the ``--shift-kinds`` factors shift the other columns
(``--shift``), the prior weight of the ``--adapt-kinds`` pair models' adaptation (``--adapt-tau``;
``adapt_fault_models``) and the in-place switch probability (``--switch``: a fault starting or ending inside
a situation changes only the sensor state; ``fault_switches``) are chosen on validation runs (simulated beside the training runs, never the test
runs; ``--val-fraction`` of them with a fault): among the points with at most ``--max-false``
false alarms per 10 clean validation runs, the highest share of faults detected less the false
alarms per clean run; ties to fewer wrong alarms, the higher situation frame accuracy of the
validation runs, the larger ``min_frames``, the more negative penalty (the more conservative
alarm), then the first floor, side exit, ``--shift``, ``--adapt-tau`` and ``--switch`` given;
the test runs are decoded once, at that point.

With ``--situation-shift`` (and ``--situation-onset-kinds``) the situations are decoded by a
second network: the same place models and factors, that ``--shift`` and those onset components,
at the chosen point's penalty, side exit, floor, adaptation and switch. The alarms and the
validation choice stay on the first network; on a robot the two run side by side, one for
the fault alarm and one for the situation labels.

    python scripts/fault_detection.py --seeds 0 1 2 3 4
"""

from __future__ import annotations

import argparse
import copy
import re
import time
from pathlib import Path

import numpy as np


def alarm_points(args) -> list[tuple]:
    """The alarm rules to score: ``("consecutive", min_frames)`` (``FaultAlarm``) and
    ``("odds", threshold, min_frames)`` (``OddsAlarm``)."""
    points: list[tuple] = []
    if "consecutive" in args.alarm:
        points += [("consecutive", m) for m in sorted(set(args.min_frames))]
    if "odds" in args.alarm:
        points += [("odds", float(h), m) for h in sorted(set(args.thresholds)) for m in sorted(set(args.odds_frames))]
    return points


def alarm_name(point: tuple) -> str:
    if point[0] == "consecutive":
        return f"consecutive min_frames {point[1]}"
    return f"odds > {point[1]:g} for {point[2]} frames"


def conservative(point: tuple) -> tuple:
    """Ties on validation go to the larger value (the more conservative alarm)."""
    return (point[1],) if point[0] == "consecutive" else (point[1], point[2])


EVIDENCE_FRAMES = (-1, 15)  # frames around a fault's onset whose log odds are recorded


def decode_runs(rec, runs, points, fp, window, max_lag, kinds, first_frame=0, rearm_frames=10) -> dict:
    """Online decoding of ``runs``: per alarm point (:func:`alarm_points`), the alarm counts;
    the frame accuracy; per fault, the log odds of its (kind, sensor) against working sensors
    around its onset (:data:`EVIDENCE_FRAMES`)."""
    from hmm2torch.deploy import Detector, FaultAlarm, OddsAlarm
    from hmm2torch.recognition.faults import split_fault_label

    counts = {
        m: {
            "faults": 0,
            "detected": 0,
            "right_kind": 0,
            "late": 0,
            "wrong": 0,
            "clean_runs": 0,
            "clean_alarms": 0,
            "short": 0,
            "short_detected": 0,
            "delays": [],
        }
        for m in points
    }
    acc = {"faulty": [], "clean": []}
    per_run: dict = {}  # run id -> (frame right (T,), frame in a fault (T,))
    lines = []
    evidence = []
    for run in runs:
        truth = [f for f in run.meta.get("faults", []) if f["kind"] in kinds]
        det = Detector(rec.decoder(max_lag=max_lag))
        alarms = {}
        for m in points:
            if m[0] == "consecutive":
                alarms[m] = FaultAlarm(min_frames=m[1], frame_period=fp, first_frame=first_frame)
            else:
                alarms[m] = OddsAlarm(
                    threshold=m[1], min_frames=m[2], rearm_frames=rearm_frames, frame_period=fp, first_frame=first_frame
                )
        probe = OddsAlarm()
        raised = {m: [] for m in points}
        labels = []
        trace = []
        states = None
        for t in range(run.n_frames):
            ev = det.push(run.frames[t])
            now, odds, onsets = probe.frame_stats(det)
            states = probe.fault_states
            trace.append(odds.copy())
            for m, a in alarms.items():
                if m[0] == "consecutive":
                    raised[m] += a.watch(det, ev)
                else:
                    raised[m] += a.observe(now, odds, onsets, states)
            labels += ev
        ev = det.flush()
        for m, a in alarms.items():
            if m[0] == "consecutive":
                raised[m] += a.watch(det, ev)
        labels += ev
        trace = np.array(trace)
        for f in truth:
            st = (f["kind"], f["sensor"])
            if states is not None and st in states:
                a, b = int(f["start"]) + EVIDENCE_FRAMES[0], int(f["start"]) + EVIDENCE_FRAMES[1]
                col = trace[max(a, 0) : min(b, run.n_frames), states.index(st)]
                evidence.append(
                    {
                        "run": run.run_id,
                        "kind": f["kind"],
                        "sensor": f["sensor"],
                        "start": int(f["start"]),
                        "odds": [float(v) for v in col],
                        "first": max(a, 0) - int(f["start"]),
                    }
                )
        for m in points:
            c, hit = counts[m], {}
            for a in raised[m]:
                same = [i for i, f in enumerate(truth) if a.sensor == f["sensor"]]
                onset = [i for i in same if truth[i]["start"] <= a.raised_at <= truth[i]["start"] + window]
                if onset and onset[0] not in hit:
                    hit[onset[0]] = a
                elif not any(truth[i]["start"] <= a.raised_at < truth[i]["end"] for i in same):
                    c["wrong"] += 1
            c["late"] += sum(
                1
                for i, f in enumerate(truth)
                if i not in hit
                and any(a.sensor == f["sensor"] and f["start"] <= a.raised_at < f["end"] for a in raised[m])
            )
            c["delays"] += [
                min(
                    (
                        a.raised_at - f["start"]
                        for a in raised[m]
                        if a.sensor == f["sensor"] and f["start"] <= a.raised_at < f["end"]
                    ),
                    default=-1,
                )
                for f in truth
            ]
            c["faults"] += len(truth)
            c["detected"] += len(hit)
            # faults the run ends within the window of their onset (at most that long to alarm)
            short = [i for i, f in enumerate(truth) if min(int(f["end"]), run.n_frames) - int(f["start"]) < window]
            c["short"] += len(short)
            c["short_detected"] += sum(1 for i in short if i in hit)
            c["right_kind"] += sum(1 for i, a in hit.items() if a.kind == truth[i]["kind"])
            if not truth:
                c["clean_runs"] += 1
                c["clean_alarms"] += len(raised[m])
        for m in points:
            lines.append(
                f"{run.run_id}: truth {[(f['kind'], f['sensor'], f['start'], f['end']) for f in truth]} "
                f"alarms({alarm_name(m)}) {[(a.kind, a.sensor, a.onset, a.raised_at) for a in raised[m]]}"
            )
        decoded = np.empty(run.n_frames, dtype=object)
        for e in labels:
            decoded[e.start : e.end] = split_fault_label(e.label)[0]
        right = decoded == run.frame_labels("global")
        acc["faulty" if truth else "clean"].append(float(np.mean(right)))
        in_fault = np.zeros(run.n_frames, dtype=bool)
        for f in run.meta.get("faults", []):
            if f["kind"] in kinds:
                in_fault[max(0, int(f["start"])) : int(f["end"])] = True
        per_run[run.run_id] = (right, in_fault, decoded, run.frame_labels("global"))
    return {"counts": counts, "acc": acc, "lines": lines, "evidence": evidence, "per_run": per_run}


def label_runs(labels) -> str:
    """Per-frame labels as ``label[start:end]`` runs."""
    cut = [0, *(t for t in range(1, len(labels)) if labels[t] != labels[t - 1]), len(labels)]
    return " ".join(f"{labels[a]}[{a}:{b}]" for a, b in zip(cut, cut[1:]))


def print_evidence(evidence: list, label: str) -> None:
    """Per fault, the log odds of its (kind, sensor) against working sensors from the frame
    before its onset on (the statistic the odds alarm thresholds)."""
    for e in evidence:
        vals = " ".join(f"{v:.1f}" for v in e["odds"])
        print(
            f"  {label} evidence {e['run']} {e['kind']} {e['sensor']} onset {e['start']} (from {e['first']:+d}): {vals}"
        )
    by_kind: dict = {}
    for e in evidence:
        by_kind.setdefault((e["kind"], e["sensor"]), []).append(e)
    for (kind, sensor), es in sorted(by_kind.items()):
        at = {}
        for k in (0, 4, 9):
            v = [e["odds"][k - e["first"]] for e in es if 0 <= k - e["first"] < len(e["odds"])]
            at[k] = f"{np.median(v):.1f}" if v else "-"
        print(
            f"  {label} evidence {kind} {sensor} ({len(es)} faults): median log odds at onset {at[0]}, +4 {at[4]}, +9 {at[9]}"
        )


def false_per_10(c: dict) -> float:
    return 10.0 * c["clean_alarms"] / max(c["clean_runs"], 1)


def validation_key(c: dict, min_frames, penalty: float, max_false: float, accuracy: float = 0.0) -> tuple:
    """The order of validation points (the largest wins): first those with at most ``max_false``
    false alarms per 10 clean runs; among them the share of faults detected less the false alarms
    per clean run (the others: the fewer false alarms); then fewer wrong alarms, the higher
    situation frame ``accuracy`` of the validation runs (the same for every alarm rule of one
    model set and penalty), the larger ``min_frames`` (a number, or the tuple
    :func:`conservative`), the more negative ``penalty`` (ties: the more conservative alarm)."""
    ok = false_per_10(c) <= max_false
    score = c["detected"] / max(c["faults"], 1) - c["clean_alarms"] / max(c["clean_runs"], 1)
    return (ok, score if ok else -false_per_10(c), -c["wrong"], accuracy, min_frames, -penalty)


def simulate_runs(args: argparse.Namespace, seed: int):
    """The seed's rover corpus, its splits ``train`` (EM), ``val`` and ``test``, with a fault in
    the runs ``--train-fraction``, ``--val-fraction`` and ``--fraction`` say; and that fault
    configuration (the simulator's ``faults``)."""
    from hmm2torch.corpora.core import Corpus
    from hmm2torch.sim import rover

    n_fit = args.n_train
    n_train = n_fit + args.n_val  # the last n_val simulated training runs are the validation runs
    ids = {
        "fit": [f"train_{i:03d}" for i in range(n_fit)],
        "val": [f"train_{i:03d}" for i in range(n_fit, n_train)],
    }
    faulty = ids["fit"][: int(round(args.train_fraction * n_fit))]
    val_fraction = args.fraction if args.val_fraction is None else args.val_fraction
    faulty += ids["val"][: int(round(val_fraction * args.n_val))]
    faulty += [f"test_{i:03d}" for i in range(int(round(args.fraction * args.n_test)))]
    faults = dict(
        enabled=True,
        runs=faulty,
        kinds=list(args.kinds),
        sensors=list(args.sensors),
        wheels=list(args.wheels),
        events_per_run=[1, 1],
        stuck_duration_s=[args.duration, args.duration * 2],
    )
    sim = rover.simulate_corpus(n_train, args.n_test, seed=seed, faults=faults)
    splits = {"train": ids["fit"], "val": ids["val"], "test": list(sim.splits["test"])}
    corpus = Corpus(
        sim.name,
        sim.sensors,
        sim.label_sets,
        sim.runs,
        splits=splits,
        generator=sim.generator,
        seed=sim.seed,
        frame_period=sim.frame_period,
        aux_units=sim.aux_units,
    )
    return corpus, faults


def alarm_rule(point: tuple, frame_period: float, args: argparse.Namespace) -> dict:
    """The arguments of the host's alarm for validation point ``point`` (:func:`alarm_points`)."""
    if point[0] == "consecutive":
        return {
            "rule": "FaultAlarm",
            "min_frames": int(point[1]),
            "frame_period": frame_period,
            "first_frame": args.first_frame,
        }
    return {
        "rule": "OddsAlarm",
        "threshold": float(point[1]),
        "min_frames": int(point[2]),
        "rearm_frames": args.rearm_frames,
        "frame_period": frame_period,
        "first_frame": args.first_frame,
    }


def export_detectors(out: Path, alarm_rec, situation_rec, point: tuple, frame_period: float, args) -> None:
    """``out/alarm``: the alarm network's detector and ``alarm_rule.json`` (the chosen rule's
    arguments: ``FaultAlarm(**rule)`` or ``OddsAlarm(**rule)`` less ``rule``); ``out/situations``:
    the situation network's detector, when there is one. ONNX window 1: the host decides after
    every frame, as the validation runs were decoded."""
    import json

    from hmm2torch.deploy import export
    from hmm2torch.io_utils import atomic_write_text

    export(alarm_rec, str(out / "alarm"), "detector", max_lag=args.max_lag, onnx_window=1)
    atomic_write_text(out / "alarm" / "alarm_rule.json", json.dumps(alarm_rule(point, frame_period, args), indent=1))
    if situation_rec is not None:
        export(situation_rec, str(out / "situations"), "detector", max_lag=args.max_lag, onnx_window=1)
    print(f"exported the detectors into {out}", flush=True)


def run_seed(args: argparse.Namespace, seed: int) -> dict:
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    from hmm2torch.deploy.bridge import from_network
    from hmm2torch.experiments.config import HMMConfig, PlaceEMConfig
    from hmm2torch.experiments.recognize.train import train_track_models
    from hmm2torch.recognition.faults import (
        adapt_fault_models,
        fault_classes,
        fault_factor_models,
        fault_grammar,
        fault_label,
        fault_switches,
        fit_fault_factors,
        fit_fault_transforms,
        side_exits,
        with_fault_places,
        with_onset_components,
    )
    from hmm2torch.recognition.grammar import parse_grammar
    from hmm2torch.recognition.network import compile_network
    from hmm2torch.sim import rover

    conf = Path(__file__).resolve().parents[1] / "conf"
    corpus, faults = simulate_runs(args, seed)
    n_train = args.n_train + args.n_val
    pipe = instantiate(OmegaConf.load(conf / "features" / "rover_all.yaml"), _convert_="all")
    pipe.fit(corpus.split_runs("train"))
    track = "global"
    pairs = with_fault_places(corpus, track, kinds=args.kinds, min_frames=args.min_length)
    places = list(corpus.label_sets[track])
    hmm = HMMConfig(n_states=args.n_states, n_components=args.n_components)
    em = PlaceEMConfig(n_iter=args.n_iter, embedded_iter=0)
    t0 = time.perf_counter()
    if args.models == "pair":
        trainable = [
            lab
            for lab in pairs.label_sets[track]
            if any(
                s.label == lab and s.length >= args.min_length
                for r in pairs.split_runs("train")
                for s in r.tracks[track]
            )
        ]
        models, _ = train_track_models(
            pairs, track, pipe, hmm, em, labels=trainable, min_length=args.min_length, progress_bar=False
        )
        by_floor = {None: models}
        classes = {
            place: [st for st in states if fault_label(place, *st) in models]
            for place, states in fault_classes(pairs, track).items()
        }
        n_factors = sum(len(v) for v in classes.values())
    else:  # situation models on the clean frames only (faulty parts carry pair labels)
        places = [  # a situation no training run crossed has no model (and leaves the grammar)
            lab
            for lab in places
            if any(
                s.label == lab and s.length >= args.min_length
                for r in pairs.split_runs("train")
                for s in r.tracks[track]
            )
        ]
        models, _ = train_track_models(
            pairs, track, pipe, hmm, em, labels=places, min_length=args.min_length, progress_bar=False
        )
        factor_runs = list(corpus.split_runs("train"))
        if args.factor_runs:  # more faulty training runs for the factors (no EM on them)
            extra = rover.simulate_corpus(
                args.factor_runs,
                0,
                seed=seed + 1000,
                faults={
                    **faults,
                    "runs": [f"train_{i:03d}" for i in range(args.factor_runs)],
                    "events_per_run": [2, 2],
                },
            )
            factor_runs += extra.runs

        def fit_factors(floor: float, shift: str) -> dict:
            """The fault factors at variance floor ``floor``, with ``shift``'s maps of the other columns."""
            factors = fit_fault_factors(
                factor_runs,
                pipe,
                kinds=args.kinds,
                var_floor=floor,
                shift_kinds=args.shift_kinds if shift == "on" else (),
            )
            if shift in ("affine", "gain"):  # per-column maps of the other columns, aligned
                factors = fit_fault_transforms(
                    factors,
                    models,
                    factor_runs,
                    pipe,
                    track,
                    args.shift_kinds,
                    tau=args.transform_tau,
                    form=shift,
                    sensors=args.transform_sensors,
                )
                if args.verbose:
                    names = list(pipe.output_names)
                    for (kind, sensor), fac in sorted(factors.items()):
                        if len(fac.scale):
                            print(
                                f"seed {seed} transform {kind} {sensor} (column: a, b, v): "
                                + ", ".join(
                                    f"{names[c]}: {a:.2f}, {b:+.2f}, {v:.2f}"
                                    for c, a, b, v in zip(fac.shift_columns, fac.scale, fac.shift, fac.var_scale)
                                ),
                                flush=True,
                            )
            return factors

        fitted: dict = {}  # (floor, shift) -> the fault factors

        def model_set(places_here: dict, floor: float, shift: str, tau: float, onset_kinds) -> tuple[dict, dict]:
            """The place models and their (situation, fault) pair models for one point: the
            factors (``shift``: their other columns' maps; fitted once per floor and shift),
            ``tau``'s adaptation, onset components."""
            if (floor, shift) not in fitted:
                fitted[(floor, shift)] = fit_factors(floor, shift)
            factors = fitted[(floor, shift)]
            pair_models = fault_factor_models(places_here, factors, anywhere=args.entry == "any")
            if tau > 0 and args.adapt_kinds:  # the other columns adapted to the faulty frames
                used = adapt_fault_models(
                    pair_models, places_here, factors, factor_runs, pipe, track, args.adapt_kinds, tau
                )
                print(
                    f"seed {seed}: adapt_tau {tau:g}: adapted {len(used)} pair models on {sum(used.values())} frames",
                    flush=True,
                )
            members = {**places_here, **pair_models}
            if onset_kinds:  # the pair models of these kinds take their fault's first frame
                members = with_onset_components(members, factors, onset_kinds, args.onset_weight, args.onset_var)
            return members, factors

        by_floor = {}
        situation_sets = {}  # (side, floor, tau) -> the situation network's members (--situation-shift)
        for side in args.side_exit:  # a place may be left from any state: a fault starting inside
            places_here = {k: side_exits(copy.deepcopy(m), side) if side > 0 else m for k, m in models.items()}
            for floor in args.factor_var_floor:  # the same factor set (their means) for every floor
                for shift in args.shift:  # in the order given: ties on validation go to the first
                    for tau in args.adapt_tau:  # 0: the factor models as built
                        by_floor[(side, floor, shift, tau)], factors = model_set(
                            places_here, floor, shift, tau, args.onset_kinds
                        )
                if args.situation_shift is not None:
                    for tau in args.adapt_tau:
                        situation_sets[(side, floor, tau)], _ = model_set(
                            places_here, floor, args.situation_shift, tau, args.situation_onset_kinds
                        )
        models = next(iter(by_floor.values()))
        classes = {place: sorted(factors) for place in places}
        n_factors = len(factors)
    # each model set once per in-place switch probability (0: none; several: chosen on validation)
    switch_sets = {sw: fault_switches(classes, sw) if sw > 0 else None for sw in args.switch}
    by_floor = {(*(k if isinstance(k, tuple) else (k,)), sw): ms for k, ms in by_floor.items() for sw in args.switch}
    train_s = time.perf_counter() - t0
    rec_cfg = OmegaConf.load(conf / "recognition" / "rover.yaml")
    text = str(rec_cfg.grammar[track])
    for lab in corpus.label_sets[track]:
        if lab not in places:
            text = re.sub(rf"\s*\|\s*{lab}\b|\b{lab}\s*\|\s*", "", text)
    grammar = parse_grammar(fault_grammar(text, classes), models=list(models))
    fault_models = [m for m in grammar.models if m not in places]
    sensors = [{"name": s.name, "unit": s.unit} for s in corpus.sensors]
    fp = float(corpus.frame_period)
    window = int(round(args.within_s / fp))

    def recogniser(penalty: float, floor, members: dict | None = None):
        """The online recogniser of one validation point (``members``: another model set for it)."""
        pen = {"default": 0.0, **{m: float(penalty) for m in fault_models}}
        members = by_floor[floor] if members is None else members
        net = compile_network(grammar, members, entry_penalty=pen, switches=switch_sets[floor[-1]])
        return from_network(net, pipe, track, sensors, frame_period=fp)

    grid = alarm_points(args)
    best = None
    val_rows = []
    val_runs = corpus.split_runs("val")
    if args.val_runs:  # a diagnosis on some validation runs (their choice is not a protocol's)
        unknown = sorted(set(args.val_runs) - {r.run_id for r in val_runs})
        if unknown:
            raise ValueError(
                f"--val-runs: {unknown} are not validation runs ({corpus.splits['val'][0]} .. {corpus.splits['val'][-1]})"
            )
        val_runs = [r for r in val_runs if r.run_id in set(args.val_runs)]
    if args.skip_validation:  # one point fixed beforehand: its validation runs are not decoded
        if len(by_floor) * len(args.penalties) * len(grid) != 1:
            raise ValueError(
                "--skip-validation: needs exactly one point (one penalty, alarm rule, floor, side exit, shift, adapt tau, switch)"
            )
        val_runs = []
    for floor in by_floor:
        for penalty in args.penalties:
            rec = recogniser(penalty, floor)
            out = decode_runs(
                rec, val_runs, grid, fp, window, args.max_lag, args.kinds, args.first_frame, args.rearm_frames
            )
            for m in grid:
                c = out["counts"][m]
                val_rows.append(
                    (floor, penalty, m, c["detected"], c["faults"], false_per_10(c), c["wrong"], c["delays"])
                )
                accuracy = float(np.mean(out["acc"]["faulty"] + out["acc"]["clean"] or [0.0]))
                key = validation_key(c, conservative(m), penalty, args.max_false, accuracy)
                if best is None or key > best[0]:
                    best = (key, penalty, m, floor)
            if args.verbose:
                print("\n".join(f"  val {line}" for line in out["lines"]))
                print_evidence(out["evidence"], f"seed {seed} val penalty {penalty}")
                acc = out["acc"]
                print(
                    f"seed {seed} val: side_exit, floor, shift, adapt_tau, switch {floor} penalty {penalty}: frame acc. faulty "
                    f"{100 * np.mean(acc['faulty'] or [np.nan]):.1f} clean {100 * np.mean(acc['clean'] or [np.nan]):.1f}",
                    flush=True,
                )
    _, penalty, point, floor = best
    if args.verbose or args.validation_only:
        for r in val_rows:
            print(
                f"seed {seed} val: side_exit, floor, shift, adapt_tau, switch {r[0]} penalty {r[1]} {alarm_name(r[2])}: {r[3]}/{r[4]} detected, "
                f"{r[5]:.1f} false/10 clean, {r[6]} wrong, delays {r[7]}",
                flush=True,
            )
    print(
        f"seed {seed} chosen on validation: side_exit, floor, shift, adapt_tau, switch {floor} penalty {penalty} alarm {alarm_name(point)}",
        flush=True,
    )
    if args.validation_only:
        return {
            "seed": seed,
            "penalty": penalty,
            "alarm": alarm_name(point),
            "side_exit, var_floor, shift, adapt_tau, switch": floor,
        }
    test_runs = corpus.split_runs("test")
    alarm_rec = recogniser(penalty, floor)
    out = decode_runs(
        alarm_rec, test_runs, [point], fp, window, args.max_lag, args.kinds, args.first_frame, args.rearm_frames
    )
    if args.verbose:
        print("\n".join(out["lines"]))
        print_evidence(out["evidence"], f"seed {seed} test")
    c = out["counts"][point]
    situation_rec = None
    if args.situation_shift is not None:  # the situations from the second network, at the same point
        side, var_floor, _, tau, _ = floor
        situation_rec = recogniser(penalty, floor, situation_sets[(side, var_floor, tau)])
        out = decode_runs(situation_rec, test_runs, [point], fp, window, args.max_lag, args.kinds, args.first_frame)
    if args.export_dir is not None:
        export_detectors(Path(args.export_dir) / f"seed{seed}", alarm_rec, situation_rec, point, fp, args)
    rec = alarm_rec if situation_rec is None else situation_rec  # the network the situations come from
    acc = out["acc"]
    # the faulty test runs once more without their faults (the simulator keeps every clean draw):
    # situation accuracy on the same runs with and without the fault, paired
    twins = {r.run_id: r for r in rover.simulate_corpus(n_train, args.n_test, seed=seed).split_runs("test")}
    faulty_ids = [r.run_id for r in test_runs if any(f["kind"] in args.kinds for f in r.meta.get("faults", []))]
    twin_out = decode_runs(
        rec, [twins[i] for i in faulty_ids], [point], fp, window, args.max_lag, args.kinds, args.first_frame
    )
    twin_acc = twin_out["acc"]["clean"]
    by_id = {r.run_id: r for r in test_runs}
    if args.verbose:  # where the faulty runs lose: frames inside their faults and outside, paired
        for i in faulty_ids:
            right, in_fault, decoded, truth_labels = out["per_run"][i]
            twin_right, _, twin_decoded, _ = twin_out["per_run"][i]
            wrong: dict = {}
            for t in np.flatnonzero(in_fault & ~right):
                key = (truth_labels[t], decoded[t], twin_decoded[t])
                wrong[key] = wrong.get(key, 0) + 1

            print(f"seed {seed} test {i} truth: {label_runs(truth_labels)}", flush=True)
            print(f"seed {seed} test {i} decoded: {label_runs(decoded)}", flush=True)
            print(f"seed {seed} test {i} decoded without the fault: {label_runs(twin_decoded)}", flush=True)
            print(
                f"seed {seed} test {i}: frames wrong in the fault (truth, decoded, decoded without the fault): "
                + ", ".join(f"{k} {v}" for k, v in sorted(wrong.items(), key=lambda kv: -kv[1])),
                flush=True,
            )
            kinds = [(f["kind"], f["sensor"], f["start"], f["end"]) for f in by_id[i].meta["faults"]]
            print(
                f"seed {seed} test {i} {kinds}: frame acc. in the fault {100 * right[in_fault].mean():.1f} "
                f"(without it {100 * twin_right[in_fault].mean():.1f}), outside {100 * right[~in_fault].mean():.1f} "
                f"(without it {100 * twin_right[~in_fault].mean():.1f}), {int(in_fault.sum())} of {in_fault.size} frames in the fault",
                flush=True,
            )
    print(f"seed {seed} test delays (frames, -1: never alarmed in the fault): {c['delays']}", flush=True)
    return {
        "seed": seed,
        "factors": n_factors,
        "penalty": penalty,
        "side_exit, var_floor, shift, adapt_tau, switch": floor,
        "alarm": alarm_name(point),
        "situations": "alarm network"
        if args.situation_shift is None
        else f"shift {args.situation_shift}, onset {' '.join(args.situation_onset_kinds) or '-'}",
        "faults": c["faults"],
        "detected": c["detected"],
        "short": c["short"],
        "short_detected": c["short_detected"],
        "right_kind": c["right_kind"],
        "late": c["late"],
        "wrong_in_faulty": c["wrong"],
        "clean_runs": c["clean_runs"],
        "false_per_10_clean": false_per_10(c),
        "acc_faulty": 100.0 * float(np.mean(acc["faulty"])) if acc["faulty"] else float("nan"),
        "acc_clean": 100.0 * float(np.mean(acc["clean"])) if acc["clean"] else float("nan"),
        "acc_faulty_runs_without_fault": 100.0 * float(np.mean(twin_acc)) if twin_acc else float("nan"),
        "train_s": train_s,
    }


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The script's arguments (``argv``: without the program name; None: ``sys.argv``)."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n-train", type=int, default=40)
    p.add_argument("--n-val", type=int, default=20)
    p.add_argument("--n-test", type=int, default=20)
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--fraction", type=float, default=0.5, help="share of the validation and test runs with a fault")
    p.add_argument(
        "--val-fraction",
        type=float,
        default=None,
        help="share of the validation runs with a fault (default: --fraction)",
    )
    p.add_argument("--train-fraction", type=float, default=1.0, help="share of the training runs with a fault")
    p.add_argument("--kinds", nargs="+", default=["stuck", "dead", "wheel_stuck", "wheel_broken"])
    p.add_argument("--sensors", nargs="+", default=["roll", "pitch", "current_lf", "current_rm"])
    p.add_argument("--wheels", nargs="+", default=["lf", "rm"])
    p.add_argument("--duration", type=float, default=10.0, help="shortest stuck fault, s (longest: twice)")
    p.add_argument("--models", choices=["factor", "pair"], default="factor")
    p.add_argument(
        "--factor-runs", type=int, default=20, help="extra faulty training runs (two faults each) for the factors"
    )
    p.add_argument(
        "--factor-var-floor",
        type=float,
        nargs="+",
        default=[1e-3],
        help="smallest factor variance (features); several: chosen on validation",
    )
    p.add_argument(
        "--side-exit",
        type=float,
        nargs="+",
        default=[0.0],
        help="probability of leaving a situation model from a state without an exit (0: off); several: chosen on validation",
    )
    p.add_argument(
        "--shift-kinds",
        nargs="+",
        default=[],
        help="fault kinds whose factor also shifts every other feature column (e.g. the wheel faults)",
    )
    p.add_argument(
        "--shift",
        nargs="+",
        choices=["off", "on", "affine", "gain"],
        default=["off"],
        help="--shift-kinds factors shift the other columns (on: by the pooled mean difference; affine: a "
        "per-column affine map of every state's mean, fitted on the aligned faulty frames, fit_fault_transforms; "
        "gain: the same with one gain per column, about the zero reading) or not (off); several: chosen on validation",
    )
    p.add_argument(
        "--transform-tau",
        type=float,
        default=10.0,
        help="--shift affine, gain: frames of the prior at the identity map",
    )
    p.add_argument(
        "--transform-sensors",
        nargs="+",
        default=None,
        help="--shift affine, gain: map only the columns of these sensors (default: every column outside the factor's)",
    )
    p.add_argument(
        "--switch",
        type=float,
        nargs="+",
        default=[0.0],
        help="per-frame probability of switching in place from a situation's state to the same state under a "
        "fault and back (fault_switches; 0: off; needs --entry first); several: chosen on validation",
    )
    p.add_argument(
        "--adapt-kinds",
        nargs="+",
        default=[],
        help="fault kinds whose pair models' other columns are MAP-adapted to the faulty training frames "
        "(adapt_fault_models; e.g. the wheel faults)",
    )
    p.add_argument(
        "--adapt-tau",
        type=float,
        nargs="+",
        default=[0.0],
        help="--adapt-kinds: the prior's weight, frames (0: no adaptation); several: chosen on validation",
    )
    p.add_argument(
        "--onset-kinds",
        nargs="+",
        default=[],
        help="fault kinds whose pair models get a broad onset component on the factor's columns "
        "(with_onset_components; e.g. dead: the jump to the dead reading)",
    )
    p.add_argument(
        "--situation-shift",
        choices=["off", "on", "affine", "gain"],
        default=None,
        help="decode the situations with a second network of the same place models and factors, this --shift "
        "and --situation-onset-kinds, at the validation-chosen point (the alarms stay on the chosen network; "
        "default: the situations from that network too)",
    )
    p.add_argument(
        "--situation-onset-kinds",
        nargs="+",
        default=[],
        help="--situation-shift: the fault kinds whose pair models get onset components in the situation network",
    )
    p.add_argument("--onset-weight", type=float, default=0.01, help="--onset-kinds: the onset components' weight")
    p.add_argument("--onset-var", type=float, default=1e4, help="--onset-kinds: their variance (feature units)")
    p.add_argument("--n-states", type=int, default=5)
    p.add_argument("--n-components", type=int, default=1)
    p.add_argument(
        "--entry",
        choices=["first", "any"],
        default="any",
        help="factor pair models entered at their first state or in any state (the place's, when a fault starts inside it)",
    )
    p.add_argument("--first-frame", type=int, default=1, help="alarm: frames before it do not count")
    p.add_argument("--n-iter", type=int, default=8)
    p.add_argument("--min-length", type=int, default=5, help="frames: shorter fault parts keep the place label")
    p.add_argument(
        "--alarm",
        nargs="+",
        choices=["consecutive", "odds"],
        default=["consecutive"],
        help="alarm rule: FaultAlarm (a fault decided for --min-frames frames) or OddsAlarm (log odds over a "
        "--thresholds value for --odds-frames frames); both: chosen on validation",
    )
    p.add_argument("--min-frames", type=int, nargs="+", default=[2, 3, 5, 8], help="FaultAlarm min_frames candidates")
    p.add_argument(
        "--thresholds", type=float, nargs="+", default=[0.0, 2.0, 5.0], help="OddsAlarm log-odds threshold candidates"
    )
    p.add_argument("--odds-frames", type=int, nargs="+", default=[1, 2, 3], help="OddsAlarm min_frames candidates")
    p.add_argument(
        "--rearm-frames", type=int, default=10, help="OddsAlarm: frames the working sensors lead before a re-alarm"
    )
    p.add_argument("--penalties", type=float, nargs="+", default=[0.0, -5.0, -10.0, -20.0, -40.0])
    p.add_argument("--max-false", type=float, default=1.0, help="false alarms per 10 clean validation runs")
    p.add_argument("--max-lag", type=int, default=100, help="online decoding: frames before a forced decision")
    p.add_argument("--within-s", type=float, default=2.0, help="an alarm counts when raised this soon after onset")
    p.add_argument(
        "--skip-validation",
        action="store_true",
        help="one point given (chosen beforehand): decode only the test runs (the validation runs are still simulated)",
    )
    p.add_argument("--validation-only", action="store_true", help="stop after the validation choice (no test run)")
    p.add_argument(
        "--val-runs",
        nargs="+",
        default=[],
        help="decode only these validation runs (a diagnosis, with --validation-only)",
    )
    p.add_argument(
        "--export-dir",
        default=None,
        help="write each seed's detectors into DIR/seed<S>: alarm/ (the chosen network, its alarm rule in "
        "alarm_rule.json) and, with --situation-shift, situations/ (hmm2torch.deploy.export, ONNX window 1)",
    )
    p.add_argument("--verbose", action="store_true", help="print the validation grid and each test run's alarms")
    args = p.parse_args(argv)
    if any(sw > 0 for sw in args.switch) and args.entry == "any":
        p.error(
            "--switch: in-place switches need --entry first (pair models entered in any state already take every state as an entry)"
        )
    if args.situation_shift is not None and args.models != "factor":
        p.error("--situation-shift: needs --models factor (the second network is built from the factors)")
    if args.situation_onset_kinds and args.situation_shift is None:
        p.error("--situation-onset-kinds: needs --situation-shift (the situation network it builds)")
    if any(not 0.0 <= sw < 1.0 for sw in args.switch):
        p.error(f"--switch: expected probabilities in [0, 1), got {args.switch}")
    return args


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    rows = [run_seed(args, s) for s in args.seeds]
    keys = list(rows[0])
    print("| " + " | ".join(keys) + " |")
    print("|" + "---|" * len(keys))
    for r in rows:
        print("| " + " | ".join(f"{v:.3g}" if isinstance(v, float) else str(v) for v in r.values()) + " |")
    if len(rows) > 1:
        for k in ("detected", "false_per_10_clean", "acc_faulty", "acc_clean", "acc_faulty_runs_without_fault"):
            v = np.array([r[k] for r in rows], dtype=float)
            print(f"{k}: {v.mean():.2f} +- {v.std(ddof=1):.2f}")
        rate = np.array([r["detected"] / max(r["faults"], 1) for r in rows])
        print(f"detected share: {100 * rate.mean():.1f} +- {100 * rate.std(ddof=1):.1f} %")
        gap = np.array([r["acc_faulty_runs_without_fault"] - r["acc_faulty"] for r in rows])
        print(f"faulty runs, accuracy without the fault less with it: {gap.mean():.2f} +- {gap.std(ddof=1):.2f} points")
        long = np.array([(r["detected"] - r["short_detected"]) / max(r["faults"] - r["short"], 1) for r in rows])
        print(
            f"detected share, faults with >= --within-s of run left: {100 * long.mean():.1f} +- {100 * long.std(ddof=1):.1f} %"
        )
        for k in ("detected", "faults", "short", "short_detected", "clean_runs"):
            print(f"pooled {k}: {sum(r[k] for r in rows)}")
        pooled_false = (
            10.0
            * sum(r["false_per_10_clean"] * r["clean_runs"] / 10.0 for r in rows)
            / sum(r["clean_runs"] for r in rows)
        )
        print(f"pooled false alarms per 10 clean runs: {pooled_false:.2f}")


if __name__ == "__main__":
    main()
