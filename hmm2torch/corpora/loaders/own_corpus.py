"""Train/test corpora of one's own files, the part ``table_corpus`` and ``rosbag_corpus`` share:
CSV rows, path expansion (globs), segment files, the split in time or by file."""

from __future__ import annotations

import csv
import glob
import os
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from hmm2torch.corpora.core import Corpus, Run, Segment, segments_from_frame_labels
from hmm2torch.corpora.io import CorpusFormatError, open_csv, utf8_errors
from hmm2torch.io_utils import finite_real, short_repr


def _read_mixed_csv(path: Path) -> tuple[list[str], list[list[str]]]:
    with open_csv(path) as fh, utf8_errors(path):
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None:
            raise CorpusFormatError(f"{path}:1: empty file (no header line)")
        rows = []
        for line_no, row in enumerate(reader, start=2):
            if not row:
                continue
            if len(row) != len(header):
                raise CorpusFormatError(
                    f"{path}:{line_no}: expected {len(header)} fields, got {len(row)} (truncated or malformed row)"
                )
            rows.append(row)
    return [h.strip() for h in header], rows


SPLIT_NAMES = ("train", "validation", "test")


def expand_paths(
    paths: str | os.PathLike | Sequence[str | os.PathLike] | None,
    key: str,
    base_dir: str | os.PathLike | None = None,
) -> list[Path]:
    """Files named by one path, glob (``runs/*.csv``, ``**`` allowed) or a list of them, in order
    (each glob sorted). ``~`` and ``$VAR`` are expanded; relative paths are taken from
    ``base_dir`` (default the current directory). A plain path must exist and a glob must match:
    else a ``ValueError`` naming ``key``."""
    items = [paths] if isinstance(paths, (str, os.PathLike)) else list(paths or [])
    if not items:
        raise ValueError(f"{key}: no file given")
    base = Path(base_dir) if base_dir is not None else Path.cwd()
    out: list[Path] = []
    for item in items:
        raw = os.path.expandvars(os.path.expanduser(str(item)))
        p = Path(raw) if Path(raw).is_absolute() else base / raw
        if any(ch in raw for ch in "*?["):
            matches = sorted(Path(m) for m in glob.glob(str(p), recursive=True))
            if not matches:
                raise ValueError(f"{key}: {str(item)!r} matches no file ({p})")
            out.extend(matches)
        elif not p.exists():
            raise ValueError(f"{key}: {p} does not exist (from {str(item)!r}; relative paths are taken from {base})")
        else:
            out.append(p.resolve())
    return out


def _check_fractions(train_fraction: Any, validation_fraction: Any) -> tuple[float, float]:
    for key, v in (("train_fraction", train_fraction), ("validation_fraction", validation_fraction)):
        if not finite_real(v):
            raise ValueError(f"{key}: must be a number (finite), got {short_repr(v)}")
    tf, vf = float(train_fraction), float(validation_fraction)
    if not 0.0 < tf < 1.0:
        raise ValueError(f"train_fraction: must be in (0, 1), got {tf}")
    if not 0.0 <= vf < 1.0 or tf + vf >= 1.0:
        raise ValueError(
            f"validation_fraction: must be >= 0 with train_fraction + validation_fraction < 1 "
            f"(the rest is the test part), got {vf} (train_fraction {tf})"
        )
    return tf, vf


def cut_run_in_time(
    run: Run, fractions: Sequence[float], names: Sequence[str], track: str | None = None, snap: bool = True
) -> list[Run]:
    """Cut one run in time into ``len(fractions) + 1`` consecutive runs ``<run_id>_<name>``: cut k at
    ``round(fractions[k] * T)`` frames (cumulative fractions, increasing), each snapped to the
    nearest segment start of ``track`` (ties: the earlier one; default the run's first track) when
    ``snap``. Segments are clipped to their part; meta gets ``parent`` and ``frames [a, b]``.
    A part left empty is a ``ValueError`` naming the split."""
    T = run.n_frames
    cuts = [int(round(float(f) * T)) for f in fractions]
    segs = run.tracks.get(track) if track else next(iter(run.tracks.values()), None)
    if snap and segs:
        bounds = sorted({s.start for s in segs} - {0})
        if bounds:
            cuts = [min(bounds, key=lambda b, c=c: (abs(b - c), b)) for c in cuts]
    edges = [0, *cuts, T]
    for (a, b), name in zip(zip(edges[:-1], edges[1:]), names):
        if not a < b:
            raise ValueError(
                f"split {name!r}: empty part of run {run.run_id!r} ({T} frames, cut at frames "
                f"{cuts}{' after snapping to label boundaries' if snap else ''}); change the fractions "
                "(train_fraction, validation_fraction)"
            )
    parts = []
    for (a, b), name in zip(zip(edges[:-1], edges[1:]), names):
        tracks = {
            t: [Segment(max(s.start, a) - a, min(s.end, b) - a, s.label) for s in ss if min(s.end, b) > max(s.start, a)]
            for t, ss in run.tracks.items()
        }
        parts.append(
            Run(
                f"{run.run_id}_{name}",
                run.frames[a:b],
                run.time[a:b],
                list(run.sensors),
                tracks=tracks,
                aux={k: v[a:b] for k, v in run.aux.items()},
                aux_units=dict(run.aux_units),
                meta={**run.meta, "parent": run.run_id, "frames": [a, b]},
            )
        )
    return parts


def _read_segment_file(path: Path) -> list[tuple[int, str | None, float, float, str]]:
    """Rows ``(line, file, start, end, label)`` of a segment CSV with columns start, end, label
    and optionally file."""
    header, rows = _read_mixed_csv(path)
    missing = [c for c in ("start", "end", "label") if c not in header]
    if missing:
        raise CorpusFormatError(
            f"{path}:1: segment file needs columns start, end, label (missing {missing}; header has {header})"
        )
    idx = {h: i for i, h in enumerate(header)}
    out = []
    for line, row in enumerate(rows, start=2):
        try:
            a, b = float(row[idx["start"]]), float(row[idx["end"]])
        except ValueError:
            raise CorpusFormatError(
                f"{path}:{line}: start / end must be numbers, got {row[idx['start']]!r}, {row[idx['end']]!r}"
            ) from None
        if not a < b:
            raise CorpusFormatError(f"{path}:{line}: end {b} must be after start {a}")
        out.append((line, row[idx["file"]].strip() if "file" in idx else None, a, b, row[idx["label"]].strip()))
    return out


def _label_from_segments(
    runs: list[Run], sources: list[Path], seg_path: Path, track: str, units: str, fill_label: str | None
) -> None:
    """Set track ``track`` of every run from the segment file (in place): a frame takes the label of
    the segment with ``start <= x < end``, x its time (``units="time"``, the run's time axis) or
    its index (``units="frame"``); frames in no segment take ``fill_label`` (else a ValueError)."""
    if units not in ("time", "frame"):
        raise ValueError(f"segment_units: must be 'time' or 'frame', got {units!r}")
    rows = _read_segment_file(seg_path)
    has_file = any(f is not None for _, f, *_ in rows)
    if not has_file and len(runs) > 1:
        raise ValueError(
            f"segments: {seg_path} has no 'file' column, needed with {len(runs)} data files "
            f"(it names each row's data file)"
        )
    known = {n for s in sources for n in (s.name, s.stem)}
    for line, f, *_ in rows:
        if f is not None and f not in known:
            raise CorpusFormatError(
                f"{seg_path}:{line}: file {f!r} is not one of the data files {sorted(s.name for s in sources)}"
            )
    for run, src in zip(runs, sources):
        x = run.time if units == "time" else np.arange(run.n_frames, dtype=np.float64)
        frame_labels = np.full(run.n_frames, None, dtype=object)
        for line, f, a, b, label in rows:
            if f is not None and f not in (src.name, src.stem):
                continue
            mask = (x >= a) & (x < b)
            if any(v is not None for v in frame_labels[mask]):
                raise CorpusFormatError(f"{seg_path}:{line}: segment [{a}, {b}) overlaps an earlier one of {src.name}")
            frame_labels[mask] = label
        empty = np.flatnonzero(frame_labels == None)  # noqa: E711 - elementwise on an object array
        if len(empty):
            if fill_label is None:
                raise ValueError(
                    f"segments: {len(empty)} frames of {src} are in no segment of {seg_path} (first: "
                    f"frame {int(empty[0])}, {units} {x[empty[0]]:g}); set fill_label to label them"
                )
            frame_labels[empty] = str(fill_label)
        run.tracks = {**run.tracks, track: segments_from_frame_labels(list(frame_labels))}


def _own_corpus(
    load_one,
    path,
    files,
    *,
    track: str,
    labels: Sequence[str] | None,
    segments,
    segment_units: str,
    fill_label: str | None,
    train_fraction: float,
    validation_fraction: float,
    snap: bool,
    name: str | None,
    generator: dict[str, Any],
    base_dir: str | os.PathLike | None = None,
) -> Corpus:
    """The part ``table_corpus`` and ``rosbag_corpus`` share: files -> runs (``load_one(path) -> (Run,
    frame period or None)`` with run id = the file's stem), labels from the loader or a segment file, the label check, the
    split (in time for ``path``, by file for ``files``); relative paths from ``base_dir`` (default
    the current directory)."""
    if (path is None) == (files is None):
        raise ValueError(
            "path / files: give exactly one (path: split each file in time; files: {train: [...], "
            "test: [...]} split by file)"
        )
    if path is not None:
        tf, vf = _check_fractions(train_fraction, validation_fraction)
        by_split = {"all": expand_paths(path, "path", base_dir)}
    else:
        if not isinstance(files, Mapping):
            raise ValueError(f"files: must map split names to files, got {type(files).__name__}")
        unknown = sorted(set(files) - set(SPLIT_NAMES))
        if unknown:
            raise ValueError(f"files: unknown splits {unknown} (use {', '.join(SPLIT_NAMES)})")
        for need in ("train", "test"):
            if need not in files:
                raise ValueError(f"files: needs a {need!r} split")
        by_split = {s: expand_paths(files[s], f"files.{s}", base_dir) for s in SPLIT_NAMES if s in files}
    labels = [str(lab) for lab in labels] if labels is not None else None  # Parquet / YAML labels may be numbers
    sources = [p for ps in by_split.values() for p in ps]
    stems: dict[str, Path] = {}
    for p in sources:
        if p.stem in stems:
            raise ValueError(
                f"{'path' if path is not None else 'files'}: {stems[p.stem]} and {p} give the same run "
                f"id {p.stem!r} (file names without suffix must differ)"
            )
        stems[p.stem] = p
    loaded = [load_one(p) for p in sources]
    runs = [r for r, _ in loaded]
    periods = {fp for _, fp in loaded}
    if segments is not None:
        seg_path = expand_paths(segments, "segments", base_dir)
        if len(seg_path) != 1:
            raise ValueError(f"segments: one file, got {len(seg_path)}")
        _label_from_segments(runs, sources, seg_path[0], track, segment_units, fill_label)
    found: list[str] = []
    for run, src in zip(runs, sources):
        if track not in run.tracks:
            raise ValueError(f"{src}: no labels for track {track!r} (set label_column or segments)")
        for seg in run.tracks[track]:
            if labels is not None and seg.label not in labels:
                raise ValueError(
                    f"labels: {src} has label {seg.label!r} (frames {seg.start}-{seg.end - 1}), "
                    f"not one of {list(labels)}"
                )
            if seg.label not in found:
                found.append(seg.label)
    label_set = list(labels) if labels is not None else sorted(found)
    if path is not None:
        names = ["train", "validation", "test"] if vf > 0 else ["train", "test"]
        fractions = [tf, tf + vf] if vf > 0 else [tf]
        parts = [cut_run_in_time(r, fractions, names, track, snap) for r in runs]
        out_runs = [p for ps in parts for p in ps]
        splits = {n: [ps[k].run_id for ps in parts] for k, n in enumerate(names)}
        generator = {
            **generator,
            "split": "in time",
            "train_fraction": tf,
            "validation_fraction": vf,
            "snap": bool(snap),
            "cut_frames": {r.run_id: [p.meta["frames"][1] for p in ps[:-1]] for r, ps in zip(runs, parts)},
        }
    else:
        out_runs = runs
        splits, k = {}, 0
        for s, ps in by_split.items():
            splits[s] = [r.run_id for r in runs[k : k + len(ps)]]
            k += len(ps)
        generator = {**generator, "split": "by file", "files": {s: [str(p) for p in ps] for s, ps in by_split.items()}}
    first = runs[0]
    return Corpus(
        name=name or (sources[0].stem if len(sources) == 1 else sources[0].parent.name or "own"),
        sensors=list(first.sensors),
        label_sets={track: label_set},
        runs=out_runs,
        splits=splits,
        generator={**generator, "sources": [str(p) for p in sources]},
        frame_period=periods.pop() if len(periods) == 1 else None,
    )
