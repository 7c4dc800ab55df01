"""On-disk corpus format, atomic writing, HTK ``.lab`` export.

Layout of one corpus directory::

    manifest.json     sensors, aux columns, label sets, splits, generator settings, seed, runs
    runs/<id>.csv     (or .parquet) columns: time, <sensors...>, <aux...>
    segments.csv      run_id,track,start,end,label,start_time,end_time (frames half-open)

Writing goes to a temporary directory next to the destination which is then renamed into place
(``os.replace``), so a crash never leaves a half-written corpus under the destination name.
Reading errors raise :class:`CorpusFormatError` naming the file and (for CSV) the line. Readers
open regular files only (a FIFO or device in place of a file is refused, never waited on), parse
JSON of bounded nesting (:data:`hmm2torch.io_utils.MAX_JSON_DEPTH`) and CSV fields of at most
``csv.field_size_limit()`` characters, and refuse every reading that is not a finite number
(NaN, inf, an empty or non-numeric cell) with the file, line / row and column
(:func:`check_cells`, the one place of that policy).

The missing-reading policy ``missing``: ``"error"`` (the default) refuses a missing reading (an
empty cell, ``?``, ``NaN``, ``NA``) like any other bad cell; ``"marginalise"`` keeps a missing
*sensor* reading as NaN in ``Run.frames`` (the models marginalise it out of the emission
density) and :func:`missing_counts` says how many each run holds. ``inf`` is never a missing
reading, and a missing time stamp or auxiliary value is always an error.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import tempfile
import uuid
from pathlib import Path
from typing import Any, Collection

import numpy as np

from hmm2torch.io_utils import atomic_write_text, check_regular_file, finite_real, parse_json, short_repr
from hmm2torch.corpora.columnar import read_csv_body
from hmm2torch.corpora.core import FORMAT_VERSION, Corpus, CorpusError, Run, Segment, SensorSpec

MANIFEST = "manifest.json"
SEGMENTS = "segments.csv"
SEGMENT_COLUMNS = ["run_id", "track", "start", "end", "label", "start_time", "end_time"]
FORMATS = ("csv", "parquet")
MISSING_POLICIES = ("error", "marginalise")
MISSING_MARKERS = frozenset({"", "?", "nan", "na", "n/a", "null"})  # lower-cased, stripped


def check_missing_policy(missing: Any, key: str = "missing") -> str:
    """``missing`` when it is one of :data:`MISSING_POLICIES`; a ``ValueError`` naming ``key``
    otherwise."""
    if not isinstance(missing, str) or missing not in MISSING_POLICIES:
        raise ValueError(f"{key}: expected one of {list(MISSING_POLICIES)}, got {missing!r}")
    return missing


class CorpusFormatError(CorpusError):
    """A corpus file is malformed; the message names the file (and line)."""


# ----------------------------------------------------------------------------- CSV tables
def write_csv_table(path: Path, header: list[str], columns: np.ndarray) -> None:
    """Write a (T, C) float table with a header; floats round-trip exactly (%.17g)."""
    with open(path, "w", newline="") as fh:
        fh.write(",".join(header) + "\n")
        if columns.size:
            np.savetxt(fh, columns, delimiter=",", fmt="%.17g")


def read_csv_table(
    path: Path,
    required: list[str] | None = None,
    missing: str = "error",
    may_miss: Collection[str] | None = None,
) -> tuple[list[str], np.ndarray]:
    """Read a numeric CSV table -> (header, (T, C) float64).

    Raises CorpusFormatError naming file and line for missing columns, short/long rows, fields
    over the CSV field limit and every cell that is not a finite number (empty, non-numeric,
    NaN, inf; :func:`check_cells`). With ``missing="marginalise"`` a missing reading (a cell in
    :data:`MISSING_MARKERS` or NaN) of a column in ``may_miss`` (None: every column) is kept as
    NaN instead.
    """
    path = Path(path)
    check_missing_policy(missing)
    with open_csv(path) as fh, utf8_errors(path):
        reader = csv.reader(fh)
        with csv_errors(path, reader):
            try:
                header = next(reader)
            except StopIteration:
                raise CorpusFormatError(f"{path}:1: empty file (no header line)") from None
            header = [h.strip() for h in header]
            if len(set(header)) != len(header):
                raise CorpusFormatError(f"{path}:1: duplicate column names in header {short_names(header)}")
            absent = [c for c in (required or []) if c not in header]
            if absent:
                raise CorpusFormatError(
                    f"{path}:1: missing columns {short_names(absent)} (header has {short_names(header)})"
                )
            allowed = _allowed_missing(header, missing, may_miss)
            body = read_csv_body(path, len(header))  # low memory; None (a cell not finite...): the checks below
            if body is not None:
                return header, body
            rows: list[list[float]] = []
            for row in reader:
                if not row:
                    continue
                line_no = reader.line_num
                if len(row) != len(header):
                    raise CorpusFormatError(
                        f"{path}:{line_no}: expected {len(header)} fields, got {len(row)} (truncated or malformed row)"
                    )
                try:
                    values = [float(v) for v in row]
                except ValueError:
                    values = [_cell(path, line_no, header[i], v, allowed[i]) for i, v in enumerate(row)]
                if not all(math.isfinite(v) for v in values):
                    for i, v in enumerate(values):
                        if not math.isfinite(v) and not (allowed[i] and math.isnan(v)):
                            raise CorpusFormatError(f"{path}:{line_no}: column {header[i]!r}: {_bad_value(v)}")
                rows.append(values)
    table = np.asarray(rows, dtype=np.float64).reshape(len(rows), len(header))
    return header, table


def _allowed_missing(header: list[str], missing: str, may_miss: Collection[str] | None) -> list[bool]:
    """Per column: may a reading be missing (NaN) under the policy ``missing``."""
    if missing != "marginalise":
        return [False] * len(header)
    return [may_miss is None or h in may_miss for h in header]


def _cell(path: Path, line_no: int, column: str, text: str, may_miss: bool) -> float:
    """One CSV cell as a float (NaN for a missing reading when ``may_miss``); a
    ``CorpusFormatError`` naming file, line and column when it is not a number."""
    try:
        return float(text)
    except ValueError:
        pass
    if text.strip().lower() in MISSING_MARKERS:
        if may_miss:
            return math.nan
        what = "empty cell (a missing reading)" if not text.strip() else f"{_short(text)} (a missing reading)"
    else:
        what = f"{_short(text)} is not a number"
    raise CorpusFormatError(f"{path}:{line_no}: column {column!r}: {what}")


def _bad_value(v: float) -> str:
    return "NaN (a missing reading)" if math.isnan(v) else f"{v!r} is not a finite number"


def check_cells(
    path: str | os.PathLike,
    columns: dict[str, np.ndarray] | tuple[list[str], np.ndarray],
    first_line: int | None = 2,
    missing: str = "error",
    may_miss: Collection[str] | None = None,
    row_name: str = "row",
) -> int:
    """Refuse a table with a reading that is not a finite number: a ``CorpusFormatError``
    naming the file, the line (``first_line``: the file line of row 0, 2 for a CSV with a
    header; None: rows counted from 0, as in Parquet) and the column of the first bad cell (NaN,
    from an empty or missing cell, or inf), in file order. With ``missing="marginalise"`` NaN in
    a column of ``may_miss`` (None: every column) is a missing reading and allowed; inf never is.
    Returns the number of missing readings allowed.

    columns: name -> (T,) values, or (header, (T, C) table); row_name: the word before a row
    number without ``first_line`` ("row", or "frame" for a run in memory)."""
    check_missing_policy(missing)
    if isinstance(columns, tuple):
        header, table = columns
        cols = {h: np.asarray(table[:, i], dtype=np.float64) for i, h in enumerate(header)}
    else:
        cols = {k: np.asarray(v, dtype=np.float64).reshape(-1) for k, v in columns.items()}
    first = None
    n_missing = 0
    for name, col in cols.items():
        ok = np.isfinite(col)
        if missing == "marginalise" and (may_miss is None or name in may_miss):
            nan = np.isnan(col)
            n_missing += int(nan.sum())
            ok |= nan
        bad = np.flatnonzero(~ok)
        if bad.size and (first is None or bad[0] < first[0]):
            first = (int(bad[0]), name, float(col[bad[0]]))
    if first is None:
        return n_missing
    row, name, value = first
    where = f"{path}:{row + first_line}" if first_line is not None else f"{path}: {row_name} {row}"
    raise CorpusFormatError(f"{where}: column {name!r}: {_bad_value(value)}")


def missing_counts(corpus: Corpus) -> dict[str, int]:
    """run id -> the number of missing readings (NaN sensor readings) in its frames."""
    return {r.run_id: int(np.isnan(r.frames).sum()) for r in corpus.runs}


def check_corpus_readings(corpus: Corpus, missing: str = "error", source: str | None = None) -> dict[str, int]:
    """Every reading of an in-memory corpus (a simulated one, or one read elsewhere) under the
    policy ``missing``: a ``CorpusFormatError`` naming ``source`` (default the corpus), the run,
    the frame and the column of the first bad reading (NaN under ``"error"``; inf, NaN time
    stamps and aux values always); returns :func:`missing_counts` when it passes."""
    check_missing_policy(missing)
    where = source if source is not None else f"corpus {corpus.name!r}"
    for r in corpus.runs:
        run_where = f"{where}: run {r.run_id!r}"
        check_cells(run_where, {"time": r.time, **r.aux}, first_line=None, row_name="frame")
        check_cells(run_where, (r.sensor_names, r.frames), first_line=None, missing=missing, row_name="frame")
    return missing_counts(corpus)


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


def read_parquet_table(
    path: Path,
    required: list[str] | None = None,
    missing: str = "error",
    may_miss: Collection[str] | None = None,
) -> tuple[list[str], np.ndarray]:
    """Read a numeric Parquet table -> (header, (T, C) float64); errors name file, row and
    column. A null or NaN cell of a column in ``may_miss`` (None: every column) is a missing
    reading, kept as NaN with ``missing="marginalise"``, refused with ``"error"``."""
    check_missing_policy(missing)
    pq = _pyarrow()
    import pyarrow as pa

    path = Path(path)
    try:
        exists = path.exists()
    except OSError as exc:  # a name too long, a loop of links
        raise CorpusFormatError(f"{path}: cannot open ({exc.strerror or type(exc).__name__})") from None
    if not exists:
        raise CorpusFormatError(f"{path}: cannot open (no such file)")
    regular(path)
    try:
        table = pq.read_table(path)
    except Exception as exc:  # noqa: BLE001 - pyarrow raises ArrowInvalid / OSError / others on bad files
        raise CorpusFormatError(
            f"{path}: not a readable Parquet file (truncated or corrupt: "
            f"{str(exc).splitlines()[0] if str(exc) else type(exc).__name__})"
        ) from exc
    header = list(table.column_names)
    absent = [c for c in (required or []) if c not in header]
    if absent:
        raise CorpusFormatError(f"{path}: missing columns {short_names(absent)} (has {short_names(header)})")
    cols = []
    for name in header:
        col = table.column(name)
        if not (pa.types.is_floating(col.type) or pa.types.is_integer(col.type)):
            raise CorpusFormatError(f"{path}: column {name!r} has type {col.type}, expected a number")
        try:
            cols.append(col.to_numpy(zero_copy_only=False).astype(np.float64))
        except Exception as exc:  # noqa: BLE001 - pyarrow errors on corrupt column data
            raise CorpusFormatError(f"{path}: column {name!r} cannot be read ({exc})") from exc
    data = np.stack(cols, axis=1) if cols else np.zeros((table.num_rows, 0))
    check_cells(path, (header, data), first_line=None, missing=missing, may_miss=may_miss)
    return header, data


def read_table(
    path: Path, required: list[str] | None = None, missing: str = "error", may_miss: Collection[str] | None = None
) -> tuple[list[str], np.ndarray]:
    """Read a CSV or Parquet table by extension (``missing`` / ``may_miss`` as in
    :func:`read_csv_table`)."""
    path = Path(path)
    if path.suffix == ".parquet":
        return read_parquet_table(path, required, missing, may_miss)
    return read_csv_table(path, required, missing, may_miss)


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
        "runs": [
            {"id": r.run_id, "file": f"runs/{r.run_id}.{fmt}", "n_frames": r.n_frames, "meta": r.meta}
            for r in corpus.runs
        ],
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
    _check_json(corpus)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.tmp-", dir=dest.parent))
    os.chmod(tmp, 0o755)  # mkdtemp makes it 0700
    try:
        (tmp / "runs").mkdir()
        aux_names = [a["name"] for a in manifest["aux"]]
        header = ["time", *corpus.sensor_names, *aux_names]
        writer = write_csv_table if fmt == "csv" else write_parquet_table
        for r in corpus.runs:
            table = (
                np.column_stack([r.time, r.frames, *[r.aux[n] for n in aux_names]])
                if r.n_frames
                else np.zeros((0, len(header)))
            )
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
    raise TypeError(f"{type(obj).__module__}.{type(obj).__name__} is not JSON serialisable")


def _check_json(corpus: Corpus) -> None:
    """Every run's metadata and the generator settings can be written as JSON (checked before
    anything is written); the error names the run and the key."""

    def check(value: Any, where: str) -> None:
        try:
            json.dumps(value, default=_json_default)
        except (TypeError, ValueError) as exc:
            raise CorpusError(f"{where} cannot be written as JSON ({exc})") from None

    for r in corpus.runs:
        if not isinstance(r.meta, dict):
            raise CorpusError(f"run {r.run_id!r}: meta must be a dict, got {type(r.meta).__name__}")
        for key, value in r.meta.items():
            if not isinstance(key, str):
                raise CorpusError(f"run {r.run_id!r}: meta key {key!r} is not a string (JSON keys are strings)")
            check(value, f"run {r.run_id!r}: meta[{key!r}]")
    for key, value in corpus.generator.items():
        check(value, f"corpus {corpus.name!r}: generator[{key!r}]")
    check(corpus.label_sets, f"corpus {corpus.name!r}: label_sets")
    check(corpus.splits, f"corpus {corpus.name!r}: splits")


# ----------------------------------------------------------------------------- tensor state
def corpus_state(corpus: Corpus) -> dict[str, Any]:
    """A corpus as tensors plus plain data (for a checkpoint read with ``weights_only=True``);
    metadata goes through JSON as in the manifest. :func:`corpus_from_state` inverts it."""
    import torch

    _check_json(corpus)

    def plain(v: Any) -> Any:
        return json.loads(json.dumps(v, default=_json_default))

    return {
        "format": "hmm2torch.corpus",
        "format_version": FORMAT_VERSION,
        "name": corpus.name,
        "sensors": [s.to_dict() for s in corpus.sensors],
        "label_sets": plain(corpus.label_sets),
        "splits": plain(corpus.splits),
        "generator": plain(corpus.generator),
        "seed": corpus.seed,
        "frame_period": corpus.frame_period,
        "aux_units": dict(corpus.aux_units),
        "runs": [
            {
                "id": r.run_id,
                "frames": torch.from_numpy(np.ascontiguousarray(r.frames)),
                "time": torch.from_numpy(np.ascontiguousarray(r.time)),
                "tracks": {t: [[s.start, s.end, s.label] for s in segs] for t, segs in r.tracks.items()},
                "aux": {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in r.aux.items()},
                "aux_units": dict(r.aux_units),
                "meta": plain(r.meta),
            }
            for r in corpus.runs
        ],
    }


def corpus_from_state(state: dict[str, Any], source: str = "corpus state", missing: str = "error") -> Corpus:
    """The corpus of :func:`corpus_state`; a ``CorpusError`` naming ``source`` when an entry is
    missing, of the wrong type, or holds a reading that is not a finite number (a NaN sensor
    reading is allowed with ``missing="marginalise"``)."""
    check_missing_policy(missing)
    if not isinstance(state, dict) or state.get("format") != "hmm2torch.corpus":
        raise CorpusError(f"{source}: not a hmm2torch.corpus state")

    def array(v: Any, where: str) -> np.ndarray:
        import torch

        if not isinstance(v, torch.Tensor) or not (v.dtype.is_floating_point and not v.is_complex()):
            raise CorpusError(f"{source}: {where} must be a float tensor, got {type(v).__name__}")
        return v.detach().cpu().numpy()

    try:
        sensors = [SensorSpec.from_dict(d) for d in state["sensors"]]
        runs = []
        for i, r in enumerate(state["runs"]):
            rid = r["id"]
            if not isinstance(rid, str):
                raise CorpusError(f"{source}: runs[{i}]: 'id' must be a string")
            frames, time = array(r["frames"], f"run {rid!r} frames"), array(r["time"], f"run {rid!r} time")
            aux = {str(k): array(v, f"run {rid!r} aux {k!r}") for k, v in r["aux"].items()}
            check_cells(f"{source}: run {rid!r}", {"time": time, **aux}, None)
            if frames.ndim == 2:
                check_cells(f"{source}: run {rid!r}", ([s.name for s in sensors], frames), None, missing=missing)
            tracks = {
                str(t): [Segment(_index(a), _index(b), str(c)) for a, b, c in segs] for t, segs in r["tracks"].items()
            }
            runs.append(
                Run(
                    rid,
                    frames,
                    time,
                    list(sensors),
                    tracks=tracks,
                    aux=aux,
                    aux_units=dict(r["aux_units"]),
                    meta=dict(r["meta"]),
                )
            )
        return Corpus(
            name=str(state["name"]),
            sensors=sensors,
            label_sets=dict(state["label_sets"]),
            runs=runs,
            splits=dict(state["splits"]),
            generator=dict(state["generator"]),
            seed=state["seed"],
            frame_period=state["frame_period"],
            aux_units=dict(state["aux_units"]),
        )
    except KeyError as exc:
        raise CorpusError(f"{source}: the corpus state lacks {exc.args[0]!r}") from None
    except CorpusError as exc:
        raise CorpusError(str(exc) if str(exc).startswith(source) else f"{source}: {exc}") from None
    except (TypeError, ValueError, AttributeError) as exc:
        raise CorpusError(f"{source}: malformed corpus state ({type(exc).__name__}: {exc})") from None


def _index(v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
        raise CorpusError(f"segment bound {v!r} is not an integer")
    return int(v)


def _segment_times(run: Run, seg: Segment, frame_period: float | None) -> tuple[float, float]:
    if run.n_frames == 0:
        return 0.0, 0.0
    dt = frame_period or (float(np.median(np.diff(run.time))) if run.n_frames > 1 else 0.0)
    t0 = float(run.time[min(seg.start, run.n_frames - 1)])
    t1 = float(run.time[seg.end - 1]) + dt if seg.end >= 1 else t0
    return t0, t1


# ----------------------------------------------------------------------------- reading
def _type_name(v: Any) -> str:
    return (
        "null"
        if v is None
        else {
            dict: "an object",
            list: "a list",
            str: "a string",
            bool: "a boolean",
            int: "a number",
            float: "a number",
        }.get(type(v), type(v).__name__)
    )


def check_manifest(manifest: Any, mpath: Path) -> dict[str, Any]:
    """The manifest's shape and types; a ``CorpusFormatError`` naming the file and the key (and
    the run entry) that is wrong."""

    def bad(where: str, expected: str, v: Any) -> CorpusFormatError:
        return CorpusFormatError(f"{mpath}: {where} must be {expected}, got {_type_name(v)}")

    if not isinstance(manifest, dict):
        raise bad("the top level", "a JSON object", manifest)
    for key in ("format_version", "name", "sensors", "label_sets", "runs"):
        if key not in manifest:
            raise CorpusFormatError(f"{mpath}: missing key {key!r}")
    if manifest["format_version"] != FORMAT_VERSION:
        raise CorpusFormatError(
            f"{mpath}: format_version {manifest['format_version']!r} not supported ({FORMAT_VERSION})"
        )
    if not isinstance(manifest["name"], str):
        raise bad("'name'", "a string", manifest["name"])
    if not isinstance(manifest["sensors"], list):
        raise bad("'sensors'", "a list", manifest["sensors"])
    for i, d in enumerate(manifest["sensors"]):
        if not isinstance(d, dict):
            raise bad(f"sensors[{i}]", "an object", d)
    ls = manifest["label_sets"]
    if not isinstance(ls, dict):
        raise bad("'label_sets'", "an object (track -> labels)", ls)
    for t, labels in ls.items():
        if not isinstance(labels, list) or not all(isinstance(x, str) for x in labels):
            raise bad(f"label_sets[{t!r}]", "a list of strings", labels)
    for key, kind, expected in (
        ("aux", list, "a list"),
        ("splits", dict, "an object"),
        ("generator", dict, "an object"),
    ):
        if key in manifest and not isinstance(manifest[key], kind):
            raise bad(f"{key!r}", expected, manifest[key])
    for i, a in enumerate(manifest.get("aux", [])):
        if not isinstance(a, dict) or not isinstance(a.get("name"), str):
            raise CorpusFormatError(f"{mpath}: aux[{i}] must be an object with a string 'name'")
    for split, ids in manifest.get("splits", {}).items():
        if not isinstance(ids, list) or not all(isinstance(x, str) for x in ids):
            raise bad(f"splits[{split!r}]", "a list of run ids", ids)
    fp = manifest.get("frame_period")
    if fp is not None and (isinstance(fp, bool) or not isinstance(fp, (int, float))):
        raise bad("'frame_period'", "a number or null", fp)
    seed = manifest.get("seed")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
        raise bad("'seed'", "an integer or null", seed)
    if not isinstance(manifest["runs"], list):
        raise bad("'runs'", "a list", manifest["runs"])
    for i, entry in enumerate(manifest["runs"]):
        if not isinstance(entry, dict):
            raise bad(f"runs[{i}]", "an object", entry)
        rid = entry.get("id")
        where = f"runs[{i}]" + (f" (run {rid!r})" if isinstance(rid, str) else "")
        for key in ("id", "file"):
            if key not in entry:
                raise CorpusFormatError(f"{mpath}: {where}: missing key {key!r}")
            if not isinstance(entry[key], str) or not entry[key]:
                raise bad(f"{where}: {key!r}", "a non-empty string", entry[key])
        n = entry.get("n_frames")
        if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 0):
            raise bad(f"{where}: 'n_frames'", "a non-negative integer", n)
        if "meta" in entry and not isinstance(entry["meta"], dict):
            raise bad(f"{where}: 'meta'", "an object", entry["meta"])
    return manifest


def read_manifest(path: str | os.PathLike) -> dict[str, Any]:
    mpath = Path(path) / MANIFEST
    if mpath.exists():
        regular(mpath)
    try:
        with open(mpath, encoding="utf-8") as fh:
            text = fh.read()
    except OSError as exc:
        raise CorpusFormatError(f"{mpath}: cannot open ({exc.strerror})") from exc
    except UnicodeDecodeError as exc:
        raise not_utf8(mpath, exc) from None
    try:
        manifest = parse_json(text, str(mpath))
    except ValueError as exc:
        raise CorpusFormatError(str(exc)) from None
    return check_manifest(manifest, mpath)


def read_corpus(path: str | os.PathLike, on_error=None, missing: str = "error") -> Corpus:
    """Read a corpus directory written by :func:`write_corpus`.

    Every failure is a :class:`CorpusFormatError` naming the file (and line, run or key).
    missing: ``"error"`` refuses a missing sensor reading (empty, ``?``, NaN) with file, line and
    column; ``"marginalise"`` keeps it as NaN (:func:`missing_counts`). A missing time stamp or
    aux value and inf are refused under both.
    ``on_error(run_id, error)``: when given, a run whose file cannot be read is reported to it
    and left out (with its segments and split entries) instead of failing the whole corpus.
    """
    check_missing_policy(missing)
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
    skipped: set[str] = set()
    for entry in manifest["runs"]:
        try:
            runs.append(
                _read_run(
                    root,
                    entry,
                    required,
                    sensors,
                    sensor_names,
                    aux_names,
                    aux_units,
                    tracks.pop(entry["id"], {}),
                    missing,
                )
            )
            _check_run_segments(root / SEGMENTS, runs[-1], manifest["label_sets"])
        except CorpusFormatError as exc:
            if on_error is None:
                raise
            on_error(entry["id"], exc)
            skipped.add(entry["id"])
    if tracks:
        unknown = sorted(set(tracks) - skipped)
        if unknown:
            raise CorpusFormatError(f"{root / SEGMENTS}: segments for unknown runs {short_names(unknown, 5)}")
    splits = {k: [i for i in v if i not in skipped] for k, v in manifest.get("splits", {}).items()}
    try:
        return Corpus(
            name=manifest["name"],
            sensors=sensors,
            label_sets=manifest["label_sets"],
            runs=runs,
            splits=splits,
            generator=manifest.get("generator", {}),
            seed=manifest.get("seed"),
            frame_period=manifest.get("frame_period"),
            aux_units=aux_units,
        )
    except CorpusError as exc:
        raise CorpusFormatError(f"{mpath}: {exc}") from exc


def _read_run(
    root: Path,
    entry: dict,
    required: list[str],
    sensors: list[SensorSpec],
    sensor_names: list[str],
    aux_names: list[str],
    aux_units: dict[str, str],
    tracks: dict,
    missing: str = "error",
) -> Run:
    run_path = root / entry["file"]
    header, table = read_table(run_path, required, missing, may_miss=set(sensor_names))
    n = table.shape[0]
    if "n_frames" in entry and entry["n_frames"] != n:
        raise CorpusFormatError(f"{run_path}: {n} frames but manifest says {entry['n_frames']} (truncated?)")
    idx = {h: i for i, h in enumerate(header)}
    try:
        return Run(
            run_id=entry["id"],
            frames=table[:, [idx[s] for s in sensor_names]],
            time=table[:, idx["time"]],
            sensors=list(sensors),
            tracks=tracks,
            aux={a: table[:, idx[a]] for a in aux_names},
            aux_units=dict(aux_units),
            meta=entry.get("meta", {}),
        )
    except CorpusError as exc:
        raise CorpusFormatError(f"{run_path}: {exc}") from exc


def _check_run_segments(path: Path, run: Run, label_sets: dict[str, list[str]]) -> None:
    """The segments read for ``run`` lie inside its frames, on tracks of ``label_sets`` and with
    labels of their track (a ``CorpusFormatError`` naming ``path`` and the run otherwise)."""
    for track, segs in run.tracks.items():
        if track not in label_sets:
            raise CorpusFormatError(
                f"{path}: run {run.run_id!r}: track {_short(track)} is not in the manifest's label_sets "
                f"{short_names(list(label_sets), 5)}"
            )
        allowed = set(label_sets[track])
        for seg in segs:
            if not 0 <= seg.start < seg.end <= run.n_frames:
                raise CorpusFormatError(
                    f"{path}: run {run.run_id!r}, track {track!r}: segment [{seg.start}, {seg.end}) is not inside "
                    f"the run's {run.n_frames} frames"
                )
            if seg.label not in allowed:
                raise CorpusFormatError(
                    f"{path}: run {run.run_id!r}, track {track!r}: label {_short(seg.label)} is not in the "
                    f"track's label set {short_names(sorted(allowed), 10)}"
                )


def open_csv(path: Path):
    """Open a UTF-8 CSV file for reading, a ``CorpusFormatError`` naming the file if it can't be
    (read it inside :func:`utf8_errors` to have bad bytes reported with file and line)."""
    try:
        if Path(path).is_dir():
            raise CorpusFormatError(f"{path}: is a directory, expected a file")
        if Path(path).exists():
            regular(path)
        return open(path, newline="", encoding="utf-8")
    except OSError as exc:
        raise CorpusFormatError(f"{path}: cannot open ({exc.strerror or type(exc).__name__})") from exc


def regular(path: str | os.PathLike) -> Path:
    """``path`` when it is a regular file; a ``CorpusFormatError`` naming it when it is a FIFO,
    socket or device (reading one could block forever) or cannot be examined."""
    try:
        check_regular_file(path)
    except ValueError as exc:
        raise CorpusFormatError(str(exc)) from None
    return Path(path)


def not_utf8(path: Path, exc: UnicodeDecodeError | None = None) -> CorpusFormatError:
    """A ``CorpusFormatError`` naming the file, line and byte offset of the first bytes that are
    not UTF-8."""
    try:
        raw = Path(path).read_bytes()
        raw.decode("utf-8")
        where, detail = "", str(exc) if exc is not None else "decoding failed"
    except UnicodeDecodeError as e:
        line = raw.count(b"\n", 0, e.start) + 1
        where, detail = f":{line}", f"byte {raw[e.start]:#04x} at offset {e.start} is not UTF-8"
    except OSError as e:
        where, detail = "", f"cannot read ({e.strerror})"
    return CorpusFormatError(f"{path}{where}: not a UTF-8 text file ({detail})")


class utf8_errors:
    """Context manager: a ``UnicodeDecodeError`` inside becomes :func:`not_utf8` of ``path``, and
    a ``csv.Error`` (a field over ``csv.field_size_limit()``, a NUL byte) a ``CorpusFormatError``
    naming the file (use :class:`csv_errors` around the reader to have the line too)."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __enter__(self) -> None:
        return None

    def __exit__(self, kind, exc, tb) -> bool:
        if kind is not None and issubclass(kind, UnicodeDecodeError):
            raise not_utf8(self.path, exc) from None
        if kind is not None and issubclass(kind, csv.Error):
            raise CorpusFormatError(f"{self.path}: malformed CSV ({exc})") from None
        return False


class csv_errors:
    """Context manager around a ``csv.reader``: a ``csv.Error`` inside becomes a
    ``CorpusFormatError`` naming the file and the reader's line."""

    def __init__(self, path: Path, reader: Any) -> None:
        self.path, self.reader = path, reader

    def __enter__(self) -> None:
        return None

    def __exit__(self, kind, exc, tb) -> bool:
        if kind is not None and issubclass(kind, csv.Error):
            line = max(1, int(getattr(self.reader, "line_num", 0)))
            raise CorpusFormatError(f"{self.path}:{line}: malformed CSV ({exc})") from None
        return False


def _read_segments(path: Path) -> dict[str, dict[str, list[Segment]]]:
    out: dict[str, dict[str, list[Segment]]] = {}
    with open_csv(path) as fh, utf8_errors(path):
        reader = csv.reader(fh)
        with csv_errors(path, reader):
            return _segment_rows(path, reader, out)


def _segment_rows(path: Path, reader: Any, out: dict[str, dict[str, list[Segment]]]):
    header = next(reader, None)
    if header is None:
        raise CorpusFormatError(f"{path}:1: empty file (no header line)")
    missing = [c for c in SEGMENT_COLUMNS[:5] if c not in header]
    if missing:
        raise CorpusFormatError(f"{path}:1: missing columns {missing}")
    idx = {h: i for i, h in enumerate(header)}
    for row in reader:
        if not row:
            continue
        line_no = reader.line_num
        if len(row) != len(header):
            raise CorpusFormatError(f"{path}:{line_no}: expected {len(header)} fields, got {len(row)}")
        try:
            start, end = int(row[idx["start"]]), int(row[idx["end"]])
        except ValueError:
            raise CorpusFormatError(
                f"{path}:{line_no}: start/end must be integers, got "
                f"{_short(row[idx['start']])}, {_short(row[idx['end']])}"
            ) from None
        out.setdefault(row[idx["run_id"]], {}).setdefault(row[idx["track"]], []).append(
            Segment(start, end, row[idx["label"]])
        )
    return out


def short_names(names: list[str], n: int = 20) -> str:
    """A list of column names for a message: each cut to about 40 characters, at most ``n`` of them."""
    shown = [_short(str(x)) for x in names[:n]]
    return "[" + ", ".join(shown) + (f", ... ({len(names)} columns)" if len(names) > n else "") + "]"


def _short(text: str, n: int = 40) -> str:
    """``repr(text)``, cut to about ``n`` characters (error messages stay short)."""
    r = repr(text)
    return r if len(r) <= n else r[: n - 5] + "...'" + f" ({len(text)} characters)"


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
        atomic_write_text(p, "\n".join(lines) + "\n")
        written.append(p)
    return written


def read_htk_labels(path: str | os.PathLike, frame_period: float) -> list[Segment]:
    """Read an HTK ``.lab`` file back into frame segments (times divided by ``frame_period``, in
    seconds, a finite number > 0)."""
    if not (finite_real(frame_period) and frame_period > 0 and math.isfinite(frame_period * 1e7)):
        raise ValueError(f"frame_period: expected a finite number of seconds > 0, got {short_repr(frame_period)}")
    segs = []
    p = Path(path)
    try:
        if p.exists():
            regular(p)
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise CorpusFormatError(f"{p}: cannot open ({exc.strerror})") from exc
    except UnicodeDecodeError as exc:
        raise not_utf8(p, exc) from None
    for line_no, line in enumerate(text.splitlines(), start=1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) < 3:
            raise CorpusFormatError(f"{p}:{line_no}: expected 'start end label', got {_short(line)}")
        try:
            t0, t1 = int(parts[0]), int(parts[1])
        except ValueError:
            raise CorpusFormatError(f"{p}:{line_no}: start/end must be integers") from None
        if not 0 <= t0 <= t1:
            raise CorpusFormatError(f"{p}:{line_no}: expected 0 <= start <= end, got start {t0}, end {t1}")
        try:
            f0, f1 = round(t0 / (frame_period * 1e7)), round(t1 / (frame_period * 1e7))
        except OverflowError:
            raise CorpusFormatError(f"{p}:{line_no}: start/end beyond any frame index") from None
        segs.append(Segment(f0, f1, parts[2]))
    return segs
