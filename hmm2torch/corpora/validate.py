"""Corpus validator: gaps, overlaps, unknown labels, NaN and out-of-range values."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hmm2torch.corpora.core import Corpus, CorpusError

ISSUE_KINDS = (
    "gap",
    "overlap",
    "bad_segment",
    "unknown_label",
    "unknown_track",
    "missing_track",
    "nan",
    "out_of_range",
    "time_order",
    "read_error",
)


@dataclass(frozen=True)
class Issue:
    """One defect: ``kind`` (see ISSUE_KINDS), where (run, track, frame, column) and a message."""

    kind: str
    run: str | None
    frame: int | None
    message: str
    track: str | None = None
    column: str | None = None

    def __str__(self) -> str:
        where = ", ".join(
            x
            for x in [
                f"run {self.run}" if self.run else "",
                f"track {self.track}" if self.track else "",
                f"frame {self.frame}" if self.frame is not None else "",
                f"column {self.column}" if self.column else "",
            ]
            if x
        )
        return f"[{self.kind}] {where}: {self.message}"


def validate_corpus(corpus: Corpus, max_per_kind: int = 20, missing: str = "error") -> list[Issue]:
    """All issues found in ``corpus`` (at most ``max_per_kind`` per run, kind and column/track).
    missing: ``"error"`` reports every NaN sensor reading as a 'nan' issue; under
    ``"marginalise"`` a NaN sensor reading is a missing reading, not an issue (NaN time stamps and
    aux values still are)."""
    from hmm2torch.corpora.io import check_missing_policy

    check_missing_policy(missing)
    issues: list[Issue] = []
    for run in corpus.runs:
        issues.extend(_check_values(corpus, run, max_per_kind, missing))
        if run.n_frames > 1:
            bad = np.flatnonzero(~(np.diff(run.time) > 0))
            for f in bad[:max_per_kind]:
                issues.append(Issue("time_order", run.run_id, int(f + 1), "time stamp does not increase"))
        for track in corpus.label_sets:
            if track not in run.tracks:
                issues.append(Issue("missing_track", run.run_id, None, "label track missing", track=track))
        for track, segs in run.tracks.items():
            if track not in corpus.label_sets:
                issues.append(
                    Issue("unknown_track", run.run_id, None, "track not in the manifest's label sets", track=track)
                )
                continue
            issues.extend(_check_track(run.run_id, track, segs, run.n_frames, set(corpus.label_sets[track])))
    return issues


def _check_values(corpus: Corpus, run, max_per_kind: int, missing: str = "error") -> list[Issue]:
    out: list[Issue] = []
    for j, spec in enumerate(corpus.sensors):
        col = run.frames[:, j]
        nan = np.flatnonzero(np.isnan(col)) if missing == "error" else np.zeros(0, dtype=np.int64)
        for f in nan[:max_per_kind]:
            out.append(Issue("nan", run.run_id, int(f), "value is NaN", column=spec.name))
        with np.errstate(invalid="ignore"):
            low = col < spec.low if spec.low is not None else np.zeros_like(col, dtype=bool)
            high = col > spec.high if spec.high is not None else np.zeros_like(col, dtype=bool)
            inf = np.isinf(col) & ~(low | high)
        for f in np.flatnonzero(low | high | inf)[:max_per_kind]:
            out.append(
                Issue(
                    "out_of_range",
                    run.run_id,
                    int(f),
                    f"value {float(col[f])!r} outside [{spec.low}, {spec.high}] {spec.unit}",
                    column=spec.name,
                )
            )
    for name, col in run.aux.items():
        for f in np.flatnonzero(np.isnan(col))[:max_per_kind]:
            out.append(Issue("nan", run.run_id, int(f), "aux value is NaN", column=name))
        for f in np.flatnonzero(np.isinf(col))[:max_per_kind]:
            out.append(
                Issue("out_of_range", run.run_id, int(f), f"aux value {float(col[f])!r} is not finite", column=name)
            )
    for f in np.flatnonzero(~np.isfinite(run.time))[:max_per_kind]:
        out.append(
            Issue("out_of_range", run.run_id, int(f), f"time stamp {float(run.time[f])!r} is not finite", column="time")
        )
    return out


def _check_track(run_id: str, track: str, segs, n_frames: int, allowed: set[str]) -> list[Issue]:
    out: list[Issue] = []
    pos = 0
    for seg in sorted(segs, key=lambda s: (s.start, s.end)):
        if seg.end <= seg.start or seg.start < 0 or seg.end > n_frames:
            out.append(
                Issue(
                    "bad_segment",
                    run_id,
                    seg.start,
                    f"segment [{seg.start}, {seg.end}) {seg.label!r} is empty or outside [0, {n_frames})",
                    track=track,
                )
            )
            continue
        if seg.label not in allowed:
            out.append(
                Issue("unknown_label", run_id, seg.start, f"label {seg.label!r} not in the label set", track=track)
            )
        if seg.start > pos:
            out.append(Issue("gap", run_id, pos, f"frames [{pos}, {seg.start}) have no label", track=track))
        elif seg.start < pos:
            out.append(
                Issue(
                    "overlap",
                    run_id,
                    seg.start,
                    f"segment [{seg.start}, {seg.end}) {seg.label!r} overlaps the previous one (ends {pos})",
                    track=track,
                )
            )
        pos = max(pos, seg.end)
    if pos < n_frames:
        out.append(Issue("gap", run_id, pos, f"frames [{pos}, {n_frames}) have no label", track=track))
    return out


def validate_path(path: str | os.PathLike, missing: str = "error") -> list[Issue]:
    """Read the corpus at ``path`` and validate it. Files that cannot be read are reported as
    'read_error' issues (naming the file, and the run for a run file); the readable runs are
    still validated. A manifest or segment file that cannot be read gives one 'read_error'.
    missing: the reader's and the validator's missing-reading policy."""
    from hmm2torch.corpora.io import read_corpus

    unreadable: list[Issue] = []

    def report(run_id: str, exc: Exception) -> None:
        unreadable.append(Issue("read_error", run_id, None, str(exc)))

    try:
        corpus = read_corpus(Path(path), on_error=report, missing=missing)
    except (CorpusError, OSError) as exc:
        return unreadable + [
            Issue(
                "read_error", None, None, str(exc) if isinstance(exc, CorpusError) else f"{path}: cannot read ({exc})"
            )
        ]
    return unreadable + validate_corpus(corpus, missing=missing)
