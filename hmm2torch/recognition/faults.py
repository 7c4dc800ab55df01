"""Fault-aware places: beside each place model, models of the same place under each sensor fault
seen in training, decoded as (place, sensor state) pairs; and a streaming fault alarm.

The pair is one label, ``fault_label(place, kind, sensor)`` = ``"<place>.fault.<kind>.<sensor>"``
(``place`` alone when the sensors work), a valid grammar name, so that the existing machinery
trains and decodes the pairs unchanged: :func:`with_fault_places` relabels a corpus track from
the fault truth of each run (``Run.meta["faults"]``, written by :mod:`hmm2torch.sim.faults`),
the recognition job trains one model per pair label on its segments, and :func:`fault_grammar`
lets the grammar take every place in any sensor state seen in training. Event faults only
(``stuck``, ``drift``, ``dead``, the wheel faults): dropouts are missing readings (marginalised)
and spikes single outliers (robust emissions), not sensor states.

:class:`FaultAlarm` watches an online detector (``hmm2torch.deploy.host.OnlineDetector``: its
current best hypothesis) or a stream of decoded segments and raises an :class:`Alarm` (fault
class, sensor, onset frame and time) once a fault state has lasted ``min_frames`` frames.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
from typing import Any, Iterable, NamedTuple, Sequence

from ..corpora.core import Corpus, Run, Segment

__all__ = [
    "EVENT_FAULTS",
    "FAULT_SEP",
    "Alarm",
    "FaultAlarm",
    "fault_classes",
    "fault_grammar",
    "fault_label",
    "fault_states",
    "split_fault_label",
    "with_fault_places",
]

EVENT_FAULTS = ("stuck", "drift", "dead", "wheel_stuck", "wheel_broken")
FAULT_SEP = ".fault."
_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def fault_label(place: str, kind: str | None = None, sensor: str | None = None) -> str:
    """The pair label of ``place`` with ``sensor`` in fault ``kind`` (``place`` when ``kind`` is None)."""
    if kind is None:
        return str(place)
    for key, v in (("kind", kind), ("sensor", sensor)):
        if not isinstance(v, str) or not _NAME.match(v):
            raise ValueError(f"{key}: {v!r} cannot be part of a label (letters, digits, _; not first a digit)")
    return f"{place}{FAULT_SEP}{kind}.{sensor}"


def split_fault_label(label: str) -> tuple[str, str | None, str | None]:
    """``(place, kind, sensor)`` of a pair label (kind and sensor None: the sensors work)."""
    place, sep, rest = str(label).partition(FAULT_SEP)
    if not sep:
        return place, None, None
    kind, _, sensor = rest.partition(".")
    return place, kind, sensor


def fault_states(run: Run, kinds: Sequence[str] = EVENT_FAULTS) -> list[tuple[str, str] | None]:
    """(T,) the sensor state of every frame from the run's fault truth: ``(kind, sensor)`` of the
    fault of ``kinds`` active there (the latest started when several are), None when none is."""
    states: list[tuple[str, str] | None] = [None] * run.n_frames
    faults = [f for f in run.meta.get("faults", []) if f.get("kind") in kinds]
    for f in sorted(faults, key=lambda f: int(f["start"])):
        a, b = max(0, int(f["start"])), min(run.n_frames, int(f["end"]))
        for t in range(a, b):
            states[t] = (str(f["kind"]), str(f["sensor"]))
    return states


def _relabel_run(run: Run, track: str, kinds: Sequence[str], min_frames: int) -> list[Segment]:
    states = fault_states(run, kinds)
    out: list[Segment] = []
    for seg in run.tracks[track]:
        t = seg.start
        while t < seg.end:
            s, e = states[t], t + 1
            while e < seg.end and states[e] == s:
                e += 1
            label = seg.label if s is None else fault_label(seg.label, *s)
            if s is not None and e - t < min_frames:  # too short to model: the place's own label
                label = seg.label
            if out and out[-1].label == label and out[-1].end == t:
                out[-1] = Segment(out[-1].start, e, label)
            else:
                out.append(Segment(t, e, label))
            t = e
    return out


def with_fault_places(
    corpus: Corpus,
    track: str,
    kinds: Sequence[str] = EVENT_FAULTS,
    min_frames: int = 1,
    train_split: str = "train",
) -> Corpus:
    """A copy of ``corpus`` whose ``track`` labels are (place, sensor state) pairs from each run's
    fault truth: a place segment is cut where a fault of ``kinds`` starts or ends, and its faulty
    part labelled :func:`fault_label`. Fault parts shorter than ``min_frames`` keep the place's
    label. The track's label set: its places, then the pair labels found in ``train_split``, in
    order of appearance (pairs only in other runs are there too, after them: the test truth)."""
    if isinstance(min_frames, bool) or not isinstance(min_frames, int) or min_frames < 1:
        raise ValueError(f"min_frames: expected a positive integer, got {min_frames!r}")
    unknown = sorted(set(kinds) - set(EVENT_FAULTS))
    if unknown:
        raise ValueError(f"kinds: {unknown} are not event faults {list(EVENT_FAULTS)}")
    if track not in corpus.label_sets:
        raise ValueError(f"track: the corpus has no label track {track!r} (has {sorted(corpus.label_sets)})")
    runs = []
    for r in corpus.runs:
        if track not in r.tracks:
            raise ValueError(f"track: run {r.run_id!r} has no label track {track!r}")
        runs.append(
            Run(
                r.run_id,
                r.frames,
                r.time,
                list(r.sensors),
                tracks={**r.tracks, track: _relabel_run(r, track, kinds, min_frames)},
                aux=dict(r.aux),
                aux_units=dict(r.aux_units),
                meta=dict(r.meta),
            )
        )
    labels = list(corpus.label_sets[track])
    train_ids = set(corpus.splits.get(train_split, [])) if train_split in corpus.splits else None
    for only_train in (True, False):
        for r in runs:
            if only_train and train_ids is not None and r.run_id not in train_ids:
                continue
            for s in r.tracks[track]:
                if s.label not in labels:
                    labels.append(s.label)
    return Corpus(
        corpus.name,
        list(corpus.sensors),
        {**corpus.label_sets, track: labels},
        runs,
        splits={k: list(v) for k, v in corpus.splits.items()},
        generator={
            **corpus.generator,
            "fault_places": {"track": track, "kinds": list(kinds), "min_frames": min_frames},
        },
        seed=corpus.seed,
        frame_period=corpus.frame_period,
        aux_units=dict(corpus.aux_units),
    )


def fault_classes(corpus: Corpus, track: str, split: str | None = "train") -> dict[str, list[tuple[str, str]]]:
    """place -> the (kind, sensor) states it was seen in on ``track`` of ``split`` (a relabelled
    corpus of :func:`with_fault_places`), in order of appearance."""
    out: dict[str, list[tuple[str, str]]] = {}
    for r in corpus.split_runs(split):
        for s in r.tracks[track]:
            place, kind, sensor = split_fault_label(s.label)
            states = out.setdefault(place, [])
            if kind is not None and (kind, sensor) not in states:
                states.append((kind, sensor))
    return out


def fault_grammar(text: str, classes: dict[str, Sequence[tuple[str, str]]]) -> str:
    """The grammar ``text`` with every place name of ``classes`` replaced by that place in each
    of its sensor states, a fault starting or ending inside it included: ``(place | F | place F |
    F place | ...)`` for each fault label F of the place; places without fault states stay."""
    for place, states in classes.items():
        if not states:
            continue
        faulty = [fault_label(place, k, s) for k, s in states]
        alts = " | ".join([place, *(alt for f in faulty for alt in (f, f"{place} {f}", f"{f} {place}"))])
        text = re.sub(rf"(?<![A-Za-z0-9_.+\-]){re.escape(place)}(?![A-Za-z0-9_.+\-])", f"({alts})", text)
    return text


class Alarm(NamedTuple):
    """A sensor fault raised online: fault ``kind`` of ``sensor`` since frame ``onset`` (its
    time ``onset_time`` in s, None without a frame period), raised when frame ``raised_at`` came."""

    kind: str
    sensor: str
    onset: int
    onset_time: float | None
    raised_at: int

    @property
    def delay(self) -> int:
        """Frames from the onset to the alarm (>= ``min_frames - 1``)."""
        return self.raised_at - self.onset


@dataclass
class FaultAlarm:
    """A streaming fault alarm over decoded (place, sensor state) labels.

    ``min_frames``: an alarm is raised once a fault state has been decided for that many
    consecutive frames (fewer: a blip, no alarm); it is latched per (kind, sensor) until the
    sensor is decided working again for ``min_frames`` frames, and a run of a fault already
    alarmed never alarms again. ``frame_period`` (s) gives the onset times. Feed it with
    :meth:`watch` (an online detector, after each push: its current best hypothesis, so the
    alarm waits neither for the faulty segment to end nor for the paths to merge) or
    :meth:`segments` (decoded segments ``(label, start, end)``, offline)."""

    min_frames: int = 5
    frame_period: float | None = None

    def __post_init__(self) -> None:
        if isinstance(self.min_frames, bool) or not isinstance(self.min_frames, int) or self.min_frames < 1:
            raise ValueError(f"min_frames: expected a positive integer, got {self.min_frames!r}")
        self.reset()

    def reset(self) -> None:
        """Forget the run: no alarm active."""
        self.active: dict[tuple[str, str], int] = {}  # (kind, sensor) -> onset frame
        self.covered: dict[tuple[str, str], int] = {}  # (kind, sensor) -> last frame of its alarmed run
        self.alarms: list[Alarm] = []

    def _run(self, label: str, start: int, end: int, now: int) -> list[Alarm]:
        """Decided frames ``[start, end)`` of one label (``end`` - ``start`` grows while open)."""
        _, kind, sensor = split_fault_label(label)
        return self._state(None if kind is None else (kind, str(sensor)), start, end - start, now)

    def _state(self, state: tuple[str, str] | None, start: int, length: int, now: int) -> list[Alarm]:
        """``length`` frames from ``start`` in one sensor state (None: working)."""
        raised: list[Alarm] = []
        if state is None:
            if length >= self.min_frames:
                self.active.clear()
            return raised
        end = start + length - 1
        if state in self.active or start <= self.covered.get(state, -2) + 1:
            # the fault already alarmed (seen again as decided segments, or after a passing
            # hypothesis of a working sensor): no second alarm
            self.active.setdefault(state, start)
            self.covered[state] = max(self.covered.get(state, end), end)
            return raised
        if length >= self.min_frames:
            self.active[state] = start
            self.covered[state] = end
            t = None if self.frame_period is None else start * float(self.frame_period)
            raised.append(Alarm(state[0], state[1], start, t, now))
        self.alarms += raised
        return raised

    def segments(self, segments: Iterable[tuple[str, int, int]]) -> list[Alarm]:
        """Alarms of decoded segments (label, start, end) in order (raised at frame
        ``start + min_frames - 1``, when the state has lasted ``min_frames`` frames)."""
        out: list[Alarm] = []
        for label, start, end in segments:
            out += self._run(str(label), int(start), int(end), int(start) + self.min_frames - 1)
        return out

    def watch(self, detector: Any, events: Sequence[Any] = ()) -> list[Alarm]:
        """Alarms after a push of ``detector`` (an ``OnlineDetector``): ``events``, the features
        that push returned (closed segments), then the run's current best hypothesis: its open
        committed segment followed by the best path over the frames not decided yet (the alarm
        need not wait for the paths to merge; ``min_frames`` guards against a passing blip)."""
        out: list[Alarm] = []
        tb = detector.traceback
        now = int(tb.t) - 1
        for e in events:
            out += self._run(str(e.label), int(e.start), int(e.end), max(now, int(e.end) - 1))
        if now < 0:
            return out
        labels: list[int] = []
        if tb.cur_label >= 0:
            labels += [int(tb.cur_label)] * int(tb.committed - tb.seg_start)
        chart = np.asarray(detector.chart)
        if tb.anc.shape[1] and np.isfinite(chart).any():
            labels += tb.pair_label[tb.anc[int(np.argmax(chart))]].tolist()
        if not labels:
            return out
        states = [None if lab < 0 else split_fault_label(tb.label_names[lab])[1:] for lab in labels]
        last = states[-1]
        n = 1
        while n < len(states) and states[-1 - n] == last:
            n += 1
        state = None if last is None or last[0] is None else (str(last[0]), str(last[1]))
        return out + self._state(state, int(tb.t) - n, n, now)
