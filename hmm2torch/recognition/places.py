"""Label-level preparation of a corpus for recognition: paired places and the validation split.

Paired places (indoor ``door_door``): with all 16 sonars every side's models also see the other
side. If the right open-door model is trained on every right door, about a third of its
examples are doors facing a left door (the left sonars jump too), so it learns that a left
opening belongs to a right door; decoding a pass with a left door and a plain right wall, the
right network then prefers its door model over its corridor model, inserts a right door and the
pairing rule turns the left door into a ``door_door``. :func:`pair_places` relabels, on both
side tracks, every ``a`` segment that faces a ``b`` segment of the other track (and vice
versa) as the paired label, so each side gets a ``door_door`` model of its own and its single
door model only ever sees a plain opposite wall. The rule is the scoring rule of the paired
place, so relabelling the reference changes no score. "Facing" (:func:`facing`): the two
overlap by at least ``min_overlap`` of the shorter one. The paper's place is "two open doors
across from each other"; in the default corridor the doors at 18.0 m (south) and 19.5 m (north)
overlap by 1-3 of their ~17 frames as the robot passes one after the other (27 of the 86
overlapping pairs of seed 0 overlap by less than 30 %, the other 59 by more than 80 %), and
``min_overlap: 0.5`` keeps those as two single doors.

:func:`channel_events` combines the two decoded sides into the paper's places: the left channel
scores paired places. A left door event (single or paired) facing a right door event (single or
paired) is the pair; right events facing a left door are left to the left channel; a paired
label that faces no door on the other side is a single door of its own side (both networks
call staggered doors, passed one after the other, a pair for their short overlap).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Sequence

from ..corpora.core import Corpus, Run, Segment

__all__ = [
    "facing",
    "pair_places",
    "pair_run",
    "opposite_places",
    "opposite_run",
    "channel_events",
    "validation_split",
    "validation_fold",
    "PAIR_IGNORE",
]

PAIR_IGNORE = "__door_pair__"


def facing(a, b, min_overlap: float) -> bool:
    """Two intervals (``start``/``end``) face each other: they overlap, by at least
    ``min_overlap`` of the shorter one."""
    ov = min(a.end, b.end) - max(a.start, b.start)
    return ov > 0 and ov >= min_overlap * min(a.end - a.start, b.end - b.start)


def _overlaps(s: Segment, others: Sequence[Segment], label: str, min_overlap: float) -> bool:
    return any(o.label == label and facing(s, o, min_overlap) for o in others)


def pair_run(run: Run, tracks: tuple[str, str], labels: tuple[str, str], paired: str, min_overlap: float = 0.0) -> Run:
    """One run with facing ``labels[0]`` (track ``tracks[0]``) / ``labels[1]`` (``tracks[1]``)
    segments (:func:`facing`) relabelled ``paired`` on both tracks (segment bounds kept)."""
    (ta, tb), (la, lb) = tracks, labels
    for t in (ta, tb):
        if t not in run.tracks:
            raise ValueError(f"pair_places: run {run.run_id!r} has no track {t!r} (tracks {sorted(run.tracks)})")
    sa, sb = run.tracks[ta], run.tracks[tb]
    new_a = [Segment(s.start, s.end, paired) if s.label == la and _overlaps(s, sb, lb, min_overlap) else s for s in sa]
    new_b = [Segment(s.start, s.end, paired) if s.label == lb and _overlaps(s, sa, la, min_overlap) else s for s in sb]
    return replace(run, tracks={**run.tracks, ta: new_a, tb: new_b})


def pair_places(
    corpus: Corpus, tracks: Sequence[str], labels: Sequence[str], paired: str, min_overlap: float = 0.0
) -> Corpus:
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
    if not 0.0 <= min_overlap <= 1.0:
        raise ValueError(f"pair_places: min_overlap must be in [0, 1], got {min_overlap}")
    runs = [pair_run(r, tuple(tracks), tuple(labels), paired, min_overlap) for r in corpus.runs]
    return replace(corpus, runs=runs, label_sets=ls)


def _runs_of(labels) -> list[list]:
    out: list[list] = []
    for t, lab in enumerate(labels):
        if out and out[-1][2] == lab:
            out[-1][1] = t + 1
        else:
            out.append([t, t + 1, lab])
    return out


def opposite_run(run: Run, track: str, other: str, background: str, mapping: dict[str, str], min_length: int) -> Run:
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
        if (
            lab == background
            and b - a < min_length
            and pieces[i - 1][2] in changed
            and pieces[i + 1][2] == pieces[i - 1][2]
            and (own[a:b] == background).all()
        ):
            new[a:b] = pieces[i - 1][2]
    segs = [Segment(a, b, str(lab)) for a, b, lab in _runs_of(new)]
    return replace(run, tracks={**run.tracks, track: segs})


def opposite_places(
    corpus: Corpus, tracks: Sequence[str], background: str, mapping: dict[str, dict[str, str]], min_length: int = 5
) -> Corpus:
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


def channel_events(
    left_ref,
    right_ref,
    left_hyp,
    right_hyp,
    single=("open_door_left", "open_door_right"),
    paired: str = "door_door",
    min_overlap: float = 0.0,
):
    """The paper's indoor places from the per-side events (see the module docstring). Works for
    tracks with or without the paired label (on the reference, overlapping single doors pair as
    well). Returns [(channel, ref events, hyp events)]."""
    from .scoring import Event

    sl, sr = single
    left_doors = {sl, paired}
    right_doors = {sr, paired}

    def ov(a, b):
        return facing(a, b, min_overlap)

    def combine(left, right, drop_right: bool):
        lo, ro = [], []
        for a in left:
            if a.label in left_doors and any(b.label in right_doors and ov(a, b) for b in right):
                lo.append(Event(paired, a.start, a.end))
            elif a.label == paired:
                lo.append(Event(sl, a.start, a.end))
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
        raise ValueError(
            f"validation: n_runs={n_runs} must be in [0, {len(ids) - 1}] (split {source!r} has {len(ids)} runs)"
        )
    k = len(ids) // n_runs
    val = [ids[(i + 1) * k - 1] for i in range(n_runs)]
    splits = {**corpus.splits, source: [i for i in ids if i not in set(val)], name: val}
    return replace(corpus, splits=splits)


def validation_fold(corpus: Corpus, fold: int, folds: int, source: str = "train", name: str = "validation") -> Corpus:
    """Fold ``fold`` of ``folds`` (k-fold cross-validation): runs ``fold``, ``fold + folds``,
    ``fold + 2 folds``, ... of split ``source`` move into a new split ``name`` (interleaved, so with
    alternating forward / reverse passes every fold validates both directions). The folds of
    ``0 .. folds - 1`` are disjoint and together hold every run of ``source`` once."""
    ids = list(corpus.splits.get(source, []))
    if isinstance(folds, bool) or not isinstance(folds, int) or not 2 <= folds <= len(ids):
        raise ValueError(f"validation.folds: must be an integer in [2, {len(ids)}] (split {source!r}), got {folds!r}")
    if isinstance(fold, bool) or not isinstance(fold, int) or not 0 <= fold < folds:
        raise ValueError(f"validation.fold: must be an integer in [0, {folds - 1}], got {fold!r}")
    val = ids[fold::folds]
    held = set(val)
    splits = {**corpus.splits, source: [i for i in ids if i not in held], name: val}
    return replace(corpus, splits=splits)
