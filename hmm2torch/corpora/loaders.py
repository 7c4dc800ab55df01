"""Loaders for real data: generic CSV/Parquet tables, the wall-following sonar log, aeon ``.ts``
classification files, ROS bags / MCAP (optional ``rosbags`` package), and ``table_corpus`` /
``rosbag_corpus``: train/test corpora of one's own files, the targets of ``conf/corpus/table.yaml``
and ``conf/corpus/rosbag.yaml``."""

from __future__ import annotations

import csv
import glob
import os
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from hmm2torch.corpora.core import Corpus, CorpusError, Run, Segment, SensorSpec, segments_from_frame_labels
from hmm2torch.corpora.io import CorpusFormatError, not_utf8, open_csv, utf8_errors

DEFAULT_WALL_FOLLOWING = (
    Path(__file__).resolve().parents[2].parent / "shared" / "data" / "wall-following" / "sensor_readings_24.csv"
)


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
) -> Corpus:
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


def load_wall_following(path: str | os.PathLike | None = None) -> Corpus:
    """The real SCITOS G5 sonar log (24 sonars, metres, ~9 Hz) as a one-run corpus with track
    ``command`` (the controller's navigation command per frame). S1 points forward, then clockwise
    in 15 degree steps, so ``angle_deg`` = -15 * (i - 1). 5.0 m means no echo; a few readings
    reach 5.09 m, so the valid range is [0, 5.1]."""
    p = Path(path) if path is not None else DEFAULT_WALL_FOLLOWING
    names = [f"S{i}" for i in range(1, 25)]
    return load_table(
        p,
        {n: n for n in names},
        units={n: "m" for n in names},
        ranges={n: (0.0, 5.1) for n in names},
        no_echo={n: 5.0 for n in names},
        angles_deg={n: float((-15.0 * i + 180.0) % 360.0 - 180.0) for i, n in enumerate(names)},
        frame_period=1.0 / 9.0,
        label_columns={"command": "OUTPUT"},
        label_set={"command": ["Move-Forward", "Sharp-Right-Turn", "Slight-Right-Turn", "Slight-Left-Turn"]},
        run_id="wall_following",
        name="wall_following",
    )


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
                    raise CorpusFormatError(
                        f"{p}:{line_no}: @classLabel true ... is required for a classification file"
                    )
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
            raise CorpusFormatError(
                f"{p}:{line_no}: class {label!r} not declared in @classLabel {header['classlabel']}"
            )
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


def load_ts(
    paths: Mapping[str, str | os.PathLike] | str | os.PathLike, name: str | None = None, frame_period: float = 1.0
) -> Corpus:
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
            runs.append(
                Run(rid, x, np.arange(len(x)) * frame_period, sensors, tracks={"class": [Segment(0, len(x), lab)]})
            )
            splits[split].append(rid)
    sensors = [SensorSpec(f"dim_{k}", "") for k in range(dim or 0)]
    return Corpus(
        name=name or Path(next(iter(files.values()))).stem,
        sensors=sensors,
        label_sets={"class": classes},
        runs=runs,
        splits=splits,
        generator={"loader": "load_ts", "sources": {k: str(v) for k, v in files.items()}},
        frame_period=frame_period,
    )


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


def _message_time_ns(msg: Any, receive_ns: int, time: str) -> tuple[int, bool]:
    """The time of one message in ns and whether it came from ``header.stamp``: with
    ``time="header"`` the message's ``header.stamp`` when it has one (a zero stamp counts as unset),
    the bag's receive time otherwise; with ``time="receive"`` always the receive time."""
    if time == "header":
        stamp = getattr(getattr(msg, "header", None), "stamp", None)
        if stamp is not None:
            ns = int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
            if ns != 0:
                return ns, True
    return int(receive_ns), False


def load_rosbag(
    path: str | os.PathLike,
    topics: Mapping[str, Mapping[str, str]],
    frame_period: float,
    label_topic: tuple[str, str] | None = None,
    label_set: Sequence[str] | None = None,
    units: Mapping[str, str] | None = None,
    start: float | None = None,
    stop: float | None = None,
    run_id: str | None = None,
    time: str = "header",
) -> Corpus:
    """A one-run corpus from a ROS 1 bag, ROS 2 bag (sqlite3 or MCAP) via ``rosbags``.

    topics: topic -> {column name: field path in the message (e.g. 'range', 'data[2]')}.
    Values are put on a frame clock of ``frame_period`` s from the first to the last message
    (or start/stop, seconds after the first message) by sample-and-hold of the latest message.
    time: ``"header"`` (default) takes a message's time from its ``header.stamp`` when it has one
    (non-zero), the bag's receive time otherwise (e.g. ``std_msgs`` types); ``"receive"`` always
    takes the receive time. Messages are ordered by that time before the hold.
    label_topic: (topic, field) of a string label stream -> track ``label`` (held likewise).
    """
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError as exc:  # pragma: no cover
        raise CorpusError("ROS bags need the optional 'rosbags' package: pip install 'hmm2torch[corpora]'") from exc
    if not frame_period > 0:
        raise ValueError(f"frame_period: must be > 0, got {frame_period}")
    if time not in ("header", "receive"):
        raise ValueError(f"time: must be 'header' or 'receive', got {time!r}")
    p = Path(path)
    if not p.exists():
        raise CorpusFormatError(f"{p}: no such bag")
    columns = [(topic, col, fld) for topic, cols in topics.items() for col, fld in cols.items()]
    if not columns:
        raise ValueError("topics: must map at least one column")
    series: dict[str, tuple[list[float], list[float]]] = {col: ([], []) for _, col, _ in columns}
    label_series: tuple[list[float], list[str]] = ([], [])
    header_topics: set[str] = set()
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
            t, from_header = _message_time_ns(msg, stamp, time)
            if from_header:
                header_topics.add(conn.topic)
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
    first_ns = min(min(ts) for ts, _ in series.values())  # header stamps need not be in bag order
    for col, (ts, vs) in series.items():
        series[col] = ([(t - first_ns) * 1e-9 for t in ts], vs)
    label_series = ([(t - first_ns) * 1e-9 for t in label_series[0]], label_series[1])
    t0 = float(start) if start is not None else 0.0
    t1 = float(stop) if stop is not None else max(max(ts) for ts, _ in series.values())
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
    run = Run(
        rid,
        frames,
        clock,
        sensors,
        tracks=tracks,
        meta={
            "source": str(p),
            "first_stamp_ns": int(first_ns),
            "time": time,
            "header_stamp_topics": sorted(header_topics),
        },
    )
    return Corpus(
        name=p.stem,
        sensors=sensors,
        label_sets=label_sets,
        runs=[run],
        splits={"all": [rid]},
        generator={
            "loader": "load_rosbag",
            "source": str(p),
            "time": time,
            "topics": {k: dict(v) for k, v in topics.items()},
        },
        frame_period=frame_period,
    )


# ----------------------------------------------------------------------------- own data (conf/corpus)
SPLIT_NAMES = ("train", "validation", "test")


def start_dir() -> Path:
    """The directory the command was started from: Hydra's original cwd inside a Hydra job (even
    with ``hydra.job.chdir=true``), the current directory otherwise."""
    from hydra.core.hydra_config import HydraConfig

    if HydraConfig.initialized():
        from hydra.utils import get_original_cwd

        return Path(get_original_cwd())
    return Path.cwd()


def expand_paths(paths: str | os.PathLike | Sequence[str | os.PathLike] | None, key: str) -> list[Path]:
    """Files named by one path, glob (``runs/*.csv``, ``**`` allowed) or a list of them, in order
    (each glob sorted). ``~`` and ``$VAR`` are expanded; relative paths are taken from the
    directory the command was started from (``start_dir``). A plain path must exist and a glob
    must match: else a ``ValueError`` naming ``key``."""
    items = [paths] if isinstance(paths, (str, os.PathLike)) else list(paths or [])
    if not items:
        raise ValueError(f"{key}: no file given")
    base = start_dir()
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
            raise ValueError(
                f"{key}: {p} does not exist (from {str(item)!r}; relative paths are taken from "
                f"the directory the command was started in, {base})"
            )
        else:
            out.append(p.resolve())
    return out


def _check_fractions(train_fraction: Any, validation_fraction: Any) -> tuple[float, float]:
    for key, v in (("train_fraction", train_fraction), ("validation_fraction", validation_fraction)):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"{key}: must be a number, got {v!r}")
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
                f"{cuts}{' after snapping to label boundaries' if snap else ''}); change the fractions"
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
) -> Corpus:
    """The part ``table_corpus`` and ``rosbag_corpus`` share: files -> runs (``load_one(path) -> (Run,
    frame period or None)`` with run id = the file's stem), labels from the loader or a segment file, the label check, the
    split (in time for ``path``, by file for ``files``)."""
    if (path is None) == (files is None):
        raise ValueError(
            "path / files: give exactly one (path: split each file in time; files: {train: [...], "
            "test: [...]} split by file)"
        )
    if path is not None:
        tf, vf = _check_fractions(train_fraction, validation_fraction)
        by_split = {"all": expand_paths(path, "path")}
    else:
        if not isinstance(files, Mapping):
            raise ValueError(f"files: must map split names to files, got {type(files).__name__}")
        unknown = sorted(set(files) - set(SPLIT_NAMES))
        if unknown:
            raise ValueError(f"files: unknown splits {unknown} (use {', '.join(SPLIT_NAMES)})")
        for need in ("train", "test"):
            if need not in files:
                raise ValueError(f"files: needs a {need!r} split")
        by_split = {s: expand_paths(files[s], f"files.{s}") for s in SPLIT_NAMES if s in files}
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
        seg_path = expand_paths(segments, "segments")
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
) -> Corpus:
    """A train/test(/validation) corpus from your own CSV or Parquet tables (``conf/corpus/table.yaml``).

    path: one file, a glob or a list (each file one run, cut in time: the first ``train_fraction``
    of its frames ``train``, then ``validation_fraction`` ``validation``, the rest ``test``, cuts
    snapped to label boundaries when ``snap``); or files: {train: [...], test: [...],
    validation: [...]} (globs allowed) to split by file. Relative paths: from the directory the
    command was started in.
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
    """
    if sensors is not None and sensor_prefix is not None:
        raise ValueError("sensors / sensor_prefix: give one of them")
    if (label_column is None) == (segments is None):
        raise ValueError(
            "label_column / segments: give exactly one (a column of per-row labels, or a start/end/label segment file)"
        )
    if frame_period is not None and rate_hz is not None:
        raise ValueError("frame_period / rate_hz: give at most one")
    for key, v in (("frame_period", frame_period), ("rate_hz", rate_hz)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0):
            raise ValueError(f"{key}: must be a number > 0, got {v!r}")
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
        missing = [c for c in mapping.values() if c not in header]
        if missing:
            raise ValueError(f"sensors: {p} has no columns {missing} (header has {header})")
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
    )


def rosbag_corpus(
    path: Any = None,
    files: Mapping[str, Any] | None = None,
    *,
    topics: Mapping[str, Mapping[str, str]] | None = None,
    frame_period: float = 0.1,
    time: str = "header",
    label_topic: str | None = None,
    label_field: str = "data",
    segments: str | None = None,
    segment_units: str = "time",
    fill_label: str | None = None,
    track: str = "label",
    labels: Sequence[str] | None = None,
    units: Mapping[str, str] | None = None,
    train_fraction: float = 0.6,
    validation_fraction: float = 0.0,
    snap: bool = True,
    name: str | None = None,
) -> Corpus:
    """A train/test(/validation) corpus from ROS 1 / ROS 2 bags (``conf/corpus/rosbag.yaml``; needs
    ``rosbags``). Each bag is one run (``load_rosbag``: topic -> {column: field path}, sample-and-hold
    on a ``frame_period`` clock from the first message, message times from ``header.stamp`` when
    the message has one and ``time="header"``, receive times otherwise). Labels of ``track``: a
    string topic ``label_topic`` (field ``label_field``), or a segment file as in ``table_corpus``
    (times in s from the bag's first message). path / files, labels and the split as in ``table_corpus``.
    """
    if not topics:
        raise ValueError("topics: must map at least one topic to {column: field}")
    if (label_topic is None) == (segments is None):
        raise ValueError(
            "label_topic / segments: give exactly one (a string topic of labels, or a start/end/label segment file)"
        )

    def load_one(p: Path) -> tuple[Run, float | None]:
        c = load_rosbag(
            p,
            topics,
            float(frame_period),
            label_topic=(str(label_topic), str(label_field)) if label_topic else None,
            units=units,
            run_id=p.stem,
            time=time,
        )
        run = c.runs[0]
        if "label" in run.tracks:
            run.tracks = {track: run.tracks["label"]}
        return run, c.frame_period

    gen = {
        "loader": "rosbag_corpus",
        "topics": {k: dict(v) for k, v in topics.items()},
        "time": time,
        "frame_period": float(frame_period),
        "label_topic": label_topic,
        "label_field": label_field,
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
    )
