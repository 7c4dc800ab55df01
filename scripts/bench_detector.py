#!/usr/bin/env python
"""Online detector experiment and benchmark on the recognisers of ``scripts/recognize.py``.

For each checkpoint (default: indoor and rover_8, ``outputs/deploy/recognize/<exp>/checkpoint.pt``,
written by ``python scripts/recognize.py experiment=<exp> hydra.run.dir=outputs/deploy/recognize/<exp>``):
rebuild the experiment's test corpus from the checkpoint's config, export every track, then on the test
runs compare online detection (TorchScript artefact, frame by frame) with offline decoding of the same
runs by the recognition package (``hmm2torch.recognition.recognize``): latency in frames and metres
after a feature's end, and recognition / insertion rates from ``hmm2torch.recognition.scoring`` with
the experiment's own scoring setup (indoor: door_door pairing of the two sides, tolerance, minimum
insertion width), so they mean what the recognition tables mean. Then time the per-frame cost of the online
detector: eager vs TorchScript vs onnxruntime in one run.

    python scripts/bench_detector.py
    python scripts/bench_detector.py --checkpoint indoor=outputs/recognize/indoor/<run>/checkpoint.pt --lags 100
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

from hmm2torch.deploy import Detector, export, load_detector  # noqa: E402
from hmm2torch.deploy.bridge import recognition_tracks  # noqa: E402
from hmm2torch.recognition import compile_network, recognize  # noqa: E402
from hmm2torch.recognition.checkpoint import load_recognition_checkpoint  # noqa: E402
from hmm2torch.recognition.scoring import Event  # noqa: E402

DEFAULT = {
    "indoor": "outputs/deploy/recognize/indoor/checkpoint.pt",
    "rover_8": "outputs/deploy/recognize/rover_8/checkpoint.pt",
}


def load(ckpt: str, corpus_dir: str | None):
    from omegaconf import OmegaConf
    from hmm2torch.experiments.recognize import load_corpus

    ck = load_recognition_checkpoint(ckpt)  # weights_only=True, models and grammars rebuilt
    cfg = OmegaConf.create(ck["config"])
    if corpus_dir:
        from hmm2torch.corpora import read_corpus

        corpus = read_corpus(corpus_dir)
    else:
        corpus = load_corpus(cfg)
    recs = recognition_tracks(ck, ckpt, corpus=corpus)
    r = cfg.recognition
    nets = {
        t: compile_network(
            ck["grammars"][t],
            ck["models"][t],
            entry_penalty=recs[t].meta["entry_penalty"],
            grammar_scale=recs[t].meta["grammar_scale"],
        )
        for t in recs
    }
    return ck, cfg, corpus, recs, nets, list(r.background)


def score_table(cfg, corpus, test_runs, feats_by_track, hyps, tracks, background):
    """The experiment's scorer (hmm2torch.experiments.recognize.score_runs: same labels, tolerance,
    insertion width, paired places) -> rates in % of the seen features."""
    from hmm2torch.experiments.config import to_recognize_config
    from hmm2torch.experiments.recognize import TrackFeatures, score_runs

    features = {
        t: TrackFeatures(
            feats_by_track[t][0],
            {r: x for r, (x, _) in feats_by_track[t][1].items()},
            {r: prepared for r, (_, prepared) in feats_by_track[t][1].items()},
            None,
        )
        for t in tracks
    }
    t = score_runs(to_recognize_config(cfg).recognition, features, test_runs, hyps)
    return t.rates(), dict(t.totals)


def experiment(name, cfg, corpus, recs, nets, background, art_dir, lags) -> dict:
    runs = corpus.split_runs("test")
    tracks = list(recs)
    feats = {t: (recs[t].pipeline, {r.run_id: recs[t].pipeline.transform_run(r) for r in runs}) for t in tracks}
    offline = {
        t: [
            [Event(s.label, s.start, s.end) for s in recognize(nets[t], feats[t][1][r.run_id][0].double()).segments[0]]
            for r in runs
        ]
        for t in tracks
    }
    off_rates, off_tot = score_table(cfg, corpus, runs, feats, offline, tracks, background)
    # the exported module's offline decode equals the recognition package's
    exact = 0
    for t in tracks:
        mod = load_detector(os.path.join(art_dir, f"detector_{t}.pt")).decoder
        for k, r in enumerate(runs):
            segs = mod(torch.as_tensor(r.frames, dtype=torch.float32))[3].tolist()
            exact += [(recs[t].label_names[l], s, e) for l, s, e in segs] == [tuple(e) for e in offline[t][k]]
    out = []
    for lag in lags:
        lat_f, lat_m = [], []
        online = {t: [] for t in tracks}
        same_runs = frames = same_frames = forced = 0
        for t in tracks:
            det = load_detector(os.path.join(art_dir, f"detector_{t}.pt"), max_lag=lag)
            for k, run in enumerate(runs):
                x = torch.as_tensor(run.frames, dtype=torch.float32)
                det.reset()
                ev = []
                for i in range(x.shape[0]):
                    ev += det.push(x[i])
                ev += det.flush()
                forced += det.n_forced
                on = [Event(e.label, e.start, e.end) for e in ev]
                online[t].append(on)
                off = offline[t][k]
                same_runs += on == off
                lab_on = np.empty(x.shape[0], dtype=object)
                lab_off = np.empty(x.shape[0], dtype=object)
                for e in on:
                    lab_on[e.start : e.end] = e.label
                for e in off:
                    lab_off[e.start : e.end] = e.label
                same_frames += int((lab_on == lab_off).sum())
                frames += x.shape[0]
                dist = run.aux.get("distance")
                for e in ev:
                    if e.label in background or e.end == x.shape[0]:
                        continue
                    lat_f.append(e.latency)
                    if dist is not None:
                        lat_m.append(float(dist[e.emitted_at] - dist[e.end - 1]))
        on_rates, on_tot = score_table(cfg, corpus, runs, feats, online, tracks, background)
        q = lambda v, p: float(np.percentile(v, p)) if v else float("nan")  # noqa: E731
        out.append(
            {
                "corpus": name,
                "tracks": tracks,
                "runs": len(runs),
                "decodes": len(runs) * len(tracks),
                "frames": frames,
                "features": len(lat_f),
                "same_runs": same_runs,
                "frame_agreement": same_frames / frames,
                "forced": forced,
                "max_lag": lag,
                "exported_offline_equal": exact,
                "lat_frames": (q(lat_f, 50), q(lat_f, 95), max(lat_f) if lat_f else 0),
                "lat_m": (q(lat_m, 50), q(lat_m, 95), max(lat_m) if lat_m else 0),
                "rates": {"online": on_rates, "offline": off_rates},
                "totals": {"online": on_tot, "offline": off_tot},
            }
        )
    return out


def time_per_frame(det, x, repeats: int, warmup: int = 50) -> float:
    """Median over ``repeats`` replays of the mean time per ``push`` (one frame each, flush
    included), after an untimed warm-up replay of ``warmup`` frames (TorchScript's profiling
    executor optimises the graph during its first calls)."""
    det.reset()
    for t in range(min(warmup, x.shape[0])):
        det.push(x[t])
    det.flush()
    vals = []
    for _ in range(repeats):
        det.reset()
        t0 = time.perf_counter()
        for t in range(x.shape[0]):
            det.push(x[t])
        det.flush()
        vals.append((time.perf_counter() - t0) / x.shape[0])
    return statistics.median(vals)


def bench(
    rec, net, corpus, art_dir: str, track: str, n_frames: int, repeats: int, max_lag: int, threads: int = 1
) -> dict:
    torch.set_num_threads(threads)  # again: the first numba Viterbi call resets it to the core count
    run = max(corpus.split_runs("test"), key=lambda r: r.n_frames)
    x = torch.as_tensor(run.frames[:n_frames], dtype=torch.float32)
    out = {
        "frames": int(x.shape[0]),
        "run": run.run_id,
        "track": track,
        "network": {
            "states": rec.network.n_states,
            "pairs": rec.network.structure.n_pairs,
            "triples": rec.network.structure.n_triples,
        },
        "load_avg_before": os.getloadavg(),
        "torch_threads": torch.get_num_threads(),
    }
    out["eager"] = time_per_frame(Detector(rec.decoder(max_lag=max_lag)), x, repeats)
    out["torchscript"] = time_per_frame(load_detector(os.path.join(art_dir, f"detector_{track}.pt")), x, repeats)
    try:
        xs = x.numpy()
        for w in (1, 10):
            d = os.path.join(art_dir, f"onnx_w{w}")
            p = export(rec, d, "detector", max_lag=max_lag, onnx_window=w)
            torch.set_num_threads(threads)
            det = load_detector(p["metadata"], runtime="onnx", threads=threads)
            out[f"onnxruntime_w{w}"] = time_per_frame(det, xs, repeats)
    except ValueError as e:  # onnxruntime missing
        print("onnxruntime skipped:", e)
    # offline decoding per frame, for reference
    mod = load_detector(os.path.join(art_dir, f"detector_{track}.pt")).decoder
    mod(x[:50])
    recognize(net, rec.pipeline(x[:50]).double())
    vals = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        mod(x)
        vals.append((time.perf_counter() - t0) / x.shape[0])
    out["torchscript_offline"] = statistics.median(vals)
    vals = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        feats = rec.pipeline(x).double()
        recognize(net, feats)
        vals.append((time.perf_counter() - t0) / x.shape[0])
    out["recognition_offline"] = statistics.median(vals)
    out["load_avg_after"] = os.getloadavg()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--checkpoint",
        nargs="+",
        default=[f"{k}={v}" for k, v in DEFAULT.items()],
        help="NAME=PATH of scripts/recognize.py checkpoints",
    )
    ap.add_argument(
        "--corpus-dir",
        nargs="*",
        default=[],
        help="NAME=DIR: read that corpus from disk instead of rebuilding it from the checkpoint's config",
    )
    ap.add_argument("--out", default="outputs/deploy")
    ap.add_argument("--max-lag", type=int, default=100, help="exported max_lag (and the benchmark's)")
    ap.add_argument("--lags", type=int, nargs="+", default=[10, 25, 100], help="max_lag values evaluated")
    ap.add_argument("--bench-frames", type=int, default=600)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (per-frame ops are tiny)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    dirs = dict(a.split("=", 1) for a in args.corpus_dir)
    results = {}
    for item in args.checkpoint:
        name, ckpt = item.split("=", 1)
        t0 = time.perf_counter()
        ck, cfg, corpus, recs, nets, background = load(ckpt, dirs.get(name))
        out_dir = os.path.join(args.out, name)
        for t, rec in recs.items():
            export(rec, out_dir, f"detector_{t}", max_lag=args.max_lag, onnx_window=10, source=ckpt)
        t1 = time.perf_counter()
        res = {"checkpoint": ckpt, "lags": experiment(name, cfg, corpus, recs, nets, background, out_dir, args.lags)}
        first = list(recs)[0]
        res["bench"] = bench(
            recs[first],
            nets[first],
            corpus,
            out_dir,
            first,
            args.bench_frames,
            args.repeats,
            args.max_lag,
            args.threads,
        )
        res["seconds"] = {"prepare": t1 - t0, "evaluate": time.perf_counter() - t1}
        results[name] = res
        print(json.dumps(res, indent=1), flush=True)
    lines = [
        "| corpus (tracks) | max_lag | test runs | features | latency frames median / p95 / max | latency m median / p95 / max | online = offline (decodes) | frame agreement | forced | recognised % online / offline | inserted % online / offline |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in (x for v in results.values() for x in v["lags"]):
        lf, lm, on, off = r["lat_frames"], r["lat_m"], r["rates"]["online"], r["rates"]["offline"]
        lines.append(
            f"| {r['corpus']} ({', '.join(r['tracks'])}) | {r['max_lag']} | {r['runs']} | {r['features']} | "
            f"{lf[0]:.0f} / {lf[1]:.0f} / {lf[2]:.0f} | {lm[0]:.2f} / {lm[1]:.2f} / {lm[2]:.2f} | "
            f"{r['same_runs']}/{r['decodes']} | {r['frame_agreement']:.4f} | {r['forced']} | "
            f"{on['recognized']:.1f} / {off['recognized']:.1f} | {on['inserted']:.1f} / {off['inserted']:.1f} |"
        )
    lines += [
        "",
        "| corpus (track) | network (states / pairs / triples) | eager | TorchScript | onnxruntime W=1 | onnxruntime W=10 | TorchScript offline | recognition offline (numba) | load avg before / after |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |",
    ]
    for name, r in results.items():
        b = r["bench"]
        us = lambda k: f"{1e6 * b[k]:.0f} us" if k in b else "-"  # noqa: E731
        n = b["network"]
        lines.append(
            f"| {name} ({b['track']}) | {n['states']} / {n['pairs']} / {n['triples']} | {us('eager')} | "
            f"{us('torchscript')} | {us('onnxruntime_w1')} | {us('onnxruntime_w10')} | "
            f"{us('torchscript_offline')} | {us('recognition_offline')} | "
            f"{b['load_avg_before'][0]:.1f} / {b['load_avg_after'][0]:.1f} |"
        )
    table = "\n".join(lines)
    print(table)
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "bench.md"), "w") as f:
        f.write(table + "\n")
    with open(os.path.join(args.out, "bench.json"), "w") as f:
        json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
