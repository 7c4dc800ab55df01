"""CSV / Parquet tables: ``load_table`` (one run) and ``table_corpus`` (a train/test corpus of
one's own tables, the target of ``conf/corpus/table.yaml``)."""

from __future__ import annotations

import csv
import math
import os
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from hmm2torch.corpora.core import Corpus, CorpusError, Run, SensorSpec, segments_from_frame_labels
from hmm2torch.corpora.io import (
    MISSING_MARKERS,
    CorpusFormatError,
    check_cells,
    check_missing_policy,
    open_csv,
    short_names,
    utf8_errors,
)
from hmm2torch.io_utils import finite_real, short_repr
from hmm2torch.corpora.loaders.own_corpus import _own_corpus, _read_mixed_csv


def load_table(
    path: str | os.PathLike,
    columns: Mapping[str, str] | Sequence[str],
    *,
    units: Mapping[str, str] | None = None,
    ranges: Mapping[str, Sequence[float]] | None = None,
    time_column: str | None = None,
    frame_period: float = 1.0,
    label_columns: Mapping[str, str] | None = None,
    label_set: Mapping[str, Sequence[str]] | None = None,
    angles_deg: Mapping[str, float] | None = None,
    no_echo: Mapping[str, float] | None = None,
    run_id: str | None = None,
    name: str | None = None,
    missing: str = "error",
) -> Corpus:
    """A one-run corpus from a CSV or Parquet table.

    columns: sensor name -> source column (or a list of source columns kept under their names);
    time_column: source column of time stamps (else ``frame_period`` spacing); label_columns:
    track -> source column of per-frame labels (CSV only: strings; Parquet: any type).
    missing: ``"error"`` refuses a missing sensor reading (an empty cell, ``?``, NaN, NA, a
    Parquet null) with file, line / row and column; ``"marginalise"`` keeps it as NaN. inf and a
    missing time stamp are refused under both.
    """
    check_missing_policy(missing)
    path = Path(path)
    mapping = dict(columns) if isinstance(columns, Mapping) else {c: c for c in columns}
    if not mapping:
        raise ValueError("columns: must map at least one sensor")
    label_columns = dict(label_columns or {})
    units, ranges, angles, no_echo = dict(units or {}), dict(ranges or {}), dict(angles_deg or {}), dict(no_echo or {})
    needed = [*mapping.values(), *label_columns.values(), *([time_column] if time_column else [])]
    if path.suffix == ".parquet":
        header, table = _parquet_mixed(path, needed, set(label_columns.values()))
    else:
        header, table = _read_mixed_csv(path)
    absent = [c for c in needed if c not in header]
    if absent:
        raise CorpusFormatError(f"{path}:1: missing columns {short_names(absent)} (header has {short_names(header)})")
    idx = {h: i for i, h in enumerate(header)}
    numeric = [*mapping.values(), *([time_column] if time_column else [])]
    values: dict[str, np.ndarray] = {}
    for col in numeric:
        out = np.empty(len(table))
        for r, row in enumerate(table):
            cell = row[idx[col]]
            try:
                out[r] = np.nan if cell is None or str(cell).strip().lower() in MISSING_MARKERS else float(cell)
            except (TypeError, ValueError):
                where = f"{path}:{r + 2}" if path.suffix != ".parquet" else f"{path}: row {r}"
                raise CorpusFormatError(f"{where}: column {col!r}: {cell!r} is not a number") from None
        values[col] = out
    # NaN / empty / missing: refused under "error", kept in the sensor columns under "marginalise"; inf: refused
    check_cells(
        path,
        values,
        first_line=None if path.suffix == ".parquet" else 2,
        missing=missing,
        may_miss=set(mapping.values()) - {time_column},
    )
    sensors = [
        SensorSpec(
            n, units.get(n, ""), *(list(ranges[n]) if n in ranges else [None, None]), angles.get(n), no_echo.get(n)
        )
        for n in mapping
    ]
    frames = np.column_stack([values[c] for c in mapping.values()]) if table else np.zeros((0, len(mapping)))
    time = values[time_column] if time_column else np.arange(len(table)) * frame_period
    tracks = {t: segments_from_frame_labels([str(row[idx[c]]) for row in table]) for t, c in label_columns.items()}
    label_sets = {
        t: list(label_set[t]) if label_set and t in label_set else sorted({s.label for s in segs})
        for t, segs in tracks.items()
    }
    rid = run_id or path.stem
    run = Run(rid, frames, time, sensors, tracks=tracks, meta={"source": str(path)})
    return Corpus(
        name=name or path.stem,
        sensors=sensors,
        label_sets=label_sets,
        runs=[run],
        splits={"all": [rid]},
        generator={"loader": "load_table", "source": str(path)},
        frame_period=None if time_column else frame_period,
    )


def _parquet_mixed(path: Path, needed: list[str], label_cols: set[str]) -> tuple[list[str], list[list[Any]]]:
    try:
        import pyarrow.parquet as pq
    except ImportError as exc:  # pragma: no cover
        raise CorpusError("Parquet needs the optional 'pyarrow' package") from exc
    try:
        tab = pq.read_table(path)
    except Exception as exc:  # noqa: BLE001 - any pyarrow failure is a format error here
        raise CorpusFormatError(f"{path}: not a readable Parquet file ({exc})") from exc
    header = list(tab.column_names)
    cols = [tab.column(c).to_pylist() for c in header]
    return header, [list(r) for r in zip(*cols)] if cols else []


def _check_table_args(kw: Mapping[str, Any]) -> None:
    """The types of :func:`table_corpus`'s arguments (a ``ValueError`` naming the first bad one)."""

    def fail(key: str, expected: str) -> None:
        raise ValueError(f"{key}: expected {expected}, got {short_repr(kw[key])}")

    def strings(v: Any) -> bool:
        return isinstance(v, (list, tuple)) and all(isinstance(x, str) for x in v)

    for key in ("sensor_prefix", "time_column", "label_column", "fill_label", "name"):
        if kw[key] is not None and not isinstance(kw[key], str):
            fail(key, "a string or None")
    if kw["segments"] is not None and not isinstance(kw["segments"], (str, os.PathLike)):
        fail("segments", "a file path or None")
    if not isinstance(kw["track"], str) or not kw["track"]:
        fail("track", "a non-empty string")
    if not isinstance(kw["snap"], bool):
        fail("snap", "true or false")
    s = kw["sensors"]
    if not (
        s is None
        or isinstance(s, str)
        or strings(s)
        or isinstance(s, Mapping)
        and all(isinstance(k, str) and isinstance(v, str) for k, v in s.items())
    ):
        fail("sensors", "column names (a list of strings or sensor name -> column)")
    if kw["labels"] is not None and not strings(kw["labels"]):
        fail("labels", "a list of label strings or None")
    u = kw["unit"]
    if not (isinstance(u, str) or isinstance(u, Mapping) and all(isinstance(x, str) for x in u.values())):
        fail("unit", "a string or sensor name -> string")
    for key in ("low", "high", "no_echo"):
        v = kw[key]
        values = list(v.values()) if isinstance(v, Mapping) else [v]
        if not all(x is None or finite_real(x) for x in values):
            fail(key, "a number or None (finite; one for every sensor or sensor name -> number)")
    for key in ("ring_first_deg", "ring_step_deg"):
        if not (kw[key] is None and key == "ring_step_deg" or finite_real(kw[key])):
            fail(key, "a finite number of degrees")


def _per_sensor(value: Any, names: list[str], key: str) -> dict[str, Any]:
    """One value for every sensor (a scalar) or sensor name -> value (unknown names are an error)."""
    if value is None:
        return {}
    if isinstance(value, Mapping):
        unknown = sorted(set(value) - set(names))
        if unknown:
            raise ValueError(f"{key}: sensors {unknown} are not among the corpus sensors {names}")
        return dict(value)
    return {n: value for n in names}


def _table_header(path: Path) -> list[str]:
    if path.suffix == ".parquet":
        try:
            import pyarrow.parquet as pq
        except ImportError as exc:  # pragma: no cover
            raise CorpusError("Parquet needs the optional 'pyarrow' package") from exc
        try:
            return list(pq.read_schema(path).names)
        except Exception as exc:  # noqa: BLE001 - any pyarrow failure is a format error here
            raise CorpusFormatError(f"{path}: not a readable Parquet file ({exc})") from exc
    with open_csv(path) as fh, utf8_errors(path):
        row = next(csv.reader(fh), None)
    if row is None:
        raise CorpusFormatError(f"{path}:1: empty file (no header line)")
    return [h.strip() for h in row]


def table_corpus(
    path: Any = None,
    files: Mapping[str, Any] | None = None,
    *,
    sensors: Sequence[str] | Mapping[str, str] | None = None,
    sensor_prefix: str | None = None,
    time_column: str | None = None,
    frame_period: float | None = None,
    rate_hz: float | None = None,
    label_column: str | None = None,
    segments: str | None = None,
    segment_units: str = "time",
    fill_label: str | None = None,
    track: str = "label",
    labels: Sequence[str] | None = None,
    unit: str | Mapping[str, str] = "",
    low: Any = None,
    high: Any = None,
    no_echo: Any = None,
    ring_first_deg: float = 0.0,
    ring_step_deg: float | None = None,
    train_fraction: float = 0.6,
    validation_fraction: float = 0.0,
    snap: bool = True,
    name: str | None = None,
    base_dir: str | os.PathLike | None = None,
    missing: str = "error",
) -> Corpus:
    """A train/test(/validation) corpus from your own CSV or Parquet tables (``conf/corpus/table.yaml``).

    path: one file, a glob or a list (each file one run, cut in time: the first ``train_fraction``
    of its frames ``train``, then ``validation_fraction`` ``validation``, the rest ``test``, cuts
    snapped to label boundaries when ``snap``); or files: {train: [...], test: [...],
    validation: [...]} (globs allowed) to split by file. Relative paths (data and segment files):
    from ``base_dir`` (default the current directory; a job passes the directory it was started in).
    sensors: source columns (list) or sensor name -> column; or sensor_prefix: every column whose
    name starts with it (header order); neither: every column but the time and label columns.
    time_column: time stamps in s; else frames ``frame_period`` s apart (or ``1 / rate_hz``; 1 s).
    Labels of track ``track``: a label_column (one label per row), or segments: a CSV with columns
    start, end, label (and ``file`` with several data files) in ``segment_units`` "time" (the run's
    time axis, ``start <= t < end``) or "frame" (row indices, half-open); uncovered frames take
    ``fill_label``. labels: the allowed labels in model order (any other label is an error);
    default the labels found, sorted.
    unit / low / high / no_echo: one value for every sensor or sensor name -> value;
    ring_step_deg: sensors in column order form a ring (angle of sensor i = ring_first_deg +
    i * ring_step_deg, wrapped to [-180, 180)).
    missing: the missing-reading policy of ``load_table`` (``"error"`` or ``"marginalise"``).
    """
    check_missing_policy(missing)
    _check_table_args(locals())
    if sensors is not None and sensor_prefix is not None:
        raise ValueError("sensors / sensor_prefix: give one of them")
    if (label_column is None) == (segments is None):
        raise ValueError(
            "label_column / segments: give exactly one (a column of per-row labels, or a start/end/label segment file)"
        )
    if frame_period is not None and rate_hz is not None:
        raise ValueError("frame_period / rate_hz: give at most one")
    for key, v in (("frame_period", frame_period), ("rate_hz", rate_hz)):
        if v is not None and not (finite_real(v) and v > 0 and math.isfinite(1.0 / float(v))):
            raise ValueError(f"{key}: must be a number > 0 (finite), got {short_repr(v)}")
    period = float(frame_period) if frame_period is not None else 1.0 / float(rate_hz) if rate_hz else 1.0
    if isinstance(sensors, str):
        sensors = [sensors]
    mapping_cache: dict[str, dict[str, str]] = {}

    def columns_of(p: Path) -> dict[str, str]:
        header = _table_header(p)
        for key, col in (("time_column", time_column), ("label_column", label_column)):
            if col is not None and col not in header:
                raise ValueError(f"{key}: {p} has no column {col!r} (header has {header})")
        special = {c for c in (time_column, label_column) if c is not None}
        if isinstance(sensors, Mapping):
            mapping = {str(k): str(v) for k, v in sensors.items()}
        elif sensors is not None:
            mapping = {str(c): str(c) for c in sensors}
        elif sensor_prefix is not None:
            mapping = {c: c for c in header if c.startswith(str(sensor_prefix)) and c not in special}
            if not mapping:
                raise ValueError(f"sensor_prefix: no column of {p} starts with {sensor_prefix!r} (header has {header})")
        else:
            mapping = {c: c for c in header if c not in special}
        absent = [c for c in mapping.values() if c not in header]
        if absent:
            raise ValueError(f"sensors: {p} has no columns {absent} (header has {header})")
        if not mapping:
            raise ValueError(f"sensors: no sensor column in {p} (header has {header})")
        return mapping

    def load_one(p: Path) -> tuple[Run, float | None]:
        mapping = columns_of(p)
        if mapping_cache and mapping != mapping_cache["first"]:
            raise ValueError(
                f"sensors: {p} gives sensors {list(mapping)}, the first file {list(mapping_cache['first'])}"
            )
        mapping_cache.setdefault("first", mapping)
        names = list(mapping)
        angles = {}
        if ring_step_deg is not None:
            angles = {
                n: float((float(ring_first_deg) + float(ring_step_deg) * i + 180.0) % 360.0 - 180.0)
                for i, n in enumerate(names)
            }
        lows, highs = _per_sensor(low, names, "low"), _per_sensor(high, names, "high")
        ranges = {n: (lows.get(n), highs.get(n)) for n in names if n in lows or n in highs}
        c = load_table(
            p,
            mapping,
            units=_per_sensor(unit, names, "unit"),
            ranges=ranges,
            time_column=time_column,
            frame_period=period,
            label_columns={track: label_column} if label_column else None,
            angles_deg=angles,
            no_echo=_per_sensor(no_echo, names, "no_echo"),
            run_id=p.stem,
            missing=missing,
        )
        return c.runs[0], c.frame_period

    gen = {
        "loader": "table_corpus",
        "sensors": sensors if sensors is None or isinstance(sensors, Mapping) else list(sensors),
        "sensor_prefix": sensor_prefix,
        "time_column": time_column,
        "frame_period": None if time_column else period,
        "label_column": label_column,
        "segments": None if segments is None else str(segments),
        "track": track,
    }
    return _own_corpus(
        load_one,
        path,
        files,
        track=track,
        labels=labels,
        segments=segments,
        segment_units=segment_units,
        fill_label=fill_label,
        train_fraction=train_fraction,
        validation_fraction=validation_fraction,
        snap=snap,
        name=name,
        generator=gen,
        base_dir=base_dir,
    )
