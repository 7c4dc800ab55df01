#!/usr/bin/env python
"""Peak memory of the recognition job's place-model EM, two ways, each in a fresh process on
the same corpus and features (the data stage of ``experiment=indoor`` by default):

* ``padded``: every label's training segments in one padded float32 tensor, then its float64
  copy, held for the whole fit (the job's earlier data path, kept here as the reference);
* ``batches``: the segments as views of the job's run features, padded 256 at a time and cast
  per batch (``train_track_models`` as the job runs it).

Per path it prints the resident memory before the place-model EM, the peak during it (Linux
``VmHWM``, reset before the EM) and the peak above the start, the bytes the padded path's tensors
hold, the seconds, and the largest parameter difference between the two paths.

    python scripts/bench_segment_memory.py                         # experiment=indoor
    python scripts/bench_segment_memory.py experiment=rover_8
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import subprocess
import sys
import tempfile
import time

ROOT = os.path.abspath(os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, ROOT)

PATHS = ("padded", "batches")


def _status_kib(field: str) -> int:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"/proc/self/status has no {field}")


def padded_track_models(corpus, track, pipeline, hmm, em, min_length, val_split):
    """The place models of ``track`` by EM on one padded float64 tensor per label (and one per
    label of the validation segments); returns (label -> model, bytes held by the tensors)."""
    from hmm2torch.corpora import SegmentDataset, pad_collate
    from hmm2torch.experiments.recognize.data import model_policy
    from hmm2torch.experiments.recognize.train import place_emission
    from hmm2torch.experiments.warmup import prepare_kernels
    from hmm2torch.training.build import build_model
    from hmm2torch.training.lightning import fit_em

    labels = [
        lab
        for lab in corpus.label_sets[track]
        if any(s.label == lab for r in corpus.split_runs("train") for s in r.tracks.get(track, []))
    ]
    xs, lens, models, val, held = [], [], [], [], 0
    for i, lab in enumerate(labels):
        ds = SegmentDataset(corpus, lab, track, "train", pipeline, min_length=min_length)
        batch = pad_collate([ds[k] for k in range(len(ds))])
        xs.append(batch.x.double())
        lens.append(batch.lengths)
        held += xs[-1].numel() * 8
        if val_split:
            vs = SegmentDataset(corpus, lab, track, val_split, pipeline, min_length=min_length)
            vb = pad_collate([vs[k] for k in range(len(vs))]) if len(vs) else None
            val.append((vb.x.double(), vb.lengths) if vb is not None else None)
            held += val[-1][0].numel() * 8 if vb is not None else 0
        emission = place_emission(hmm, batch.x.shape[-1], seed=i)
        models.append(build_model(emission, hmm.n_states, topology=hmm.topology, skip=hmm.skip, end="exit"))
    largest = max([int(ln.sum()) for ln in lens] + [int(v[1].sum()) for v in val if v is not None])
    prepare_kernels(models, names=labels, em=em.options(), missing=model_policy(em.missing), largest_frames=largest)
    fit_em(
        models,
        xs,
        lens,
        names=labels,
        max_epochs=em.n_iter,
        em=em.options(),
        val=val if val_split else None,
        scope=track,
        progress_bar=False,
    )
    return dict(zip(labels, models)), held


def worker(path: str, overrides: list[str], out: str, batch_size: int) -> None:
    import torch
    from hydra import compose, initialize_config_dir
    from omegaconf import open_dict

    from hmm2torch.experiments import CONFIG_DIR
    from hmm2torch.experiments.config import to_recognize_config
    from hmm2torch.experiments.recognize.cache import Cache
    from hmm2torch.experiments.recognize.data import model_policy, prepare_data
    from hmm2torch.experiments.recognize.train import job_run_features, train_track_models
    from hmm2torch.experiments.train import register_configs
    from hmm2torch.experiments.warmup import prepare_kernels
    from hmm2torch.training.lightning import quiet_lightning

    register_configs()  # the typed config groups (schemas) that recognize.yaml composes
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        cfg = compose("recognize", overrides=overrides)
    with open_dict(cfg):
        cfg.output_dir = tempfile.mkdtemp()
    cfg = to_recognize_config(cfg)
    data = prepare_data(cfg, Cache(None))
    val_split = "validation" if data.val_runs else None
    # the kernels first (compiled or read from numba's cache), so that the peak is the EM's
    from hmm2torch.experiments.recognize.train import place_emission
    from hmm2torch.training.build import build_model

    dim = data.features[data.tracks[0]].frames[data.train_runs[0].run_id].shape[1]
    probe = [build_model(place_emission(cfg.hmm, dim, 0), cfg.hmm.n_states, topology=cfg.hmm.topology, end="exit")]
    prepare_kernels(probe, em=cfg.em.options(), missing=model_policy(cfg.em.missing), largest_frames=None)
    gc.collect()
    start = _status_kib("VmRSS")
    with open("/proc/self/clear_refs", "w") as fh:  # reset the peak (VmHWM) to the current RSS
        fh.write("5")
    t0 = time.perf_counter()
    params, held = {}, 0
    with quiet_lightning():
        for track in data.tracks:
            feats = data.features[track]
            corpus = feats.corpus or data.corpus
            if path == "padded":
                models, h = padded_track_models(
                    corpus, track, feats.pipeline, cfg.hmm, cfg.em, cfg.min_segment_length, val_split
                )
                held += h
            else:
                models, _ = train_track_models(
                    corpus,
                    track,
                    feats.pipeline,
                    cfg.hmm,
                    cfg.em,
                    min_length=cfg.min_segment_length,
                    val_split=val_split,
                    progress_bar=False,
                    run_features=job_run_features(feats),
                    batch_size=batch_size,
                )
            params[track] = {k: {n: v.detach().clone() for n, v in m.state_dict().items()} for k, m in models.items()}
    seconds = time.perf_counter() - t0
    peak = _status_kib("VmHWM")
    n_frames = sum(
        int(feats.frames[r.run_id].shape[0])
        for t in data.tracks
        for feats in [data.features[t]]
        for r in data.train_runs
    )
    torch.save(params, out + ".pt")
    with open(out, "w") as fh:
        json.dump(
            {"start_kib": start, "peak_kib": peak, "held_bytes": held, "seconds": seconds, "train_frames": n_frames}, fh
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("overrides", nargs="*", help="recognize job overrides (default: experiment=indoor)")
    ap.add_argument("--batch-size", type=int, default=None, help="segments per batch (default: the job's)")
    ap.add_argument("--worker", choices=PATHS, help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args()
    overrides = args.overrides or ["experiment=indoor"]
    if args.worker:
        from hmm2torch.experiments.recognize.train import SEGMENT_BATCH_SIZE

        worker(args.worker, overrides, args.out, args.batch_size or SEGMENT_BATCH_SIZE)
        return
    import torch

    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for path in PATHS:
            out = os.path.join(tmp, path + ".json")
            r = subprocess.run(
                [sys.executable, os.path.abspath(__file__), *overrides, "--worker", path, "--out", out]
                + (["--batch-size", str(args.batch_size)] if args.batch_size else []),
                env={**os.environ, "PYTHONPATH": ROOT},
                capture_output=True,
                text=True,
            )
            if r.returncode != 0:
                sys.exit(f"{path}: exit {r.returncode}\n{r.stderr[-3000:]}")
            with open(out) as fh:
                results[path] = json.load(fh)
            results[path]["params"] = torch.load(out + ".pt", weights_only=False)
    diff = 0.0
    for track, models in results["padded"]["params"].items():
        for label, sd in models.items():
            for name, a in sd.items():
                b = results["batches"]["params"][track][label][name]
                if a.is_floating_point():
                    fin = torch.isfinite(a)
                    if not torch.equal(fin, torch.isfinite(b)):
                        diff = float("inf")
                    elif bool(fin.any()):
                        scale = a[fin].abs().clamp_min(1.0)
                        diff = max(diff, float(((a[fin] - b[fin]).abs() / scale).max()))
    load = os.getloadavg()
    print(
        f"overrides: {' '.join(overrides)}; batch size {args.batch_size or 'default'}; load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}"
    )
    print(f"training frames (summed over tracks): {results['padded']['train_frames']}")
    print("| path | RSS before EM MiB | peak during EM MiB | peak above start MiB | padded tensors MiB | seconds |")
    print("|---|---:|---:|---:|---:|---:|")
    for path in PATHS:
        r = results[path]
        print(
            f"| {path} | {r['start_kib'] / 1024:.1f} | {r['peak_kib'] / 1024:.1f} | "
            f"{(r['peak_kib'] - r['start_kib']) / 1024:.1f} | {r['held_bytes'] / 2**20:.1f} | {r['seconds']:.1f} |"
        )
    print(f"largest parameter difference (relative, finite entries): {diff:.2e}")


if __name__ == "__main__":
    main()
