"""Torch datasets over corpora: whole runs and labelled segments of one label, with padding
collate; the labelled segments of several labels as lazily padded sequences
(:func:`segment_shards`)."""

from __future__ import annotations

from typing import Any, Mapping, NamedTuple, Sequence

import torch
from torch import Tensor
from torch.utils.data import Dataset

from hmm2torch.corpora.core import Corpus, CorpusError, Run
from hmm2torch.corpora.sharded import SequenceShards


class PaddedBatch(NamedTuple):
    """x (B, T, D) float32 zero-padded; lengths (B,) long; labels (B, T) long (-1 at padding) or None."""

    x: Tensor
    lengths: Tensor
    labels: Tensor | None
    ids: list[str]


def _features(run: Run, pipeline) -> tuple[Tensor, Run]:
    if pipeline is None:
        return torch.as_tensor(run.frames, dtype=torch.float32), run
    return pipeline.transform_run(run)


class RunDataset(Dataset):
    """One item per run: dict(x=(T, D) float32, labels=(T,) long or None, id=run id).

    track: label track turned into indices of ``corpus.label_sets[track]``; pipeline: an optional
    fitted FeaturePipeline applied to each run.
    """

    def __init__(self, corpus: Corpus, split: str | None = None, track: str | None = None, pipeline=None) -> None:
        if track is not None and track not in corpus.label_sets:
            raise CorpusError(f"track: {track!r} not in the corpus label sets {sorted(corpus.label_sets)}")
        self.runs = corpus.split_runs(split)
        self.track = track
        self.label_names = list(corpus.label_sets[track]) if track else []
        self.pipeline = pipeline

    def __len__(self) -> int:
        return len(self.runs)

    def __getitem__(self, i: int) -> dict[str, Any]:
        x, run = _features(self.runs[i], self.pipeline)
        labels = None
        if self.track is not None:
            index = {n: k for k, n in enumerate(self.label_names)}
            try:
                labels = torch.tensor([index[lab] for lab in run.frame_labels(self.track)], dtype=torch.long)
            except KeyError as exc:
                raise CorpusError(
                    f"run {run.run_id!r}: label {exc.args[0]!r} (or a gap) in track {self.track!r} "
                    f"is not in the label set"
                ) from None
        return {"x": x, "labels": labels, "id": run.run_id}


class SegmentDataset(Dataset):
    """One item per segment labelled ``label`` in ``track``: the training corpus of one feature model.

    Features are computed on the whole run first (so derivatives see the context), then sliced.
    Items: dict(x=(L, D) float32, labels=None, id='<run>:<start>-<end>').
    """

    def __init__(
        self, corpus: Corpus, label: str, track: str, split: str | None = None, pipeline=None, min_length: int = 1
    ) -> None:
        if track not in corpus.label_sets:
            raise CorpusError(f"track: {track!r} not in the corpus label sets {sorted(corpus.label_sets)}")
        if label not in corpus.label_sets[track]:
            raise CorpusError(f"label: {label!r} not in track {track!r} labels {corpus.label_sets[track]}")
        self.items: list[tuple[Tensor, str]] = []
        for run in corpus.split_runs(split):
            x, prepared = _features(run, pipeline)
            for seg in prepared.tracks.get(track, []):
                if seg.label == label and seg.length >= min_length:
                    self.items.append((x[seg.start : seg.end], f"{run.run_id}:{seg.start}-{seg.end}"))

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict[str, Any]:
        x, ident = self.items[i]
        return {"x": x, "labels": None, "id": ident}


def pad_collate(batch: Sequence[dict[str, Any]]) -> PaddedBatch:
    """Stack items of a RunDataset / SegmentDataset into a zero-padded PaddedBatch."""
    if len(batch) == 0:
        raise ValueError("batch: empty")
    lengths = torch.tensor([item["x"].shape[0] for item in batch], dtype=torch.long)
    dim = batch[0]["x"].shape[1]
    x = torch.zeros(len(batch), int(lengths.max()), dim, dtype=torch.float32)
    has_labels = all(item.get("labels") is not None for item in batch)
    labels = torch.full((len(batch), int(lengths.max())), -1, dtype=torch.long) if has_labels else None
    for b, item in enumerate(batch):
        n = item["x"].shape[0]
        x[b, :n] = item["x"]
        if labels is not None:
            labels[b, :n] = item["labels"]
    return PaddedBatch(x=x, lengths=lengths, labels=labels, ids=[item["id"] for item in batch])


def segment_shards(
    corpus: Corpus,
    track: str,
    labels: Sequence[str],
    split: str | None = None,
    pipeline=None,
    min_length: int = 1,
    features: Mapping[str, tuple[Tensor, Run]] | None = None,
    allow_nan: bool = False,
) -> SequenceShards:
    """The segments of ``track`` labelled one of ``labels`` in the runs of ``split``, at least
    ``min_length`` frames long, as sequences in memory: class ``k`` = ``labels[k]``, ordered class
    by class (run order within a class), each segment a view ``(L, D)`` of its run's features
    (nothing copied; a data module pads them batch by batch, e.g.
    :class:`~hmm2torch.training.lightning.ShardedSequenceDataModule`). Features are computed once
    per run (the whole run, so derivatives see the context) by ``pipeline``, or taken from
    ``features[run_id] = (frames (T, D), prepared run)`` where given. ``allow_nan``: missing
    readings (NaN) pass, for models that marginalise them."""
    if track not in corpus.label_sets:
        raise CorpusError(f"track: {track!r} not in the corpus label sets {sorted(corpus.label_sets)}")
    unknown = [lab for lab in labels if lab not in corpus.label_sets[track]]
    if unknown:
        raise CorpusError(f"label: {unknown[0]!r} not in track {track!r} labels {corpus.label_sets[track]}")
    index = {lab: k for k, lab in enumerate(labels)}
    per_class: list[list[Tensor]] = [[] for _ in labels]
    dim = len(pipeline.output_names) if pipeline is not None and getattr(pipeline, "output_names", None) else None
    for run in corpus.split_runs(split):
        x, prepared = (
            features[run.run_id] if features is not None and run.run_id in features else _features(run, pipeline)
        )
        dim = int(x.shape[1])
        for seg in prepared.tracks.get(track, []):
            k = index.get(seg.label)
            if k is not None and seg.length >= min_length:
                per_class[k].append(x[seg.start : seg.end])
    if dim is None:
        raise CorpusError(f"split: {split!r} has no run (no feature dimension)")
    return SequenceShards.from_arrays(
        [seg for group in per_class for seg in group],
        [k for k, group in enumerate(per_class) for _ in group],
        dim=dim,
        allow_nan=allow_nan,
        origin=f"track {track!r} segments ({split or 'every run'})",
    )
