"""Two baselines for missing readings (NaN), for experiments that compare them with
marginalising the missing readings out: dropping every frame that has a missing reading, and
mean imputation (each sensor's mean over the readings present in the training runs).

They are explicit choices of an experiment (the recognition job's ``missing: drop_frames |
impute_mean``), never a silent policy: the readers and every other command know only
``missing: error | marginalise``.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from .core import CorpusError, Run, segments_from_frame_labels

__all__ = [
    "MISSING_BASELINES",
    "complete_frames",
    "keep_frames",
    "training_means",
    "impute_means",
]

MISSING_BASELINES = ("drop_frames", "impute_mean")


def complete_frames(run: Run, columns: Sequence[int] | None = None) -> np.ndarray:
    """(T,) bool: the frames of ``run`` with every reading of ``columns`` (None: every sensor) present."""
    frames = run.frames if columns is None else run.frames[:, list(columns)]
    return ~np.isnan(frames).any(axis=1)


def keep_frames(run: Run, keep: np.ndarray) -> Run:
    """``run`` with only the frames where ``keep`` ((T,) bool) is true: frames, time stamps and
    aux columns cut; each label track re-encoded on the kept frames (a segment with no kept
    frame disappears, its neighbours merge when they carry the same label; frames no segment
    covered stay uncovered)."""
    keep = np.asarray(keep, dtype=bool)
    if keep.shape != (run.n_frames,):
        raise CorpusError(f"run {run.run_id!r}: keep must be ({run.n_frames},) bool, got shape {keep.shape}")
    tracks = {}
    for name in run.tracks:
        labels = run.frame_labels(name, fill="\0")[keep]
        tracks[name] = [s for s in segments_from_frame_labels(labels) if s.label != "\0"]
    return dataclasses.replace(
        run,
        frames=run.frames[keep],
        time=run.time[keep],
        aux={k: v[keep] for k, v in run.aux.items()},
        tracks=tracks,
        aux_units=dict(run.aux_units),
        meta=dict(run.meta),
    )


def training_means(runs: Sequence[Run]) -> np.ndarray:
    """(D,) float64: each sensor's mean over the readings present (not NaN) in ``runs``; a
    ``CorpusError`` naming the sensor when none of its readings is present."""
    if not runs:
        raise CorpusError("training_means: no runs")
    cat = np.concatenate([r.frames for r in runs], axis=0)
    present = ~np.isnan(cat)
    count = present.sum(axis=0)
    if (count == 0).any():
        name = runs[0].sensor_names[int(np.flatnonzero(count == 0)[0])]
        raise CorpusError(f"training_means: sensor {name!r} has no reading present in the {len(runs)} runs")
    return np.where(present, cat, 0.0).sum(axis=0) / count


def impute_means(run: Run, means: np.ndarray) -> Run:
    """``run`` with every missing reading (NaN) of sensor ``d`` replaced by ``means[d]``."""
    means = np.asarray(means, dtype=np.float64)
    if means.shape != (run.frames.shape[1],):
        raise CorpusError(f"run {run.run_id!r}: means must be ({run.frames.shape[1]},), got {means.shape}")
    frames = np.where(np.isnan(run.frames), means[None, :], run.frames)
    return dataclasses.replace(
        run, frames=frames, aux=dict(run.aux), aux_units=dict(run.aux_units), meta=dict(run.meta)
    )
