"""ROS 1 / ROS 2 bags (sqlite3 or MCAP, optional ``rosbags`` package): ``load_rosbag`` (one run)
and ``rosbag_corpus`` (a train/test corpus of one's own bags, the target of
``conf/corpus/rosbag.yaml``)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from hmm2torch.corpora.core import Corpus, CorpusError, Run, SensorSpec, segments_from_frame_labels
from hmm2torch.corpora.io import CorpusFormatError, check_missing_policy
from hmm2torch.corpora.loaders.own_corpus import _own_corpus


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


def _check_held(
    path: Path, frames: np.ndarray, clock: np.ndarray, names: list[str], first_s: list[float], missing: str
) -> None:
    """The held frames (T, D) of a bag under the policy ``missing``: a ``CorpusFormatError``
    naming the bag, the first bad frame (index and clock time) and its column. first_s: each
    column's first message time (s)."""
    ok = np.isfinite(frames)
    if missing == "marginalise":
        ok |= np.isnan(frames)
    if ok.all():
        return
    t, c = (int(v[0]) for v in np.nonzero(~ok))
    v = float(frames[t, c])
    if not np.isnan(v):
        what = f"{v!r} is not a finite number"
    elif first_s[c] > clock[t] + 1e-9:
        what = f"no message yet (its first is at t={first_s[c]:.6g} s): a missing reading"
    else:
        what = "NaN in the message (a missing reading)"
    raise CorpusFormatError(
        f"{path}: frame {t} (t={clock[t]:.6g} s): column {names[c]!r}: {what}"
        + ("" if not np.isnan(v) else " (missing='marginalise' keeps it as NaN)")
    )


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
    missing: str = "error",
) -> Corpus:
    """A one-run corpus from a ROS 1 bag, ROS 2 bag (sqlite3 or MCAP) via ``rosbags``.

    topics: topic -> {column name: field path in the message (e.g. 'range', 'data[2]')}.
    Values are put on a frame clock of ``frame_period`` s from the first to the last message
    (or start/stop, seconds after the first message) by sample-and-hold of the latest message.
    time: ``"header"`` (default) takes a message's time from its ``header.stamp`` when it has one
    (non-zero), the bag's receive time otherwise (e.g. ``std_msgs`` types); ``"receive"`` always
    takes the receive time. Messages are ordered by that time before the hold.
    label_topic: (topic, field) of a string label stream -> track ``label`` (held likewise).
    missing: a frame before a column's first message, or a NaN value in a message, is a missing
    reading: ``"error"`` refuses it naming the bag, the frame (and its time) and the column;
    ``"marginalise"`` keeps it as NaN. An infinite value is refused under both.
    """
    check_missing_policy(missing)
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
        absent = sorted(wanted - present)
        if absent:
            raise CorpusFormatError(f"{p}: topics {absent} not in the bag (has {sorted(present)})")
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
    names = [col for _, col, _ in columns]
    _check_held(p, frames, clock, names, [min(series[col][0]) for col in names], missing)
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
    base_dir: str | os.PathLike | None = None,
    missing: str = "error",
) -> Corpus:
    """A train/test(/validation) corpus from ROS 1 / ROS 2 bags (``conf/corpus/rosbag.yaml``; needs
    ``rosbags``). Each bag is one run (``load_rosbag``: topic -> {column: field path}, sample-and-hold
    on a ``frame_period`` clock from the first message, message times from ``header.stamp`` when
    the message has one and ``time="header"``, receive times otherwise). Labels of ``track``: a
    string topic ``label_topic`` (field ``label_field``), or a segment file as in ``table_corpus``
    (times in s from the bag's first message). path / files, labels, the split and ``base_dir`` as in ``table_corpus``.
    missing: the missing-reading policy of ``load_rosbag``.
    """
    check_missing_policy(missing)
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
            missing=missing,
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
        base_dir=base_dir,
    )
