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

The streaming fault alarm over these labels is ``hmm2torch.deploy.host.FaultAlarm``: it lives in
the online host, so that the exported detector's ``detector_host.py`` raises it too.
"""

from __future__ import annotations

import re

from typing import Sequence

from ..corpora.core import Corpus, Run, Segment

__all__ = [
    "EVENT_FAULTS",
    "FAULT_SEP",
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
