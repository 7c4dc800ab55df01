"""``run(cfg)``: replay a recorded run (or CSV frames from stdin) through an exported artefact and
print the features as they are detected (config root ``detect``; the ``hmm2-detect`` command,
``scripts/detect.py``). The ONNX runtime runs without importing torch.

    python scripts/detect.py artefact=outputs/deploy/indoor/detector_left.pt corpus_dir=outputs/deploy/corpora/indoor run=test_000
    python scripts/detect.py artefact=outputs/deploy/indoor/detector_left.json runtime=onnx csv=/tmp/run.csv
    python -c "..." | python scripts/detect.py artefact=outputs/deploy/indoor/detector_left.pt   # CSV on stdin
"""

from __future__ import annotations

import csv
import os
import sys
import time

import numpy as np
from hydra.utils import to_absolute_path
from omegaconf import DictConfig

from ..deploy.host import load_detector, read_metadata


def _frames_from_corpus(path: str, run_id: str, names: list[str]):
    from ..corpora import read_corpus

    corpus = read_corpus(path)
    run = corpus.run(run_id)
    if run.sensor_names != names:
        raise ValueError(f"run: sensors {run.sensor_names} differ from the artefact's {names}")
    return run.frames.astype(np.float32), run.time, run.aux.get("distance")


def _rows_from_csv(stream, names: list[str]):
    """Yield (time or None, frame (D,)) per CSV row; columns picked by the artefact's sensor names."""
    reader = csv.reader(stream)
    header = next(reader, None)
    if header is None:
        return
    header = [h.strip() for h in header]
    missing = [n for n in names if n not in header]
    if missing:
        raise ValueError(f"csv: no columns {missing} (header {header})")
    idx = [header.index(n) for n in names]
    ti = header.index("time") if "time" in header else None
    for line, row in enumerate(reader, start=2):
        if not row:
            continue
        try:
            frame = np.array([float(row[i]) for i in idx], dtype=np.float32)
            t = float(row[ti]) if ti is not None else None
        except (ValueError, IndexError) as e:
            raise ValueError(f"csv: line {line}: {e}") from e
        yield t, frame


def run(cfg: DictConfig) -> None:
    """Load ``cfg.artefact`` with ``cfg.runtime``, stream the frames through it, print each feature."""
    if cfg.get("threads") and cfg.runtime == "torchscript":
        import torch

        torch.set_num_threads(int(cfg.threads))  # the command's own process: per-frame ops are tiny
    path = to_absolute_path(cfg.artefact)
    meta = read_metadata(
        path if path.endswith(".json") or cfg.runtime == "torchscript" else os.path.splitext(path)[0] + ".json"
    )
    names = list(meta["sensor_names"])
    det = load_detector(
        path, runtime=cfg.runtime, sensors=names, max_lag=cfg.max_lag, threads=cfg.get("threads") or None
    )
    period = meta.get("frame_period_s") or 0.0
    bg = cfg.background
    if cfg.corpus_dir:
        if not cfg.run:
            raise SystemExit("run: give the run id to replay with corpus_dir=...")
        frames, times, dist = _frames_from_corpus(to_absolute_path(cfg.corpus_dir), cfg.run, names)
        rows = ((float(times[t]), frames[t]) for t in range(frames.shape[0]))
    else:
        dist = None
        stream = sys.stdin if cfg.csv in (None, "-") else open(to_absolute_path(cfg.csv), newline="")
        rows = _rows_from_csv(stream, names)
    print(
        f"# {path} ({cfg.runtime}): labels {meta['label_names']}, sensors {len(names)}, "
        f"{meta.get('frame_rate_hz') or '?'} Hz",
        flush=True,
    )

    def show(ev, now_time):
        for e in ev:
            if not cfg.show_background and e.label == bg:
                continue
            extra = ""
            if dist is not None:
                extra = f", {float(dist[e.emitted_at] - dist[e.end - 1]):.2f} m"
            ts = f"t={now_time:8.2f}s " if now_time is not None else ""
            print(
                f"{ts}frame {e.emitted_at:6d}: {e.label:<20s} frames [{e.start}, {e.end})  "
                f"latency {e.latency} frames{extra}",
                flush=True,
            )

    if cfg.runtime == "torchscript":
        # TorchScript optimises its graphs during the first calls (~1 s): warm up on dummy frames
        for _ in range(3):
            det.push(np.zeros(len(names), dtype=np.float32))
        det.flush()
        det.reset()
    n = 0
    t_start = time.perf_counter()
    now = None
    for now, frame in rows:
        show(det.push(frame), now)
        n += 1
        if cfg.realtime and period:
            time.sleep(period)
    show(det.flush(), now)
    el = time.perf_counter() - t_start
    print(f"# {n} frames in {el:.2f} s ({1e6 * el / max(1, n):.0f} us per frame)", flush=True)
