"""The decode stage: runs through each track's network in length-sorted batches.
``decode_runs(networks, data, runs, decode) -> {track: [segments of each run]}``."""

from __future__ import annotations

import numpy as np
import torch

from ...corpora.core import Run
from ...recognition.decode import RecognizedSegment, recognize
from ...recognition.network import Network
from ..config import DecodeConfig
from .data import JobData

__all__ = ["Hypotheses", "decode_frames", "decode_runs"]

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


def decode_runs(
    networks: dict[str, Network], data: JobData, runs: list[Run], decode: DecodeConfig, missing: str = "error"
) -> Hypotheses:
    """Every track's hypotheses for ``runs`` (the track's features of each run); ``missing``:
    the job's missing-reading policy."""
    return {
        track: decode_frames(
            net,
            [data.features[track].frames[r.run_id] for r in runs],
            decode.batch_size,
            decode.beam,
            decode.device,
            missing,
        )
        for track, net in networks.items()
    }
