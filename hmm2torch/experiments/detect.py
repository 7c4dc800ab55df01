"""``run(cfg)``: replay a recorded run (or CSV frames from stdin) through an exported artefact and
print the features as they are detected (config root ``detect``; the ``hmm2-detect`` command,
``scripts/detect.py``). The ONNX runtime runs without importing torch.

    python scripts/detect.py artefact=outputs/deploy/indoor/detector_left.pt corpus_dir=outputs/deploy/corpora/indoor run=test_000
    python scripts/detect.py artefact=outputs/deploy/indoor/detector_left.json runtime=onnx csv=/tmp/run.csv
    python -c "..." | python scripts/detect.py artefact=outputs/deploy/indoor/detector_left.pt   # CSV on stdin
"""

from __future__ import annotations

import csv
import math
import os
import sys
import time

import numpy as np
from hydra.utils import to_absolute_path
from omegaconf import DictConfig

from ..deploy.host import check_missing, load_detector, read_metadata

MISSING_MARKERS = frozenset({"", "?", "nan", "na", "n/a", "null"})  # as the corpus readers take them
FLOAT32_MAX = float(np.finfo(np.float32).max)


def _frames_from_corpus(path: str, run_id: str, names: list[str], missing: str = "error"):
    from ..corpora import read_corpus

    corpus = read_corpus(path, missing=missing)
    run = corpus.run(run_id)
    if run.sensor_names != names:
        raise ValueError(f"run: sensors {run.sensor_names} differ from the artefact's {names}")
    return run.frames.astype(np.float32), run.time, run.aux.get("distance")


def _rows_from_csv(stream, names: list[str], source: str = "csv", missing: str = "error"):
    """Yield (time or None, frame (D,)) per CSV row; columns picked by the artefact's sensor names.

    Every failure is a ``ValueError`` naming ``source`` (the file, or ``<stdin>``), the line and
    the column: a field over ``csv.field_size_limit()``, a short row, text that is not a number,
    inf, and a missing reading (empty, ``?``, NaN) unless ``missing="marginalise"`` (then NaN in
    the frame; a missing time stamp is refused under both)."""
    check_missing(missing)
    reader = csv.reader(stream)
    try:
        header = next(reader, None)
        if header is None:
            return
        header = [h.strip() for h in header]
        absent = [n for n in names if n not in header]
        if absent:
            raise ValueError(f"{source}:1: no columns {absent} (header {header})")
        idx = [header.index(n) for n in names]
        ti = header.index("time") if "time" in header else None
        for row in reader:
            if not row:
                continue
            line = reader.line_num
            if len(row) != len(header):
                raise ValueError(f"{source}:{line}: expected {len(header)} fields, got {len(row)}")
            frame = np.array(
                [_reading(row[i], source, line, names[k], missing) for k, i in enumerate(idx)], dtype=np.float64
            )
            t = _reading(row[ti], source, line, "time", "error") if ti is not None else None
            yield t, frame
    except csv.Error as e:
        raise ValueError(f"{source}:{max(1, reader.line_num)}: malformed CSV ({e})") from None
    except UnicodeDecodeError as e:
        raise ValueError(f"{source}:{max(1, reader.line_num)}: not UTF-8 text ({e.reason})") from None


def _reading(text: str, source: str, line: int, column: str, missing: str) -> float:
    """One CSV cell as a finite float (NaN for a missing reading under ``"marginalise"``)."""
    try:
        v = float(text)
    except ValueError:
        if text.strip().lower() not in MISSING_MARKERS:
            shown = repr(text) if len(text) <= 40 else repr(text[:30]) + f"... ({len(text)} characters)"
            raise ValueError(f"{source}:{line}: column {column!r}: {shown} is not a number") from None
        v = math.nan
    if math.isnan(v):
        if missing == "marginalise":
            return v
        raise ValueError(
            f"{source}:{line}: column {column!r}: a missing reading ({text.strip() or 'empty'}; "
            + ("a time stamp cannot be missing)" if column == "time" else "missing=marginalise passes it on)")
        )
    if not math.isfinite(v) or abs(v) > FLOAT32_MAX:
        raise ValueError(f"{source}:{line}: column {column!r}: {text.strip()!r} is not a finite float32 number")
    return v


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
    missing = check_missing(cfg.get("missing", "error"))
    det = load_detector(
        path,
        runtime=cfg.runtime,
        sensors=names,
        max_lag=cfg.max_lag,
        threads=cfg.get("threads") or None,
        missing=missing,
    )
    period = meta.get("frame_period_s") or 0.0
    bg = cfg.background
    if cfg.corpus_dir:
        if not cfg.run:
            raise SystemExit("run: give the run id to replay with corpus_dir=...")
        frames, times, dist = _frames_from_corpus(to_absolute_path(cfg.corpus_dir), cfg.run, names, missing)
        rows = ((float(times[t]), frames[t]) for t in range(frames.shape[0]))
    else:
        dist = None
        if cfg.csv in (None, "-"):
            stream, source = sys.stdin, "<stdin>"
        else:
            source = to_absolute_path(cfg.csv)
            try:
                stream = open(source, newline="", encoding="utf-8")
            except OSError as e:
                raise ValueError(f"csv: cannot open {source} ({e.strerror})") from None
        rows = _rows_from_csv(stream, names, source, missing)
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
    if missing == "marginalise":
        print(f"# missing readings (marginalised): {det.n_missing}", flush=True)
