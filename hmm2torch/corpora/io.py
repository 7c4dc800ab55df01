"""On-disk corpus format, atomic writing, HTK ``.lab`` export.

Layout of one corpus directory::

    manifest.json     sensors, aux columns, label sets, splits, generator settings, seed, runs
    runs/<id>.csv     (or .parquet) columns: time, <sensors...>, <aux...>
    segments.csv      run_id,track,start,end,label,start_time,end_time (frames half-open)

Writing goes to a temporary directory next to the destination which is then renamed into place
(``os.replace``), so a crash never leaves a half-written corpus under the destination name.
Reading errors raise :class:`CorpusFormatError` naming the file and (for CSV) the line.
"""
from __future__ import annotations

import csv
import json
import os
import shutil
import tempfile
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from hmm2torch.corpora.core import FORMAT_VERSION, Corpus, CorpusError, Run, Segment, SensorSpec

MANIFEST = "manifest.json"
SEGMENTS = "segments.csv"
SEGMENT_COLUMNS = ["run_id", "track", "start", "end", "label", "start_time", "end_time"]
FORMATS = ("csv", "parquet")


class CorpusFormatError(CorpusError):
    """A corpus file is malformed; the message names the file (and line)."""


# ----------------------------------------------------------------------------- CSV tables
def write_csv_table(path: Path, header: list[str], columns: np.ndarray) -> None:
    """Write a (T, C) float table with a header; floats round-trip exactly (%.17g)."""
    with open(path, "w", newline="") as fh:
        fh.write(",".join(header) + "\n")
        if columns.size:
            np.savetxt(fh, columns, delimiter=",", fmt="%.17g")


def read_csv_table(path: Path, required: list[str] | None = None) -> tuple[list[str], np.ndarray]:
    """Read a numeric CSV table -> (header, (T, C) float64). Empty fields / 'nan' -> NaN.

    Raises CorpusFormatError naming file and line for missing columns, short/long rows and
    non-numeric cells.
    """
    path = Path(path)
    with open_csv(path) as fh:
        reader = csv.reader(fh)
        try:
            header = next(reader)
        except StopIteration:
            raise CorpusFormatError(f"{path}:1: empty file (no header line)") from None
        header = [h.strip() for h in header]
        if len(set(header)) != len(header):
            raise CorpusFormatError(f"{path}:1: duplicate column names in header {header}")
        missing = [c for c in (required or []) if c not in header]
        if missing:
            raise CorpusFormatError(f"{path}:1: missing columns {missing} (header has {header})")
        rows: list[list[float]] = []
        for line_no, row in enumerate(reader, start=2):
            if not row:
                continue
            if len(row) != len(header):
                raise CorpusFormatError(
                    f"{path}:{line_no}: expected {len(header)} fields, got {len(row)} (truncated or malformed row)")
            try:
                rows.append([float(v) if v.strip() else float("nan") for v in row])
            except ValueError:
                bad = next(i for i, v in enumerate(row) if not _is_float(v))
                raise CorpusFormatError(
                    f"{path}:{line_no}: column {header[bad]!r}: {row[bad]!r} is not a number") from None
    table = np.asarray(rows, dtype=np.float64).reshape(len(rows), len(header))
    return header, table


def _is_float(text: str) -> bool:
    if not text.strip():
        return True
    try:
        float(text)
        return True
    except ValueError:
        return False


# ----------------------------------------------------------------------------- Parquet tables
def _pyarrow():
    try:
        import pyarrow  # noqa: F401
        import pyarrow.parquet as pq
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise CorpusError("Parquet needs the optional 'pyarrow' package: pip install 'hmm2torch[corpora]'") from exc
    return pq


def write_parquet_table(path: Path, header: list[str], columns: np.ndarray) -> None:
    pq = _pyarrow()
    import pyarrow as pa

    table = pa.table({name: pa.array(columns[:, i], type=pa.float64()) for i, name in enumerate(header)})
    pq.write_table(table, path)


def read_parquet_table(path: Path, required: list[str] | None = None) -> tuple[list[str], np.ndarray]:
    """Read a numeric Parquet table -> (header, (T, C) float64); errors name file and column."""
    pq = _pyarrow()
    import pyarrow as pa

    path = Path(path)
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowException) as exc:
        raise CorpusFormatError(f"{path}: not a readable Parquet file ({exc})") from exc
    header = list(table.column_names)
    missing = [c for c in (required or []) if c not in header]
    if missing:
        raise CorpusFormatError(f"{path}: missing columns {missing} (has {header})")
    cols = []
    for name in header:
        col = table.column(name)
        if not (pa.types.is_floating(col.type) or pa.types.is_integer(col.type)):
            raise CorpusFormatError(f"{path}: column {name!r} has type {col.type}, expected a number")
        cols.append(col.to_numpy(zero_copy_only=False).astype(np.float64))
    data = np.stack(cols, axis=1) if cols else np.zeros((table.num_rows, 0))
    return header, data


def read_table(path: Path, required: list[str] | None = None) -> tuple[list[str], np.ndarray]:
    """Read a CSV or Parquet table by extension."""
    path = Path(path)
    if path.suffix == ".parquet":
        return read_parquet_table(path, required)
    return read_csv_table(path, required)


# ----------------------------------------------------------------------------- manifest
def corpus_manifest(corpus: Corpus, fmt: str) -> dict[str, Any]:
    aux_names = _aux_names(corpus)
    return {
        "format_version": FORMAT_VERSION,
        "name": corpus.name,
        "sensors": [s.to_dict() for s in corpus.sensors],
        "aux": [{"name": n, "unit": corpus.aux_units.get(n, "")} for n in aux_names],
        "label_sets": corpus.label_sets,
        "splits": corpus.splits,
        "generator": corpus.generator,
        "seed": corpus.seed,
        "frame_period": corpus.frame_period,
        "run_format": fmt,
        "runs": [{"id": r.run_id, "file": f"runs/{r.run_id}.{fmt}", "n_frames": r.n_frames, "meta": r.meta}
                 for r in corpus.runs],
    }


def _aux_names(corpus: Corpus) -> list[str]:
    names: list[str] = []
    for r in corpus.runs:
        for n in r.aux:
            if n not in names:
                names.append(n)
    for r in corpus.runs:
        if list(r.aux) != names:
            raise CorpusError(f"corpus {corpus.name!r}: run {r.run_id!r} aux columns {list(r.aux)} differ from {names}")
    return names


def _check_run_id(run_id: str) -> None:
    if not run_id or "/" in run_id or "\\" in run_id or run_id.startswith(".") or "," in run_id:
        raise CorpusError(f"run id {run_id!r} is not usable as a file name")


# ----------------------------------------------------------------------------- writing
def write_corpus(corpus: Corpus, path: str | os.PathLike, fmt: str = "csv", overwrite: bool = False) -> Path:
    """Write ``corpus`` to directory ``path`` atomically; returns the path.

    fmt: 'csv' or 'parquet' for the run files. An existing destination is replaced only when
    ``overwrite`` is true (the old one is moved aside first and deleted after the swap).
    """
    dest = Path(path)
    if fmt not in FORMATS:
        raise CorpusError(f"fmt={fmt!r}: must be one of {FORMATS}")
    if dest.exists() and not overwrite:
        raise CorpusError(f"{dest}: already exists (pass overwrite=True to replace it)")
    if fmt == "parquet":
        _pyarrow()
    for r in corpus.runs:
        _check_run_id(r.run_id)
    manifest = corpus_manifest(corpus, fmt)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.tmp-", dir=dest.parent))
    try:
        (tmp / "runs").mkdir()
        aux_names = [a["name"] for a in manifest["aux"]]
        header = ["time", *corpus.sensor_names, *aux_names]
        writer = write_csv_table if fmt == "csv" else write_parquet_table
        for r in corpus.runs:
            table = np.column_stack([r.time, r.frames, *[r.aux[n] for n in aux_names]]) if r.n_frames else \
                np.zeros((0, len(header)))
            writer(tmp / "runs" / f"{r.run_id}.{fmt}", header, table)
        with open(tmp / SEGMENTS, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(SEGMENT_COLUMNS)
            for r in corpus.runs:
                for track, segs in r.tracks.items():
                    for s in segs:
                        t0, t1 = _segment_times(r, s, corpus.frame_period)
                        w.writerow([r.run_id, track, s.start, s.end, s.label, repr(t0), repr(t1)])
        with open(tmp / MANIFEST, "w") as fh:
            json.dump(manifest, fh, indent=1, default=_json_default)
        for f in [tmp / MANIFEST, tmp / SEGMENTS]:
            with open(f, "rb") as fh:
                os.fsync(fh.fileno())
        if dest.exists():
            old = dest.parent / f".{dest.name}.old-{uuid.uuid4().hex[:8]}"
            os.replace(dest, old)
            os.replace(tmp, dest)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return dest


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def _segment_times(run: Run, seg: Segment, frame_period: float | None) -> tuple[float, float]:
    if run.n_frames == 0:
        return 0.0, 0.0
    dt = frame_period or (float(np.median(np.diff(run.time))) if run.n_frames > 1 else 0.0)
    t0 = float(run.time[min(seg.start, run.n_frames - 1)])
    t1 = float(run.time[seg.end - 1]) + dt if seg.end >= 1 else t0
    return t0, t1


# ----------------------------------------------------------------------------- reading
def read_manifest(path: str | os.PathLike) -> dict[str, Any]:
    mpath = Path(path) / MANIFEST
    try:
        with open(mpath) as fh:
            manifest = json.load(fh)
    except OSError as exc:
        raise CorpusFormatError(f"{mpath}: cannot open ({exc.strerror})") from exc
    except json.JSONDecodeError as exc:
        raise CorpusFormatError(f"{mpath}:{exc.lineno}: invalid JSON ({exc.msg})") from exc
    for key in ("format_version", "name", "sensors", "label_sets", "runs"):
        if key not in manifest:
            raise CorpusFormatError(f"{mpath}: missing key {key!r}")
    if manifest["format_version"] != FORMAT_VERSION:
        raise CorpusFormatError(f"{mpath}: format_version {manifest['format_version']} not supported ({FORMAT_VERSION})")
    return manifest


def read_corpus(path: str | os.PathLike) -> Corpus:
    """Read a corpus directory written by :func:`write_corpus`."""
    root = Path(path)
    manifest = read_manifest(root)
    mpath = root / MANIFEST
    try:
        sensors = [SensorSpec.from_dict(d) for d in manifest["sensors"]]
    except (TypeError, CorpusError) as exc:
        raise CorpusFormatError(f"{mpath}: bad 'sensors' entry: {exc}") from exc
    sensor_names = [s.name for s in sensors]
    aux_names = [a["name"] for a in manifest.get("aux", [])]
    aux_units = {a["name"]: a.get("unit", "") for a in manifest.get("aux", [])}
    required = ["time", *sensor_names, *aux_names]
    tracks = _read_segments(root / SEGMENTS)
    runs: list[Run] = []
    for entry in manifest["runs"]:
        run_path = root / entry["file"]
        header, table = read_table(run_path, required)
        n = table.shape[0]
        if "n_frames" in entry and entry["n_frames"] != n:
            raise CorpusFormatError(f"{run_path}: {n} frames but manifest says {entry['n_frames']} (truncated?)")
        idx = {h: i for i, h in enumerate(header)}
        runs.append(Run(
            run_id=entry["id"],
            frames=table[:, [idx[s] for s in sensor_names]],
            time=table[:, idx["time"]],
            sensors=list(sensors),
            tracks=tracks.pop(entry["id"], {}),
            aux={a: table[:, idx[a]] for a in aux_names},
            aux_units=dict(aux_units),
            meta=entry.get("meta", {}),
        ))
    if tracks:
        raise CorpusFormatError(f"{root / SEGMENTS}: segments for unknown runs {sorted(tracks)[:5]}")
    return Corpus(name=manifest["name"], sensors=sensors, label_sets=manifest["label_sets"], runs=runs,
                  splits=manifest.get("splits", {}), generator=manifest.get("generator", {}),
                  seed=manifest.get("seed"), frame_period=manifest.get("frame_period"), aux_units=aux_units)


def open_csv(path: Path):
    """Open a CSV file for reading, a ``CorpusFormatError`` naming the file if it can't be."""
    try:
        return open(path, newline="")
    except OSError as exc:
        raise CorpusFormatError(f"{path}: cannot open ({exc.strerror})") from exc


def _read_segments(path: Path) -> dict[str, dict[str, list[Segment]]]:
    out: dict[str, dict[str, list[Segment]]] = {}
    with open_csv(path) as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None:
            raise CorpusFormatError(f"{path}:1: empty file (no header line)")
        missing = [c for c in SEGMENT_COLUMNS[:5] if c not in header]
        if missing:
            raise CorpusFormatError(f"{path}:1: missing columns {missing}")
        idx = {h: i for i, h in enumerate(header)}
        for line_no, row in enumerate(reader, start=2):
            if not row:
                continue
            if len(row) != len(header):
                raise CorpusFormatError(f"{path}:{line_no}: expected {len(header)} fields, got {len(row)}")
            try:
                start, end = int(row[idx["start"]]), int(row[idx["end"]])
            except ValueError:
                raise CorpusFormatError(f"{path}:{line_no}: start/end must be integers, got "
                                        f"{row[idx['start']]!r}, {row[idx['end']]!r}") from None
            out.setdefault(row[idx["run_id"]], {}).setdefault(row[idx["track"]], []).append(
                Segment(start, end, row[idx["label"]]))
    return out


# ----------------------------------------------------------------------------- HTK labels
def export_htk_labels(corpus: Corpus, out_dir: str | os.PathLike, track: str) -> list[Path]:
    """Write one HTK ``.lab`` file per run (``start end label``, times in 100 ns units)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for r in corpus.runs:
        if track not in r.tracks:
            raise CorpusError(f"run {r.run_id!r}: no label track {track!r}")
        dt = corpus.frame_period or (float(np.median(np.diff(r.time))) if r.n_frames > 1 else 1.0)
        lines = [f"{round(s.start * dt * 1e7)} {round(s.end * dt * 1e7)} {s.label}" for s in r.tracks[track]]
        p = out / f"{r.run_id}.lab"
        tmp = p.with_name(p.name + ".tmp")
        tmp.write_text("\n".join(lines) + "\n")
        os.replace(tmp, p)
        written.append(p)
    return written


def read_htk_labels(path: str | os.PathLike, frame_period: float) -> list[Segment]:
    """Read an HTK ``.lab`` file back into frame segments (times divided by ``frame_period``)."""
    segs = []
    p = Path(path)
    for line_no, line in enumerate(p.read_text().splitlines(), start=1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) < 3:
            raise CorpusFormatError(f"{p}:{line_no}: expected 'start end label', got {line!r}")
        try:
            t0, t1 = int(parts[0]), int(parts[1])
        except ValueError:
            raise CorpusFormatError(f"{p}:{line_no}: start/end must be integers") from None
        segs.append(Segment(round(t0 / (frame_period * 1e7)), round(t1 / (frame_period * 1e7)), parts[2]))
    return segs
