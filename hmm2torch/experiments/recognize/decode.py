"""The decode stage: runs through each track's network in length-sorted batches.
``decode_runs(networks, data, runs, decode) -> {track: [segments of each run]}``."""

from __future__ import annotations

import numpy as np
import torch

from ...corpora.core import Run
from ...recognition.decode import RecognizedSegment, recognize
from ...recognition.network import Network
from ..config import DecodeConfig
from .data import JobData, model_policy

__all__ = ["Hypotheses", "decode_frames", "decode_runs", "on_all_frames"]

Hypotheses = dict[str, list[list[RecognizedSegment]]]  # track -> one segment list per run


def decode_frames(
    net: Network,
    xs: list[torch.Tensor],
    batch_size: int,
    beam: float | None,
    device: str,
    missing: str = "error",
) -> list[list[RecognizedSegment]]:
    """The recognised segments of each (T_i, D) frame tensor, decoded ``batch_size`` at a time
    (sorted by length, zero-padded); ``missing="marginalise"``: NaN readings integrated out."""
    order = np.argsort([x.shape[0] for x in xs])
    res: list = [None] * len(xs)
    for s in range(0, len(xs), batch_size):
        idx = order[s : s + batch_size]
        lengths = torch.tensor([xs[i].shape[0] for i in idx])
        x = torch.zeros(len(idx), int(lengths.max()), xs[0].shape[1], dtype=torch.float64)
        for b, i in enumerate(idx):
            x[b, : lengths[b]] = xs[i]
        r = recognize(net, x.to(device), lengths, beam=beam, missing=missing)
        for b, i in enumerate(idx):
            res[i] = r.segments[b]
    return res


def on_all_frames(segments: list[RecognizedSegment], kept: np.ndarray, n_frames: int) -> list[RecognizedSegment]:
    """Segments decoded on the kept frames ``kept`` (indices into ``n_frames`` frames, increasing)
    mapped back onto every frame: each segment starts at its first kept frame (the first at 0)
    and lasts until the next one starts (the last until ``n_frames``), so a dropped frame belongs
    to the segment of the kept frame before it."""
    starts = [0] + [int(kept[s.start]) for s in segments[1:]]
    ends = starts[1:] + [int(n_frames)]
    return [s._replace(start=a, end=b) for s, a, b in zip(segments, starts, ends)]


def decode_runs(
    networks: dict[str, Network], data: JobData, runs: list[Run], decode: DecodeConfig, missing: str = "error"
) -> Hypotheses:
    """Every track's hypotheses for ``runs`` (the track's features of each run); ``missing``:
    the job's missing-reading policy. With ``missing=drop_frames`` a run's features hold its
    complete frames only (``TrackFeatures.kept``), and its hypotheses are mapped back onto every
    frame of its reference (a run with no complete frame gets no segment)."""
    out: Hypotheses = {}
    for track, net in networks.items():
        feats = data.features[track]
        xs = [feats.frames[r.run_id] for r in runs]
        todo = [i for i, x in enumerate(xs) if x.shape[0] > 0]
        segs = decode_frames(
            net, [xs[i] for i in todo], decode.batch_size, decode.beam, decode.device, model_policy(missing)
        )
        hyps: list[list[RecognizedSegment]] = [[] for _ in runs]
        for i, h in zip(todo, segs):
            rid = runs[i].run_id
            hyps[i] = on_all_frames(h, feats.kept[rid], feats.prepared[rid].n_frames) if rid in feats.kept else h
        out[track] = hyps
    return out
