#!/usr/bin/env python
"""Online detector experiment and benchmark (issue 6).

For the indoor (track ``left``, the paper's 3 left sonars) and rover (track ``global``, derivatives of
roll, pitch and 6 currents) corpora: train a stand-in recogniser (``hmm2torch.deploy.train_recogniser``;
or load ``--checkpoint``), save the checkpoint, export the artefacts, then on the test runs compare
online detection (TorchScript artefact, frame by frame) with offline decoding of the same runs
(latency in frames and metres, recognition / insertion rates against the ground truth), and time the
per-frame cost of the online detector: eager vs TorchScript vs onnxruntime in one run.

    python scripts/bench_detector.py                       # both corpora, writes outputs/deploy/
    python scripts/bench_detector.py --corpora indoor --max-lag 100 --bench-frames 1000
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from hmm2torch.deploy import Detector, Recogniser, export, load_detector, train_recogniser  # noqa: E402
from hmm2torch.features import FeaturePipeline, Normalize, SelectSensors, SideSelect, Derivative  # noqa: E402

SETUPS = {
    "indoor": dict(track="left", background="corridor", spacing=0.1,
                   pipeline=lambda: FeaturePipeline([SideSelect("left", 1), Normalize()])),
    "rover": dict(track="global", background="level_ground", spacing=None,
                  pipeline=lambda: FeaturePipeline([SelectSensors(
                      ["roll", "pitch", "current_lf", "current_lm", "current_lr", "current_rf", "current_rm",
                       "current_rr"]), Derivative(), Normalize()])),
}


def load_corpus(name: str, corpus_dir: str | None):
    if corpus_dir:
        from hmm2torch.corpora import read_corpus
        return read_corpus(corpus_dir)
    if name == "indoor":
        from hmm2torch.sim.indoor import simulate_corpus
    else:
        from hmm2torch.sim.rover import simulate_corpus
    return simulate_corpus()


def match(ref, hyp, background):
    """Recognised reference features (same label, overlapping, each detection used once) and insertions."""
    ref = [r for r in ref if r[0] != background]
    hyp = [h for h in hyp if h[0] != background]
    used = [False] * len(hyp)
    found = 0
    for lab, s, e in ref:
        for k, (hl, hs, he) in enumerate(hyp):
            if not used[k] and hl == lab and hs < e and he > s:
                used[k] = True
                found += 1
                break
    return found, len(ref), sum(not u for u in used)


def experiment(name: str, rec: Recogniser, corpus, art_dir: str, max_lag: int) -> dict:
    setup = SETUPS[name]
    bg = setup["background"]
    det = load_detector(os.path.join(art_dir, "detector.pt"), max_lag=max_lag)
    lat_f, lat_m = [], []
    tot = {"online": [0, 0, 0], "offline": [0, 0, 0]}
    same_runs = frames = same_frames = forced = 0
    runs = corpus.split_runs("test")
    for run in runs:
        x = torch.as_tensor(run.frames, dtype=torch.float32)
        off = [tuple(s) for s in rec.segments(x)]
        det.reset()
        ev = []
        for t in range(x.shape[0]):
            ev += det.push(x[t])
        ev += det.flush()
        forced += det.decoder.forced_commits()
        on = [(e.label, e.start, e.end) for e in ev]
        same_runs += on == off
        lab_on = np.empty(x.shape[0], dtype=object)
        lab_off = np.empty(x.shape[0], dtype=object)
        for l, s, e in on:
            lab_on[s:e] = l
        for l, s, e in off:
            lab_off[s:e] = l
        same_frames += int((lab_on == lab_off).sum())
        frames += x.shape[0]
        ref = [(s.label, s.start, s.end) for s in run.tracks[setup["track"]]]
        for key, hyp in (("online", on), ("offline", off)):
            f, n, ins = match(ref, hyp, bg)
            tot[key][0] += f
            tot[key][1] += n
            tot[key][2] += ins
        dist = run.aux.get("distance")
        for e in ev:
            if e.label == bg or e.end == x.shape[0]:
                continue
            lat_f.append(e.latency)
            if dist is not None:
                lat_m.append(float(dist[e.emitted_at] - dist[e.end - 1]))
    q = lambda v, p: float(np.percentile(v, p)) if v else float("nan")  # noqa: E731
    return {"corpus": name, "track": setup["track"], "runs": len(runs), "frames": frames,
            "features": len(lat_f), "same_runs": same_runs, "frame_agreement": same_frames / frames,
            "forced": forced, "lat_frames": (q(lat_f, 50), q(lat_f, 95), max(lat_f) if lat_f else 0),
            "lat_m": (q(lat_m, 50), q(lat_m, 95), max(lat_m) if lat_m else 0),
            "rates": {k: (v[0] / max(1, v[1]), v[2] / max(1, v[1])) for k, v in tot.items()},
            "max_lag": max_lag}


def time_per_frame(det, x: torch.Tensor, repeats: int) -> float:
    vals = []
    for _ in range(repeats):
        det.reset()
        t0 = time.perf_counter()
        for t in range(x.shape[0]):
            det.push(x[t])
        det.flush()
        vals.append((time.perf_counter() - t0) / x.shape[0])
    return statistics.median(vals)


def bench(rec: Recogniser, corpus, art_dir: str, n_frames: int, repeats: int, max_lag: int) -> dict:
    run = max(corpus.split_runs("test"), key=lambda r: r.n_frames)
    x = torch.as_tensor(run.frames[:n_frames], dtype=torch.float32)
    out = {"frames": int(x.shape[0]), "run": run.run_id,
           "network": {"states": rec.network.n_states, "pairs": rec.network.structure.n_pairs,
                       "triples": rec.network.structure.n_triples}}
    out["eager"] = time_per_frame(Detector(rec.decoder(max_lag=max_lag)), x, repeats)
    out["torchscript"] = time_per_frame(load_detector(os.path.join(art_dir, "detector.pt")), x, repeats)
    try:
        xs = x.numpy()
        for w in (1, 10):
            d = os.path.join(art_dir, f"onnx_w{w}")
            p = export(rec, d, "detector", max_lag=max_lag, onnx_window=w)
            det = load_detector(p["metadata"], runtime="onnx")
            vals = []
            for _ in range(repeats):
                det.reset()
                t0 = time.perf_counter()
                for t in range(xs.shape[0]):
                    det.push(xs[t])
                det.flush()
                vals.append((time.perf_counter() - t0) / xs.shape[0])
            out[f"onnxruntime_w{w}"] = statistics.median(vals)
    except ValueError as e:  # onnxruntime missing
        print("onnxruntime skipped:", e)
    # offline decode per frame, for reference
    mod = load_detector(os.path.join(art_dir, "detector.pt")).decoder
    vals = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        mod(x)
        vals.append((time.perf_counter() - t0) / x.shape[0])
    out["torchscript_offline"] = statistics.median(vals)
    t0 = time.perf_counter()
    for _ in range(repeats):
        rec.decode(x)
    out["eager_offline_numba"] = (time.perf_counter() - t0) / repeats / x.shape[0]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--corpora", nargs="+", default=["indoor", "rover"], choices=sorted(SETUPS))
    ap.add_argument("--corpus-dir", default=None, help="read the corpus from disk (one corpus only)")
    ap.add_argument("--checkpoint", default=None, help="use this recogniser checkpoint (one corpus only)")
    ap.add_argument("--out", default="outputs/deploy")
    ap.add_argument("--max-lag", type=int, default=100, help="exported max_lag (and the benchmark's)")
    ap.add_argument("--lags", type=int, nargs="+", default=[10, 25, 100], help="max_lag values evaluated")
    ap.add_argument("--n-states", type=int, default=4)
    ap.add_argument("--bench-frames", type=int, default=600)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    results = {}
    for name in args.corpora:
        t0 = time.perf_counter()
        corpus = load_corpus(name, args.corpus_dir)
        out_dir = os.path.join(args.out, name)
        if args.checkpoint:
            rec = Recogniser.load(args.checkpoint)
        else:
            s = SETUPS[name]
            rec = train_recogniser(corpus, s["track"], s["pipeline"](), n_states=args.n_states,
                                   frame_spacing=s["spacing"])
            rec.save(os.path.join(out_dir, "recogniser.pt"))
        export(rec, out_dir, "detector", max_lag=args.max_lag, onnx_window=10,
               source=os.path.join(out_dir, "recogniser.pt"))
        t1 = time.perf_counter()
        res = {"lags": [experiment(name, rec, corpus, out_dir, lag) for lag in args.lags]}
        res["bench"] = bench(rec, corpus, out_dir, args.bench_frames, args.repeats, args.max_lag)
        res["seconds"] = {"prepare": t1 - t0, "evaluate": time.perf_counter() - t1}
        results[name] = res
        print(json.dumps(res, indent=1))
    lines = ["| corpus (track) | max_lag | test runs | features | latency frames median / p95 / max | latency m median / p95 / max | online = offline (runs) | frame agreement | forced | recognition online / offline | insertions online / offline |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in (x for v in results.values() for x in v["lags"]):
        lf, lm, rt = r["lat_frames"], r["lat_m"], r["rates"]
        lines.append(f"| {r['corpus']} ({r['track']}) | {r['max_lag']} | {r['runs']} | {r['features']} | {lf[0]:.0f} / {lf[1]:.0f} / {lf[2]:.0f} | "
                     f"{lm[0]:.2f} / {lm[1]:.2f} / {lm[2]:.2f} | {r['same_runs']}/{r['runs']} | {r['frame_agreement']:.4f} | {r['forced']} | "
                     f"{rt['online'][0]:.3f} / {rt['offline'][0]:.3f} | {rt['online'][1]:.3f} / {rt['offline'][1]:.3f} |")
    lines += ["", "| corpus | network (states / pairs / triples) | eager | TorchScript | onnxruntime W=1 | onnxruntime W=10 | TorchScript offline | eager offline (numba) |",
              "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for name, r in results.items():
        b = r["bench"]
        us = lambda k: f"{1e6 * b[k]:.0f} us" if k in b else "-"  # noqa: E731
        n = b["network"]
        lines.append(f"| {name} | {n['states']} / {n['pairs']} / {n['triples']} | {us('eager')} | {us('torchscript')} | "
                     f"{us('onnxruntime_w1')} | {us('onnxruntime_w10')} | {us('torchscript_offline')} | {us('eager_offline_numba')} |")
    table = "\n".join(lines)
    print(table)
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "bench.md"), "w") as f:
        f.write(table + "\n")
    with open(os.path.join(args.out, "bench.json"), "w") as f:
        json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
