"""Summary statistics of a corpus and a simple segment-classifier difficulty probe."""

from __future__ import annotations

from collections import defaultdict
from typing import Any

import numpy as np

from hmm2torch.corpora.core import Corpus


def corpus_summary(corpus: Corpus) -> dict[str, Any]:
    """Runs, frames per split, per track: segments / frames / mean, min, max duration per label, and
    the share of range readings at their no-echo value (sensors with ``no_echo``)."""
    out: dict[str, Any] = {
        "name": corpus.name,
        "runs": len(corpus.runs),
        "frames": int(sum(r.n_frames for r in corpus.runs)),
        "frames_per_split": {s: int(sum(r.n_frames for r in corpus.split_runs(s))) for s in corpus.splits},
    }
    tracks: dict[str, Any] = {}
    for track in corpus.label_sets:
        durations: dict[str, list[int]] = defaultdict(list)
        for r in corpus.runs:
            for seg in r.tracks.get(track, []):
                durations[seg.label].append(seg.length)
        tracks[track] = {
            lab: {
                "segments": len(d),
                "frames": int(np.sum(d)),
                "mean": float(np.mean(d)),
                "min": int(np.min(d)),
                "max": int(np.max(d)),
            }
            for lab, d in sorted(durations.items())
        }
    out["tracks"] = tracks
    ranged = [j for j, s in enumerate(corpus.sensors) if s.no_echo is not None]
    if ranged and corpus.runs:
        vals = np.concatenate([r.frames[:, ranged] for r in corpus.runs])
        limit = np.array([corpus.sensors[j].no_echo for j in ranged])
        out["max_range_share"] = float(np.mean(vals >= limit - 1e-9 * np.maximum(np.abs(limit), 1.0)))
    return out


def format_summary(summary: dict[str, Any]) -> str:
    """Markdown table(s) of :func:`corpus_summary`."""
    lines = [
        f"corpus {summary['name']}: {summary['runs']} runs, {summary['frames']} frames "
        f"({', '.join(f'{k} {v}' for k, v in summary['frames_per_split'].items())})"
    ]
    if "max_range_share" in summary:
        lines.append(f"share of max-range readings: {100 * summary['max_range_share']:.1f}%")
    for track, labels in summary["tracks"].items():
        lines += [
            "",
            f"track `{track}`:",
            "",
            "| label | segments | frames | mean dur | min | max |",
            "| --- | ---: | ---: | ---: | ---: | ---: |",
        ]
        for lab, st in labels.items():
            lines.append(
                f"| {lab} | {st['segments']} | {st['frames']} | {st['mean']:.1f} | {st['min']} | {st['max']} |"
            )
    return "\n".join(lines)


def _segment_vector(x: np.ndarray, n_points: int) -> np.ndarray:
    t = np.linspace(0, len(x) - 1, n_points)
    res = np.column_stack([np.interp(t, np.arange(len(x)), x[:, j]) for j in range(x.shape[1])])
    return np.concatenate([res.ravel(), [np.log(len(x))]])


def segment_probe_accuracy(
    corpus: Corpus,
    track: str,
    columns: list[int] | None = None,
    n_points: int = 8,
    exclude: tuple[str, ...] = (),
    train: str = "train",
    test: str = "test",
) -> float:
    """Accuracy of a diagonal-Gaussian classifier of *given* segments (each resampled to
    ``n_points`` frames plus log duration), trained on ``train`` and scored on ``test``.

    A difficulty probe for calibration (segmentation is given, so this is an upper-bound-ish
    check of how separable the labels are), not a recogniser."""
    feats: dict[str, dict[str, list[np.ndarray]]] = {train: defaultdict(list), test: defaultdict(list)}
    for split in (train, test):
        for r in corpus.split_runs(split):
            x = r.frames if columns is None else r.frames[:, columns]
            for seg in r.tracks[track]:
                if seg.label in exclude or seg.length < 2:
                    continue
                feats[split][seg.label].append(_segment_vector(x[seg.start : seg.end], n_points))
    labels = sorted(k for k, v in feats[train].items() if len(v) >= 2)
    if not labels:
        raise ValueError(f"track {track!r}: no label with >= 2 training segments")
    all_train = np.concatenate([np.stack(feats[train][k]) for k in labels])
    scale = all_train.std(0) + 1e-6
    stats = []
    for k in labels:
        v = np.stack(feats[train][k]) / scale
        stats.append((v.mean(0), v.var(0) + 0.05))
    correct = total = 0
    for k, vecs in feats[test].items():
        for v in vecs:
            v = v / scale
            ll = [-0.5 * np.sum((v - m) ** 2 / var + np.log(var)) for m, var in stats]
            correct += labels[int(np.argmax(ll))] == k
            total += 1
    return correct / max(total, 1)
