#!/usr/bin/env python
"""Long-run stability of the online detector: push 1,000,000 frames one at a time through the
TorchScript artefact of a small trained recogniser and report peak RSS at 10^4, 10^5, 10^6
frames (memory must stay flat), the largest undecided window the decoder held, and the per-frame
latency of ``push`` (wall-clock p50 / p99 / p99.9 per decade, and the same in this thread's CPU
time, which leaves out the time the process waited for a core).

The recogniser is trained here (:func:`train_recogniser`: one left-right HMM2 per label of the
indoor simulator's ``left`` track, a ``(a | b | ...)+`` grammar with edges estimated from the
training label sequences, compiled by ``hmm2torch.recognition.compile_network``) on a few simulated passes, then
exported with ``hmm2torch.deploy.export`` as ``scripts/export.py`` does. The input replays the
raw frames of the simulated test passes in a loop (``--input replay``) or draws Gaussian noise
(``--input noise``: paths merge late, many fixed-lag decisions). One torch thread.

    python scripts/bench_detector_stability.py                       # 1e6 frames, replay
    python scripts/bench_detector_stability.py --frames 100000 --input noise --json out.json
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from hmm2torch.corpora import SegmentDataset, pad_collate  # noqa: E402
from hmm2torch.deploy import Recogniser, export, from_network, load_detector  # noqa: E402
from hmm2torch.recognition import compile_network  # noqa: E402
from hmm2torch.recognition.grammar import estimate_edges, parse_grammar  # noqa: E402
from hmm2torch.training.build import build_emission, build_model  # noqa: E402
from hmm2torch.features import FeaturePipeline, Normalize, SideSelect  # noqa: E402
from hmm2torch.sim.indoor import simulate_corpus  # noqa: E402


def peak_rss_mib() -> float:
    """Peak resident set size of this process so far (Linux: ru_maxrss in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def current_rss_mib() -> float:
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def train_recogniser(
    corpus, track: str, pipeline: FeaturePipeline, n_states: int = 3, n_iter: int = 4, seed: int = 0
) -> Recogniser:
    """One left-right ``end="exit"`` HMM2 per label of ``track`` (Baum-Welch on the training
    segments), compiled into one network by a ``(a | b | ...)+`` grammar whose edges are
    estimated from the training label sequences."""
    runs = corpus.split_runs("train")
    pipeline.fit(runs)
    labels = [
        lab for lab in corpus.label_sets[track] if any(s.label == lab for r in runs for s in r.tracks.get(track, []))
    ]
    models = {}
    for c, lab in enumerate(labels):
        ds = SegmentDataset(corpus, lab, track, "train", pipeline, min_length=n_states)
        batch = pad_collate([ds[i] for i in range(len(ds))])
        em = build_emission(n_states, batch.x.shape[-1], 1, "diag", "float64", seed + c)
        model = build_model(em, n_states, "left_right", end="exit")
        model.fit(batch.x.double(), batch.lengths, n_iter=n_iter, variance_floor=0.01, seed=seed + c)
        models[lab] = model
    grammar = parse_grammar("(" + " | ".join(labels) + ")+", models=labels)
    grammar = estimate_edges(grammar, [[s.label for s in r.tracks[track] if s.label in models] for r in runs])
    return from_network(
        compile_network(grammar, models),
        pipeline,
        track,
        corpus.sensors,
        corpus.frame_period,
        meta={
            "corpus": corpus.name,
            "trainer": "scripts/bench_detector_stability.py",
            "n_states": n_states,
            "n_iter": n_iter,
        },
    )


def build(n_train: int, seed: int):
    corpus = simulate_corpus(n_train=n_train, n_test=2, seed=seed)
    pipe = FeaturePipeline([SideSelect(side="left", neighbours=1), Normalize()])
    rec = train_recogniser(corpus, "left", pipe, n_states=3, n_iter=4, seed=seed)
    return corpus, rec


def frames_source(kind: str, corpus, n_inputs: int, seed: int) -> torch.Tensor:
    if kind == "replay":
        x = np.concatenate([r.frames for r in corpus.split_runs("test")], 0)
    else:
        g = np.random.default_rng(seed)
        x = g.normal(60.0, 30.0, size=(20000, n_inputs))
    return torch.as_tensor(x, dtype=torch.float32).contiguous()


def run(det, src: torch.Tensor, n_frames: int, marks: list[int], sample_every: int = 1000) -> dict:
    """Push ``n_frames`` frames (cycling over ``src``); latency of every push, RSS at the marks."""
    lat = np.empty(n_frames, dtype=np.float64)  # wall-clock ns per push
    cpu = np.empty(n_frames, dtype=np.float64)  # this thread's CPU ns per push (no waiting)
    lat.fill(0.0)  # pages touched before the first RSS reading
    cpu.fill(0.0)
    rows = [src[i] for i in range(src.shape[0])]  # views, made once
    n_src = len(rows)
    report, events, max_window, t_mark = [], 0, 0, 0
    marks = sorted(m for m in marks if m <= n_frames)
    det.reset()
    for t in range(200):  # warm-up: TorchScript optimises its graph
        det.push(rows[t % n_src])
    det.flush()
    det.reset()
    rss0_peak, rss0 = peak_rss_mib(), current_rss_mib()
    perf, thread = time.perf_counter_ns, time.thread_time_ns
    k = 0
    start = time.perf_counter()
    for t in range(n_frames):
        c0 = thread()
        t0 = perf()
        ev = det.push(rows[t % n_src])
        lat[t] = perf() - t0
        cpu[t] = thread() - c0
        events += len(ev)
        if t % sample_every == 0:
            max_window = max(max_window, int(det.traceback.anc.shape[1]))
        if k < len(marks) and t + 1 == marks[k]:
            # only readings here: percentiles copy their input, so they are computed after the run
            # (a copy made here would show in the next mark's peak RSS)
            report.append(
                {
                    "frames": t + 1,
                    "peak_rss_mib": round(peak_rss_mib(), 1),
                    "rss_mib": round(current_rss_mib(), 1),
                    "events": events,
                    "forced_commits": int(det.n_forced),
                    "max_undecided_frames": max_window,
                    "undecided_now": int(det.traceback.anc.shape[1]),
                    "elapsed_s": round(time.perf_counter() - start, 1),
                }
            )
            print(json.dumps(report[-1]), flush=True)
            k += 1
    tail = det.flush()
    for r in report:  # latency over the frames since the previous mark
        seg = slice(t_mark, r["frames"])
        r["latency_us"] = {**_percentiles(lat[seg]), "max": round(float(lat[seg].max()) / 1e3, 1)}
        r["cpu_us"] = _percentiles(cpu[seg])
        t_mark = r["frames"]
        print(json.dumps({"frames": r["frames"], "latency_us": r["latency_us"], "cpu_us": r["cpu_us"]}), flush=True)
    return {
        "baseline": {"peak_rss_mib": round(rss0_peak, 1), "rss_mib": round(rss0, 1)},
        "marks": report,
        "latency_us_all": _percentiles(lat),
        "cpu_us_all": _percentiles(cpu),
        "stalls_over_1ms_per_s": round(float((lat > 1e6).sum() / (lat.sum() / 1e9)), 1),
        "events": events + len(tail),
        "reference_busy_loop_us": reference_loop(float(np.percentile(lat, 50)), min(n_frames, 100_000)),
    }


def _percentiles(ns: np.ndarray) -> dict:
    return {
        "p50": round(float(np.percentile(ns, 50)) / 1e3, 1),
        "p99": round(float(np.percentile(ns, 99)) / 1e3, 1),
        "p999": round(float(np.percentile(ns, 99.9)) / 1e3, 1),
    }


def reference_loop(target_ns: float, n: int) -> dict:
    """Same-run control for the latency tail: a pure-Python busy loop calibrated to the detector's
    median push time, timed ``n`` times like the pushes. On a loaded machine this process is
    preempted once per scheduler time slice wherever it is; the stalls over 1 ms per second of
    execution then match the detector's (and the detector's CPU-time percentiles, which exclude
    the waiting, stay close to its median)."""
    perf = time.perf_counter_ns
    reps = 1000
    t0 = perf()
    s = 0
    for i in range(reps):
        s += i
    per = max((perf() - t0) / reps, 1e-3)
    reps = max(1, int(target_ns / per))
    out = np.empty(n)
    for t in range(n):
        t0 = perf()
        s = 0
        for i in range(reps):
            s += i
        out[t] = perf() - t0
    return {
        "iterations": n,
        **_percentiles(out),
        "stalls_over_1ms_per_s": round(float((out > 1e6).sum() / (out.sum() / 1e9)), 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=1_000_000)
    ap.add_argument("--marks", default="10000,100000,1000000")
    ap.add_argument("--max-lag", type=int, default=100)
    ap.add_argument("--input", choices=("replay", "noise"), default="replay")
    ap.add_argument("--n-train", type=int, default=6)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out-dir", default=None, help="where to write the artefact (default: a temporary directory)")
    ap.add_argument("--json", default=None, help="write the results here")
    args = ap.parse_args()
    t0 = time.perf_counter()
    corpus, rec = build(args.n_train, args.seed)
    torch.set_num_threads(1)  # after training: the numba kernels may reset the thread count
    out_dir = args.out_dir or tempfile.mkdtemp(prefix="detector-stability-")
    paths = export(rec, out_dir, "detector", max_lag=args.max_lag, onnx_window=None)
    det = load_detector(paths["torchscript"])
    src = frames_source(args.input, corpus, rec.n_inputs, args.seed)
    info = {
        "frames": args.frames,
        "input": args.input,
        "max_lag": args.max_lag,
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "network": {
            "states": rec.network.n_states,
            "pairs": rec.network.structure.n_pairs,
            "triples": rec.network.structure.n_triples,
            "augmented_pairs": int(det.decoder.n_pairs),
        },
        "labels": rec.label_names,
        "source_frames": int(src.shape[0]),
        "artefact": paths["torchscript"],
        "prepare_s": round(time.perf_counter() - t0, 1),
        "load_avg_before": os.getloadavg(),
    }
    print(json.dumps(info), flush=True)
    res = run(det, src, args.frames, [int(m) for m in args.marks.split(",")])
    res = {**info, **res, "load_avg_after": os.getloadavg()}
    print(
        json.dumps(
            {
                k: res[k]
                for k in (
                    "baseline",
                    "latency_us_all",
                    "cpu_us_all",
                    "stalls_over_1ms_per_s",
                    "reference_busy_loop_us",
                    "events",
                )
            }
        ),
        flush=True,
    )
    m = res["marks"]
    if len(m) >= 2:
        growth = m[-1]["peak_rss_mib"] - m[0]["peak_rss_mib"]
        print(
            f"peak RSS growth from {m[0]['frames']} to {m[-1]['frames']} frames: {growth:+.1f} MiB; largest "
            f"undecided window {max(r['max_undecided_frames'] for r in m)} frames (max_lag {args.max_lag})"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
