"""Corpus data model: runs of multi-sensor frames with label tracks.

A :class:`Run` holds ``frames (T, D)`` (one column per :class:`SensorSpec`), time stamps
``time (T,)``, auxiliary per-frame columns (true pose, travelled distance, ...) and one or more
label tracks. A track is a list of non-overlapping :class:`Segment` objects (half-open frame
intervals ``[start, end)``) that should cover the run. A :class:`Corpus` groups runs with their
sensor list, label sets per track, splits and the generator settings that made it.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Iterable, Sequence

import numpy as np

FORMAT_VERSION = 1


class CorpusError(ValueError):
    """Bad corpus content or arguments (a ``ValueError``)."""


@dataclass(frozen=True)
class SensorSpec:
    """One sensor column: name, unit and valid range ``[low, high]`` (None = unbounded).

    ``angle_deg`` is the mounting direction for ring sensors (counter-clockwise from the
    heading, 0 = forward), None otherwise. ``no_echo`` is the reading a range sensor reports when
    it gets no echo (its maximum range), None for other sensors.
    """

    name: str
    unit: str
    low: float | None = None
    high: float | None = None
    angle_deg: float | None = None
    no_echo: float | None = None

    def __post_init__(self) -> None:
        for key in ("name", "unit"):
            if not isinstance(getattr(self, key), str):
                raise CorpusError(f"sensor {self.name!r}: {key!r} must be a string, got {getattr(self, key)!r}")
        for key in ("low", "high", "angle_deg", "no_echo"):
            v = getattr(self, key)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer))):
                raise CorpusError(f"sensor {self.name!r}: {key!r} must be a number or None, got {v!r}")
            try:
                if v is not None and math.isnan(float(v)):
                    raise CorpusError(f"sensor {self.name!r}: {key!r} is NaN")
            except OverflowError:
                raise CorpusError(f"sensor {self.name!r}: {key!r} is beyond the float range") from None
        if self.low is not None and self.high is not None and self.low > self.high:
            raise CorpusError(f"sensor {self.name!r}: low {self.low!r} > high {self.high!r}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(d: dict[str, Any]) -> "SensorSpec":
        if not isinstance(d, dict):
            raise CorpusError(f"sensor entry {d!r}: expected a dict, got {type(d).__name__}")
        unknown = set(d) - {f.name for f in dataclasses.fields(SensorSpec)}
        if unknown or "name" not in d or "unit" not in d:
            raise CorpusError(f"sensor entry {d!r}: needs 'name' and 'unit', unknown keys {sorted(unknown)}")
        for key in ("name", "unit"):
            if not isinstance(d[key], str):
                raise CorpusError(f"sensor entry {d!r}: {key!r} must be a string")
        for key in ("low", "high", "angle_deg", "no_echo"):
            v = d.get(key)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))):
                raise CorpusError(f"sensor entry {d!r}: {key!r} must be a number or null")
        return SensorSpec(**d)


def side_sensor_indices(sensors: Sequence[SensorSpec], side: str, neighbours: int = 1) -> list[int]:
    """Indices of the sensor perpendicular to ``side`` ('left' = +90 deg, 'right' = -90 deg) and its
    ``neighbours`` closest neighbours on each side, ordered front to back."""
    if side not in ("left", "right"):
        raise ValueError(f"side: must be 'left' or 'right', got {side!r}")
    target = 90.0 if side == "left" else -90.0
    ring = [(i, (s.angle_deg + 180.0) % 360.0 - 180.0) for i, s in enumerate(sensors) if s.angle_deg is not None]
    if len(ring) < 2 * neighbours + 1:
        raise ValueError(f"sensors: need {2 * neighbours + 1} sensors with angle_deg, have {len(ring)}")
    ring.sort(key=lambda ia: abs(((ia[1] - target) + 180.0) % 360.0 - 180.0))
    chosen = ring[: 2 * neighbours + 1]
    chosen.sort(key=lambda ia: abs(ia[1]))
    return [i for i, _ in chosen]


@dataclass(frozen=True)
class Segment:
    """A labelled half-open frame interval ``[start, end)``."""

    start: int
    end: int
    label: str

    @property
    def length(self) -> int:
        return self.end - self.start


@dataclass
class Run:
    """One recording.

    frames: (T, D) float64, columns as in ``sensors``.
    time: (T,) float64 seconds, increasing.
    aux: name -> (T,) float64 extra per-frame columns (e.g. ``x``, ``y``, ``heading``, ``distance``).
    tracks: track name -> segments (sorted, non-overlapping, ideally covering ``[0, T)``).
    """

    run_id: str
    frames: np.ndarray
    time: np.ndarray
    sensors: list[SensorSpec]
    tracks: dict[str, list[Segment]] = field(default_factory=dict)
    aux: dict[str, np.ndarray] = field(default_factory=dict)
    aux_units: dict[str, str] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.frames = np.asarray(self.frames, dtype=np.float64)
        self.time = np.asarray(self.time, dtype=np.float64)
        if self.frames.ndim != 2:
            raise CorpusError(f"run {self.run_id!r}: frames must be (T, D), got shape {self.frames.shape}")
        n_frames, n_dims = self.frames.shape
        if n_dims != len(self.sensors):
            raise CorpusError(f"run {self.run_id!r}: frames have {n_dims} columns but {len(self.sensors)} sensors")
        if self.time.shape != (n_frames,):
            raise CorpusError(f"run {self.run_id!r}: time must be ({n_frames},), got {self.time.shape}")
        for name, values in list(self.aux.items()):
            arr = np.asarray(values, dtype=np.float64)
            if arr.shape != (n_frames,):
                raise CorpusError(f"run {self.run_id!r}: aux column {name!r} must be ({n_frames},), got {arr.shape}")
            self.aux[name] = arr

    @property
    def n_frames(self) -> int:
        return int(self.frames.shape[0])

    @property
    def sensor_names(self) -> list[str]:
        return [s.name for s in self.sensors]

    def column(self, name: str) -> np.ndarray:
        """(T,) values of a sensor or aux column by name."""
        if name in self.aux:
            return self.aux[name]
        names = self.sensor_names
        if name not in names:
            raise CorpusError(f"run {self.run_id!r}: no column {name!r} (sensors {names}, aux {sorted(self.aux)})")
        return self.frames[:, names.index(name)]

    def frame_labels(self, track: str, fill: str = "") -> np.ndarray:
        """(T,) object array of the label of every frame in ``track`` (``fill`` where uncovered)."""
        if track not in self.tracks:
            raise CorpusError(f"run {self.run_id!r}: no label track {track!r} (has {sorted(self.tracks)})")
        out = np.full(self.n_frames, fill, dtype=object)
        for seg in self.tracks[track]:
            out[seg.start : seg.end] = seg.label
        return out


@dataclass
class Corpus:
    """Runs plus shared metadata.

    label_sets: track -> allowed labels. splits: split name -> run ids.
    generator: how the corpus was made (target, settings); seed: the master seed (or None).
    """

    name: str
    sensors: list[SensorSpec]
    label_sets: dict[str, list[str]]
    runs: list[Run]
    splits: dict[str, list[str]] = field(default_factory=dict)
    generator: dict[str, Any] = field(default_factory=dict)
    seed: int | None = None
    frame_period: float | None = None
    aux_units: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        ids = [r.run_id for r in self.runs]
        if len(set(ids)) != len(ids):
            dup = sorted({i for i in ids if ids.count(i) > 1})
            raise CorpusError(f"corpus {self.name!r}: duplicate run ids {dup}")
        for r in self.runs:
            if r.sensor_names != self.sensor_names:
                raise CorpusError(
                    f"corpus {self.name!r}: run {r.run_id!r} sensors {r.sensor_names} differ from corpus sensors"
                )
        for split, members in self.splits.items():
            missing = sorted(set(members) - set(ids))
            if missing:
                raise CorpusError(f"corpus {self.name!r}: split {split!r} names unknown runs {missing[:5]}")

    @property
    def sensor_names(self) -> list[str]:
        return [s.name for s in self.sensors]

    def run(self, run_id: str) -> Run:
        for r in self.runs:
            if r.run_id == run_id:
                return r
        raise CorpusError(f"corpus {self.name!r}: no run {run_id!r}")

    def split_runs(self, split: str | None) -> list[Run]:
        """Runs of a split in split order (all runs when ``split`` is None)."""
        if split is None:
            return list(self.runs)
        if split not in self.splits:
            raise CorpusError(f"corpus {self.name!r}: no split {split!r} (has {sorted(self.splits)})")
        by_id = {r.run_id: r for r in self.runs}
        return [by_id[i] for i in self.splits[split]]


def segments_from_frame_labels(labels: Sequence[str] | np.ndarray) -> list[Segment]:
    """Run-length encode a (T,) sequence of labels into covering segments."""
    labels = list(labels)
    segments: list[Segment] = []
    start = 0
    for t in range(1, len(labels) + 1):
        if t == len(labels) or labels[t] != labels[start]:
            segments.append(Segment(start, t, str(labels[start])))
            start = t
    return segments


def fill_track(intervals: Iterable[tuple[int, int, str]], n_frames: int, background: str) -> list[Segment]:
    """Covering segments from sorted, non-overlapping ``(start, end, label)`` intervals.

    Gaps are filled with ``background``; adjacent equal labels are merged.
    """
    out: list[Segment] = []
    pos = 0
    for start, end, label in sorted(intervals):
        start, end = max(int(start), pos), min(int(end), n_frames)
        if end <= start:
            continue
        if start > pos:
            out.append(Segment(pos, start, background))
        out.append(Segment(start, end, label))
        pos = end
    if pos < n_frames:
        out.append(Segment(pos, n_frames, background))
    merged: list[Segment] = []
    for seg in out:
        if merged and merged[-1].label == seg.label and merged[-1].end == seg.start:
            merged[-1] = Segment(merged[-1].start, seg.end, seg.label)
        else:
            merged.append(seg)
    return merged
