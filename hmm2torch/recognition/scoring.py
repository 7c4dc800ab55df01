"""Scoring connected recognition against reference segmentations (the paper's tables).

Orientation (as printed in the paper): **rows = recognised feature, columns = true feature**;
the ``Ins.`` column counts insertions of each recognised feature, the ``Del.`` row deletions of
each true feature, ``Total`` (under the columns) the true features seen and ``% reco`` the
share recognised. In the data (:class:`ScoreTable`), ``confusion[true][recognised]``.

Alignment: the reference and recognised *events* (segments whose label is not a background
label such as ``corridor``) of one run are aligned by dynamic programming (edit distance on the
two time-ordered sequences). A reference and a recognised event can be paired only when they
overlap in time once the reference is widened by ``tolerance`` frames on both sides (the
feature must be detected close to its true position); a pair with the same label is
*recognised*, else *substituted*; an unpaired reference is *deleted*; an unpaired recognised
event is *inserted* only if it is wider than ``min_insertion_width`` (the paper: 80 cm indoors,
measured as the true travelled distance when a width function is given), otherwise it is
ignored (counted in ``ignored_insertions``). Reference events whose label is in ``ignore``
are not scored, and recognised events lying mostly inside them are dropped.
"""

from __future__ import annotations

import csv
import json
import os
from dataclasses import dataclass, field
from typing import Callable, Iterable, NamedTuple, Sequence

import numpy as np

__all__ = [
    "Event",
    "AlignedPair",
    "align",
    "events_from_segments",
    "ScoreTable",
    "score",
    "format_confusion",
    "format_global",
    "side_by_side",
    "confusion_figure",
    "distance_width",
]


class Event(NamedTuple):
    """A feature occurrence: half-open frame interval ``[start, end)``."""

    label: str
    start: int
    end: int


class AlignedPair(NamedTuple):
    """kind: 'correct' | 'substitution' | 'deletion' | 'insertion' | 'ignored' (a narrow
    unpaired recognised event); ref / hyp: the events (None where absent)."""

    kind: str
    ref: Event | None
    hyp: Event | None


def events_from_segments(segments: Iterable, background: Sequence[str] = ()) -> list[Event]:
    """Segments with ``label, start, end`` (corpus Segment or RecognizedSegment) -> events,
    dropping background labels; sorted by start."""
    bg = set(background)
    out = [Event(str(s.label), int(s.start), int(s.end)) for s in segments if s.label not in bg]
    for e in out:
        if e.end <= e.start:
            raise ValueError(f"segments: empty or reversed interval {e}")
    return sorted(out, key=lambda e: (e.start, e.end))


def _overlap(a: Event, b: Event, tol: int) -> int:
    return min(a.end + tol, b.end) - max(a.start - tol, b.start)


def align(
    ref: Sequence[Event],
    hyp: Sequence[Event],
    tolerance: int = 0,
    width: Callable[[Event], float] | None = None,
    min_insertion_width: float = 0.0,
) -> list[AlignedPair]:
    """Align two time-ordered event lists (see the module docstring); returns the pairs in time
    order. width(event) -> its width (default: frames)."""
    if tolerance < 0:
        raise ValueError(f"tolerance: must be >= 0, got {tolerance}")
    width = width or (lambda e: float(e.end - e.start))
    n, m = len(ref), len(hyp)
    wide = [width(h) > min_insertion_width for h in hyp]
    ins_cost = [1.0 if w else 0.01 for w in wide]
    INF = float("inf")
    D = np.full((n + 1, m + 1), INF)
    back = np.zeros((n + 1, m + 1), dtype=np.int8)  # 1 del, 2 ins, 3 pair
    D[0, 0] = 0.0
    for i in range(n + 1):
        for j in range(m + 1):
            if i == 0 and j == 0:
                continue
            best, arg = INF, 0
            if i > 0 and D[i - 1, j] + 1.0 < best:
                best, arg = D[i - 1, j] + 1.0, 1
            if j > 0 and D[i, j - 1] + ins_cost[j - 1] < best:
                best, arg = D[i, j - 1] + ins_cost[j - 1], 2
            if i > 0 and j > 0:
                r, h = ref[i - 1], hyp[j - 1]
                ov = _overlap(h, r, tolerance)
                if ov > 0:
                    frac = ov / max(1, max(r.end, h.end) - min(r.start, h.start) + 2 * tolerance)
                    c = (0.0 if r.label == h.label else 1.0) - 1e-3 * frac
                    if D[i - 1, j - 1] + c < best:
                        best, arg = D[i - 1, j - 1] + c, 3
            D[i, j], back[i, j] = best, arg
    out: list[AlignedPair] = []
    i, j = n, m
    while i > 0 or j > 0:
        a = back[i, j]
        if a == 1:
            out.append(AlignedPair("deletion", ref[i - 1], None))
            i -= 1
        elif a == 2:
            out.append(AlignedPair("insertion" if wide[j - 1] else "ignored", None, hyp[j - 1]))
            j -= 1
        else:
            r, h = ref[i - 1], hyp[j - 1]
            out.append(AlignedPair("correct" if r.label == h.label else "substitution", r, h))
            i, j = i - 1, j - 1
    return out[::-1]


def distance_width(distance: np.ndarray) -> Callable[[Event], float]:
    """Width of an event as the travelled distance from its first frame to the end of its last
    frame (distance (T,) per frame, e.g. a run's ``aux['distance']``)."""
    d = np.asarray(distance, dtype=np.float64)
    T = d.shape[0]

    def w(e: Event) -> float:
        end = min(e.end, T - 1)
        step = (d[-1] - d[0]) / max(T - 1, 1)
        return float(d[end] - d[e.start]) + (step if e.end >= T else 0.0)

    return w


@dataclass
class ScoreTable:
    """Counts over a test set. labels: scored feature labels (column order);
    confusion[true][recognised]; inserted[recognised]; deleted[true]; seen[true]."""

    labels: list[str]
    confusion: dict[str, dict[str, int]] = field(default_factory=dict)
    inserted: dict[str, int] = field(default_factory=dict)
    deleted: dict[str, int] = field(default_factory=dict)
    ignored_insertions: int = 0
    pairs: list[tuple[str, AlignedPair]] = field(default_factory=list)

    def __post_init__(self) -> None:
        for t in self.labels:
            self.confusion.setdefault(t, {r: 0 for r in self.labels})
            self.inserted.setdefault(t, 0)
            self.deleted.setdefault(t, 0)

    def add(self, run_id: str, pairs: Iterable[AlignedPair]) -> None:
        for p in pairs:
            for e in (p.ref, p.hyp):
                if e is not None and e.label not in self.confusion:
                    raise ValueError(f"pairs: label {e.label!r} of run {run_id!r} is not one of {self.labels}")
            if p.kind in ("correct", "substitution"):
                self.confusion[p.ref.label][p.hyp.label] += 1
            elif p.kind == "deletion":
                self.deleted[p.ref.label] += 1
            elif p.kind == "insertion":
                self.inserted[p.hyp.label] += 1
            elif p.kind == "ignored":
                self.ignored_insertions += 1
            else:
                raise ValueError(f"pairs: unknown kind {p.kind!r}")
            self.pairs.append((run_id, p))

    def seen(self, label: str) -> int:
        return sum(self.confusion[label].values()) + self.deleted[label]

    @property
    def totals(self) -> dict[str, int]:
        seen = sum(self.seen(t) for t in self.labels)
        rec = sum(self.confusion[t][t] for t in self.labels)
        sub = sum(self.confusion[t][r] for t in self.labels for r in self.labels if r != t)
        return {
            "seen": seen,
            "recognized": rec,
            "substituted": sub,
            "deleted": sum(self.deleted.values()),
            "inserted": sum(self.inserted.values()),
        }

    def rates(self) -> dict[str, float]:
        t = self.totals
        s = max(t["seen"], 1)
        return {k: 100.0 * v / s for k, v in t.items()}

    def per_label_recognition(self) -> dict[str, float]:
        return {t: (100.0 * self.confusion[t][t] / self.seen(t) if self.seen(t) else float("nan")) for t in self.labels}

    def to_dict(self) -> dict:
        return {
            "labels": self.labels,
            "orientation": "confusion[true][recognised]",
            "confusion": self.confusion,
            "inserted": self.inserted,
            "deleted": self.deleted,
            "seen": {t: self.seen(t) for t in self.labels},
            "ignored_insertions": self.ignored_insertions,
            "totals": self.totals,
            "rates_percent": self.rates(),
            "recognition_percent": self.per_label_recognition(),
        }

    def save(self, out_dir: str | os.PathLike, name: str = "scores", short: dict[str, str] | None = None) -> list[str]:
        """Write ``<name>.json``, ``<name>_confusion.csv`` (paper layout) and ``<name>_global.csv``."""
        os.makedirs(out_dir, exist_ok=True)
        paths = [
            os.path.join(out_dir, f"{name}.json"),
            os.path.join(out_dir, f"{name}_confusion.csv"),
            os.path.join(out_dir, f"{name}_global.csv"),
        ]
        with open(paths[0], "w") as f:
            json.dump(self.to_dict(), f, indent=1)
        rows = confusion_rows(self, short)
        with open(paths[1], "w", newline="") as f:
            csv.writer(f).writerows(rows)
        with open(paths[2], "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["", "number", "percent"])
            for k, v in self.totals.items():
                w.writerow([k, v, f"{self.rates()[k]:.1f}"])
        return paths


def score(
    runs: Iterable[tuple[str, Sequence[Event], Sequence[Event]]],
    labels: Sequence[str],
    tolerance: int = 0,
    min_insertion_width: float = 0.0,
    widths: dict[str, Callable[[Event], float]] | None = None,
    ignore: Sequence[str] = (),
) -> ScoreTable:
    """Score ``(run_id, reference events, recognised events)`` triples; see the module docstring.
    widths: run_id -> width function (default frames)."""
    table = ScoreTable(list(labels))
    ig = set(ignore)
    for run_id, ref, hyp in runs:
        ignored = [r for r in ref if r.label in ig]
        ref = [r for r in ref if r.label not in ig]
        if ignored:

            def inside(h):
                return any(2 * max(0, min(h.end, r.end) - max(h.start, r.start)) >= (h.end - h.start) for r in ignored)

            hyp = [h for h in hyp if not inside(h)]
        w = (widths or {}).get(run_id)
        key = lambda e: (e.start, e.end)  # noqa: E731
        table.add(run_id, align(sorted(ref, key=key), sorted(hyp, key=key), tolerance, w, min_insertion_width))
    return table


# ------------------------------------------------------------------------------ printing
def confusion_rows(t: ScoreTable, short: dict[str, str] | None = None) -> list[list[str]]:
    """The confusion matrix as rows of strings in the paper's layout (rows recognised,
    columns true)."""
    sh = short or {}
    name = lambda lab: sh.get(lab, lab)  # noqa: E731
    head = ["recognised \\ true"] + [name(c) for c in t.labels] + ["Ins."]
    rows = [head]
    for r in t.labels:
        rows.append([name(r)] + [str(t.confusion[c][r]) for c in t.labels] + [str(t.inserted[r])])
    rows.append(["Del."] + [str(t.deleted[c]) for c in t.labels] + ["-"])
    rows.append(["Total"] + [str(t.seen(c)) for c in t.labels] + [str(t.totals["inserted"])])
    rec = t.per_label_recognition()
    rows.append(["% reco"] + [("-" if np.isnan(rec[c]) else f"{rec[c]:.0f}") for c in t.labels] + [""])
    return rows


def _fmt(rows: list[list[str]]) -> str:
    widths = [max(len(r[k]) for r in rows) for k in range(len(rows[0]))]
    lines = []
    for i, r in enumerate(rows):
        lines.append(" ".join(c.rjust(w) if k else c.ljust(w) for k, (c, w) in enumerate(zip(r, widths))))
        if i == 0 or r[0] in ("Del.",):
            lines.append("-" * len(lines[-1]))
    return "\n".join(lines)


def format_confusion(t: ScoreTable, short: dict[str, str] | None = None, title: str = "") -> str:
    s = _fmt(confusion_rows(t, short))
    return (title + " (rows: recognised, columns: true)\n" if title else "(rows: recognised, columns: true)\n") + s


def global_rows(totals: dict[str, int]) -> list[list[str]]:
    seen = max(totals["seen"], 1)
    rows = [["", "number", "%"]]
    for k in ("seen", "recognized", "substituted", "deleted", "inserted"):
        rows.append([k.capitalize(), str(totals[k]), f"{100.0 * totals[k] / seen:.0f}"])
    return rows


def format_global(t: ScoreTable | dict, title: str = "") -> str:
    totals = t.totals if isinstance(t, ScoreTable) else t
    return (title + "\n" if title else "") + _fmt(global_rows(totals))


def side_by_side(left: str, right: str, gap: int = 4) -> str:
    a, b = left.splitlines(), right.splitlines()
    w = max((len(x) for x in a), default=0)
    n = max(len(a), len(b))
    a += [""] * (n - len(a))
    b += [""] * (n - len(b))
    return "\n".join(x.ljust(w + gap) + y for x, y in zip(a, b))


def confusion_figure(t: ScoreTable, short: dict[str, str] | None = None, title: str = ""):
    """A matplotlib figure of the confusion matrix (paper layout) for TensorBoard."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = confusion_rows(t, short)
    labels = rows[0][1:-1]
    n = len(t.labels)
    M = np.zeros((n + 1, n + 1))
    for i, r in enumerate(t.labels):
        for j, c in enumerate(t.labels):
            M[i, j] = t.confusion[c][r]
        M[i, n] = t.inserted[r]
    for j, c in enumerate(t.labels):
        M[n, j] = t.deleted[c]
    fig, ax = plt.subplots(figsize=(1.0 + 0.6 * n, 1.0 + 0.5 * n))
    ax.imshow(np.log1p(M), cmap="Blues")
    for i in range(n + 1):
        for j in range(n + 1):
            if not (i == n and j == n):
                ax.text(j, i, f"{int(M[i, j])}", ha="center", va="center", fontsize=7)
    ax.set_xticks(range(n + 1), labels + ["Ins."], rotation=60, fontsize=7, ha="right")
    ax.set_yticks(range(n + 1), labels + ["Del."], fontsize=7)
    ax.set_xlabel("true")
    ax.set_ylabel("recognised")
    ax.set_title(title, fontsize=8)
    fig.tight_layout()
    return fig
