"""Loaders for real data: generic CSV/Parquet tables, the wall-following sonar log, aeon ``.ts``
classification files, ROS bags / MCAP (optional ``rosbags`` package)."""
from __future__ import annotations

import csv
import os
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from hmm2torch.corpora.core import Corpus, CorpusError, Run, Segment, SensorSpec, segments_from_frame_labels
from hmm2torch.corpora.io import CorpusFormatError, not_utf8, open_csv, utf8_errors

DEFAULT_WALL_FOLLOWING = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "wall-following" / \
    "sensor_readings_24.csv"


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
                raise CorpusFormatError(f"{path}:{line_no}: expected {len(header)} fields, got {len(row)} "
                                        f"(truncated or malformed row)")
            rows.append(row)
    return [h.strip() for h in header], rows


def load_table(path: str | os.PathLike, columns: Mapping[str, str] | Sequence[str], *,
               units: Mapping[str, str] | None = None, ranges: Mapping[str, Sequence[float]] | None = None,
               time_column: str | None = None, frame_period: float = 1.0,
               label_columns: Mapping[str, str] | None = None, label_set: Mapping[str, Sequence[str]] | None = None,
               angles_deg: Mapping[str, float] | None = None, no_echo: Mapping[str, float] | None = None,
               run_id: str | None = None,
               name: str | None = None) -> Corpus:
    """A one-run corpus from a CSV or Parquet table.

    columns: sensor name -> source column (or a list of source columns kept under their names);
    time_column: source column of time stamps (else ``frame_period`` spacing); label_columns:
    track -> source column of per-frame labels (CSV only: strings; Parquet: any type).
    """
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
    missing = [c for c in needed if c not in header]
    if missing:
        raise CorpusFormatError(f"{path}:1: missing columns {missing} (header has {header})")
    idx = {h: i for i, h in enumerate(header)}
    numeric = [*mapping.values(), *([time_column] if time_column else [])]
    values: dict[str, np.ndarray] = {}
    for col in numeric:
        out = np.empty(len(table))
        for r, row in enumerate(table):
            cell = row[idx[col]]
            try:
                out[r] = float(cell) if str(cell).strip() not in ("", "?") else np.nan
            except (TypeError, ValueError):
                where = f"{path}:{r + 2}" if path.suffix != ".parquet" else f"{path}: row {r}"
                raise CorpusFormatError(f"{where}: column {col!r}: {cell!r} is not a number") from None
        values[col] = out
    sensors = [SensorSpec(n, units.get(n, ""), *(list(ranges[n]) if n in ranges else [None, None]),
                          angles.get(n), no_echo.get(n)) for n in mapping]
    frames = np.column_stack([values[c] for c in mapping.values()]) if table else np.zeros((0, len(mapping)))
    time = values[time_column] if time_column else np.arange(len(table)) * frame_period
    tracks = {t: segments_from_frame_labels([str(row[idx[c]]) for row in table]) for t, c in label_columns.items()}
    label_sets = {t: list(label_set[t]) if label_set and t in label_set else sorted({s.label for s in segs})
                  for t, segs in tracks.items()}
    rid = run_id or path.stem
    run = Run(rid, frames, time, sensors, tracks=tracks, meta={"source": str(path)})
    return Corpus(name=name or path.stem, sensors=sensors, label_sets=label_sets, runs=[run],
                  splits={"all": [rid]}, generator={"loader": "load_table", "source": str(path)},
                  frame_period=None if time_column else frame_period)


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


def load_wall_following(path: str | os.PathLike | None = None) -> Corpus:
    """The real SCITOS G5 sonar log (24 sonars, metres, ~9 Hz) as a one-run corpus with track
    ``command`` (the controller's navigation command per frame). S1 points forward, then clockwise
    in 15 degree steps, so ``angle_deg`` = -15 * (i - 1). 5.0 m means no echo; a few readings
    reach 5.09 m, so the valid range is [0, 5.1]."""
    p = Path(path) if path is not None else DEFAULT_WALL_FOLLOWING
    names = [f"S{i}" for i in range(1, 25)]
    return load_table(p, {n: n for n in names}, units={n: "m" for n in names},
                      ranges={n: (0.0, 5.1) for n in names}, no_echo={n: 5.0 for n in names},
                      angles_deg={n: float((-15.0 * i + 180.0) % 360.0 - 180.0) for i, n in enumerate(names)},
                      frame_period=1.0 / 9.0, label_columns={"command": "OUTPUT"},
                      label_set={"command": ["Move-Forward", "Sharp-Right-Turn", "Slight-Right-Turn",
                                             "Slight-Left-Turn"]},
                      run_id="wall_following", name="wall_following")


# ----------------------------------------------------------------------------- aeon .ts
def read_ts(path: str | os.PathLike) -> tuple[dict[str, Any], list[np.ndarray], list[str]]:
    """Parse an aeon/sktime ``.ts`` multivariate classification file.

    Returns (header dict, cases as (T_i, D) arrays, class labels). Variable lengths are allowed
    between cases; all dimensions of one case must have the same length. '?' is NaN.
    """
    p = Path(path)
    header: dict[str, Any] = {}
    cases: list[np.ndarray] = []
    labels: list[str] = []
    in_data = False
    try:
        lines = p.read_text(encoding="utf-8").splitlines()
    except OSError as exc:
        raise CorpusFormatError(f"{p}: cannot open ({exc.strerror})") from exc
    except UnicodeDecodeError as exc:
        raise not_utf8(p, exc) from None
    for line_no, raw in enumerate(lines, start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if not in_data:
            if not line.startswith("@"):
                raise CorpusFormatError(f"{p}:{line_no}: expected a '@' header line before @data, got {line[:40]!r}")
            key, _, rest = line[1:].partition(" ")
            key = key.lower()
            if key == "data":
                in_data = True
                if "classlabel" not in header or header["classlabel"] is False:
                    raise CorpusFormatError(f"{p}:{line_no}: @classLabel true ... is required for a classification file")
                continue
            if key == "classlabel":
                parts = rest.split()
                header[key] = parts[1:] if parts and parts[0].lower() == "true" else False
            else:
                header[key] = rest.strip()
            continue
        dims = line.split(":")
        label = dims.pop().strip()
        if not dims:
            raise CorpusFormatError(f"{p}:{line_no}: no series before the class label")
        if label not in header["classlabel"]:
            raise CorpusFormatError(f"{p}:{line_no}: class {label!r} not declared in @classLabel {header['classlabel']}")
        series = []
        for k, dim in enumerate(dims):
            try:
                series.append([float(v) if v.strip() != "?" else np.nan for v in dim.split(",")])
            except ValueError:
                raise CorpusFormatError(f"{p}:{line_no}: dimension {k}: non-numeric value in {dim[:40]!r}") from None
        if len({len(s) for s in series}) != 1:
            raise CorpusFormatError(f"{p}:{line_no}: dimensions have different lengths {[len(s) for s in series]}")
        if "dimensions" in header and header["dimensions"].isdigit() and int(header["dimensions"]) != len(series):
            raise CorpusFormatError(f"{p}:{line_no}: {len(series)} dimensions, header says {header['dimensions']}")
        if cases and cases[0].shape[1] != len(series):
            raise CorpusFormatError(f"{p}:{line_no}: {len(series)} dimensions, earlier cases have {cases[0].shape[1]}")
        cases.append(np.asarray(series, dtype=np.float64).T)
        labels.append(label)
    if not in_data:
        raise CorpusFormatError(f"{p}: no @data section")
    return header, cases, labels


def load_ts(paths: Mapping[str, str | os.PathLike] | str | os.PathLike, name: str | None = None,
            frame_period: float = 1.0) -> Corpus:
    """A per-class segment corpus from ``.ts`` files: one run per case, covered by one segment of its
    class in track ``class``. paths: a file, or split name -> file (e.g. train/test)."""
    files = {"all": paths} if isinstance(paths, (str, os.PathLike)) else dict(paths)
    runs, splits, classes, dim = [], {}, [], None
    for split, f in files.items():
        header, cases, labels = read_ts(f)
        for c in header["classlabel"]:
            if c not in classes:
                classes.append(c)
        splits[split] = []
        for i, (x, lab) in enumerate(zip(cases, labels)):
            if dim is None:
                dim = x.shape[1]
            elif x.shape[1] != dim:
                raise CorpusFormatError(f"{f}: case {i} has {x.shape[1]} dimensions, other files {dim}")
            rid = f"{split}_{i:05d}"
            sensors = [SensorSpec(f"dim_{k}", "") for k in range(dim)]
            runs.append(Run(rid, x, np.arange(len(x)) * frame_period, sensors,
                            tracks={"class": [Segment(0, len(x), lab)]}))
            splits[split].append(rid)
    sensors = [SensorSpec(f"dim_{k}", "") for k in range(dim or 0)]
    return Corpus(name=name or Path(next(iter(files.values()))).stem, sensors=sensors,
                  label_sets={"class": classes}, runs=runs, splits=splits,
                  generator={"loader": "load_ts", "sources": {k: str(v) for k, v in files.items()}},
                  frame_period=frame_period)


# ----------------------------------------------------------------------------- ROS bags
def _field(msg: Any, path: str) -> Any:
    """Follow ``a.b[3].c`` in a deserialised message."""
    cur = msg
    for part in path.replace("]", "").split("."):
        name, _, index = part.partition("[")
        if name:
            cur = getattr(cur, name)
        if index:
            cur = cur[int(index)]
    return cur


def load_rosbag(path: str | os.PathLike, topics: Mapping[str, Mapping[str, str]], frame_period: float,
                label_topic: tuple[str, str] | None = None, label_set: Sequence[str] | None = None,
                units: Mapping[str, str] | None = None, start: float | None = None, stop: float | None = None,
                run_id: str | None = None) -> Corpus:
    """A one-run corpus from a ROS 1 bag, ROS 2 bag (sqlite3 or MCAP) via ``rosbags``.

    topics: topic -> {column name: field path in the message (e.g. 'range', 'data[2]')}.
    Values are put on a frame clock of ``frame_period`` s from the first to the last message
    (or start/stop, seconds after the first message) by sample-and-hold of the latest message.
    label_topic: (topic, field) of a string label stream -> track ``label`` (held likewise).
    """
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError as exc:  # pragma: no cover
        raise CorpusError("ROS bags need the optional 'rosbags' package: pip install 'hmm2torch[corpora]'") from exc
    if not frame_period > 0:
        raise ValueError(f"frame_period: must be > 0, got {frame_period}")
    p = Path(path)
    if not p.exists():
        raise CorpusFormatError(f"{p}: no such bag")
    columns = [(topic, col, fld) for topic, cols in topics.items() for col, fld in cols.items()]
    if not columns:
        raise ValueError("topics: must map at least one column")
    series: dict[str, tuple[list[float], list[float]]] = {col: ([], []) for _, col, _ in columns}
    label_series: tuple[list[float], list[str]] = ([], [])
    try:
        reader = AnyReader([p], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as exc:  # noqa: BLE001 - any rosbags failure is a format error
        raise CorpusFormatError(f"{p}: not a readable bag ({exc})") from exc
    try:
        present = {c.topic for c in reader.connections}
        wanted = set(topics) | ({label_topic[0]} if label_topic else set())
        missing = sorted(wanted - present)
        if missing:
            raise CorpusFormatError(f"{p}: topics {missing} not in the bag (has {sorted(present)})")
        conns = [c for c in reader.connections if c.topic in wanted]
        for conn, stamp, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            t = int(stamp)
            for topic, col, fld in columns:
                if topic == conn.topic:
                    try:
                        series[col][0].append(t)
                        series[col][1].append(float(_field(msg, fld)))
                    except (AttributeError, IndexError, TypeError, ValueError) as exc:
                        raise CorpusFormatError(f"{p}: topic {topic}: field {fld!r} ({exc})") from None
            if label_topic and conn.topic == label_topic[0]:
                label_series[0].append(t)
                label_series[1].append(str(_field(msg, label_topic[1])))
    finally:
        reader.close()
    empty = [c for c, (ts, _) in series.items() if not ts]
    if empty:
        raise CorpusFormatError(f"{p}: no messages for columns {empty}")
    first_ns = min(ts[0] for ts, _ in series.values())
    for col, (ts, vs) in series.items():
        series[col] = ([(t - first_ns) * 1e-9 for t in ts], vs)
    label_series = ([(t - first_ns) * 1e-9 for t in label_series[0]], label_series[1])
    t0 = float(start) if start is not None else 0.0
    t1 = float(stop) if stop is not None else max(ts[-1] for ts, _ in series.values())
    clock = t0 + np.arange(int(np.floor((t1 - t0) / frame_period + 1e-9)) + 1) * frame_period

    def hold(ts: list[float], vs: list[Any], fill: Any) -> list[Any]:
        order = np.argsort(ts, kind="stable")
        ts_sorted = np.asarray(ts)[order]
        idx = np.searchsorted(ts_sorted, clock + 1e-9, side="right") - 1
        return [vs[order[i]] if i >= 0 else fill for i in idx]

    frames = np.column_stack([np.asarray(hold(*series[col], np.nan), dtype=np.float64) for _, col, _ in columns])
    units = dict(units or {})
    sensors = [SensorSpec(col, units.get(col, "")) for _, col, _ in columns]
    tracks, label_sets = {}, {}
    if label_topic:
        labs = hold(label_series[0], label_series[1], "unlabelled")
        tracks["label"] = segments_from_frame_labels(labs)
        label_sets["label"] = list(label_set) if label_set else sorted(set(labs))
    rid = run_id or p.stem
    run = Run(rid, frames, clock, sensors, tracks=tracks, meta={"source": str(p), "first_stamp_ns": int(first_ns)})
    return Corpus(name=p.stem, sensors=sensors, label_sets=label_sets, runs=[run], splits={"all": [rid]},
                  generator={"loader": "load_rosbag", "source": str(p), "topics": {k: dict(v) for k, v in topics.items()}},
                  frame_period=frame_period)
