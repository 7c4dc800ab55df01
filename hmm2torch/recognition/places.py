"""Label-level preparation of a corpus for recognition: paired places and the validation split.

Paired places (indoor ``door_door``): with all 16 sonars every side's models also see the other
side. If the right open-door model is trained on every right door, about a third of its
examples are doors facing a left door (the left sonars jump too), so it learns that a left
opening belongs to a right door; decoding a pass with a left door and a plain right wall, the
right network then prefers its door model over its corridor model, inserts a right door and the
pairing rule turns the left door into a ``door_door``. :func:`pair_places` relabels, on both
side tracks, every ``a`` segment that overlaps a ``b`` segment of the other track (and vice
versa) as the paired label, so each side gets a ``door_door`` model of its own and its single
door model only ever sees a plain opposite wall. The rule is the scoring rule of the paired
place (a left and a right open door that overlap), so the reference tables are unchanged.

:func:`channel_events` combines the two decoded sides into the paper's places: the left channel
scores paired places; a left single door overlapping a right door (single or paired) becomes
the pair too; right events that pair with a left door are left to the left channel; a right
``door_door`` with no left door is a right door.
"""
from __future__ import annotations

from dataclasses import replace
from typing import Sequence

from ..corpora.core import Corpus, Run, Segment

__all__ = ["pair_places", "pair_run", "opposite_places", "opposite_run", "channel_events", "validation_split",
           "PAIR_IGNORE"]

PAIR_IGNORE = "__door_pair__"


def _overlaps(s: Segment, others: Sequence[Segment], label: str) -> bool:
    return any(o.label == label and min(s.end, o.end) > max(s.start, o.start) for o in others)


def pair_run(run: Run, tracks: tuple[str, str], labels: tuple[str, str], paired: str) -> Run:
    """One run with overlapping ``labels[0]`` (track ``tracks[0]``) / ``labels[1]`` (``tracks[1]``)
    segments relabelled ``paired`` on both tracks (segment bounds kept)."""
    (ta, tb), (la, lb) = tracks, labels
    for t in (ta, tb):
        if t not in run.tracks:
            raise ValueError(f"pair_places: run {run.run_id!r} has no track {t!r} (tracks {sorted(run.tracks)})")
    sa, sb = run.tracks[ta], run.tracks[tb]
    new_a = [Segment(s.start, s.end, paired) if s.label == la and _overlaps(s, sb, lb) else s for s in sa]
    new_b = [Segment(s.start, s.end, paired) if s.label == lb and _overlaps(s, sa, la) else s for s in sb]
    return replace(run, tracks={**run.tracks, ta: new_a, tb: new_b})


def pair_places(corpus: Corpus, tracks: Sequence[str], labels: Sequence[str], paired: str) -> Corpus:
    """The corpus with paired places relabelled on both tracks (see the module docstring); the
    paired label is added to both tracks' label sets."""
    if len(tracks) != 2 or len(labels) != 2:
        raise ValueError(f"pair_places: expected two tracks and two labels, got {list(tracks)} / {list(labels)}")
    ls = {k: list(v) for k, v in corpus.label_sets.items()}
    for t, lab in zip(tracks, labels):
        if t not in ls:
            raise ValueError(f"pair_places: track {t!r} not in the corpus label sets {sorted(ls)}")
        if lab not in ls[t]:
            raise ValueError(f"pair_places: label {lab!r} not in track {t!r} labels {ls[t]}")
        if paired not in ls[t]:
            ls[t].append(paired)
    runs = [pair_run(r, tuple(tracks), tuple(labels), paired) for r in corpus.runs]
    return replace(corpus, runs=runs, label_sets=ls)


def _runs_of(labels) -> list[list]:
    out: list[list] = []
    for t, lab in enumerate(labels):
        if out and out[-1][2] == lab:
            out[-1][1] = t + 1
        else:
            out.append([t, t + 1, lab])
    return out


def opposite_run(run: Run, track: str, other: str, background: str, mapping: dict[str, str],
                 min_length: int) -> Run:
    """Track ``track`` of one run with its ``background`` frames relabelled ``mapping[label]``
    where track ``other`` shows one of the mapped places. Pieces shorter than ``min_length``
    frames (the edges of a place seen on both sides) go back to the label before relabelling
    (``background``); a background piece shorter than that between two relabelled pieces joins
    them."""
    own = run.frame_labels(track)
    opp = run.frame_labels(other)
    new = own.copy()
    for lab, to in mapping.items():
        new[(own == background) & (opp == lab)] = to
    changed = set(mapping.values())
    pieces = _runs_of(new)
    for i, (a, b, lab) in enumerate(pieces):
        if lab in changed and b - a < min_length:
            new[a:b] = background
    pieces = _runs_of(new)
    for i in range(1, len(pieces) - 1):
        a, b, lab = pieces[i]
        if lab == background and b - a < min_length and pieces[i - 1][2] in changed and \
                pieces[i + 1][2] == pieces[i - 1][2] and (own[a:b] == background).all():
            new[a:b] = pieces[i - 1][2]
    segs = [Segment(a, b, str(lab)) for a, b, lab in _runs_of(new)]
    return replace(run, tracks={**run.tracks, track: segs})


def opposite_places(corpus: Corpus, tracks: Sequence[str], background: str, mapping: dict[str, dict[str, str]],
                    min_length: int = 5) -> Corpus:
    """Background frames of each side track where the other side shows a place get a background
    label of their own (``mapping``: track -> {other side's label: new label}), so each side's
    network has a model of "plain wall here, a place on the opposite side" instead of asking its
    corridor (or door) model to absorb it. The new labels are background: never scored."""
    if len(tracks) != 2:
        raise ValueError(f"opposite_places: expected two tracks, got {list(tracks)}")
    ls = {k: list(v) for k, v in corpus.label_sets.items()}
    for t in tracks:
        if t not in ls:
            raise ValueError(f"opposite_places: track {t!r} not in the corpus label sets {sorted(ls)}")
        for to in (mapping.get(t) or {}).values():
            if to not in ls[t]:
                ls[t].append(to)
    runs = []
    for r in corpus.runs:
        for t, o in (tuple(tracks), tuple(tracks)[::-1]):
            r = opposite_run(r, t, o, background, dict(mapping.get(t) or {}), int(min_length))
        runs.append(r)
    return replace(corpus, runs=runs, label_sets=ls)


def channel_events(left_ref, right_ref, left_hyp, right_hyp, single=("open_door_left", "open_door_right"),
                   paired: str = "door_door"):
    """The paper's indoor places from the per-side events (see the module docstring). Works for
    tracks with or without the paired label (on the reference, overlapping single doors pair as
    well). Returns [(channel, ref events, hyp events)]."""
    from .scoring import Event
    sl, sr = single
    left_doors = {sl, paired}
    right_doors = {sr, paired}

    def ov(a, b):
        return min(a.end, b.end) > max(a.start, b.start)

    def combine(left, right, drop_right: bool):
        lo, ro = [], []
        for a in left:
            if a.label in left_doors and (a.label == paired or any(b.label in right_doors and ov(a, b) for b in right)):
                lo.append(Event(paired, a.start, a.end))
            else:
                lo.append(a)
        for b in right:
            if b.label in right_doors and any(a.label in left_doors and ov(a, b) for a in left):
                if drop_right:
                    continue
                ro.append(Event(PAIR_IGNORE, b.start, b.end))
            elif b.label == paired:
                ro.append(Event(sr, b.start, b.end))
            else:
                ro.append(b)
        return lo, ro
    lref, rref = combine(left_ref, right_ref, drop_right=False)
    lhyp, rhyp = combine(left_hyp, right_hyp, drop_right=True)
    return [("left", lref, lhyp), ("right", rref, rhyp)]


def validation_split(corpus: Corpus, n_runs: int, source: str = "train", name: str = "validation") -> Corpus:
    """Move ``n_runs`` runs of split ``source`` into a new split ``name``: every k-th run
    (k = len // n_runs, the last of each block), so with alternating forward / reverse passes both
    directions are validated. 0 leaves the corpus as it is."""
    if n_runs == 0:
        return corpus
    ids = list(corpus.splits.get(source, []))
    if not 0 < n_runs < len(ids):
        raise ValueError(f"validation: n_runs={n_runs} must be in [0, {len(ids) - 1}] (split {source!r} has "
                         f"{len(ids)} runs)")
    k = len(ids) // n_runs
    val = [ids[(i + 1) * k - 1] for i in range(n_runs)]
    splits = {**corpus.splits, source: [i for i in ids if i not in set(val)], name: val}
    return replace(corpus, splits=splits)
