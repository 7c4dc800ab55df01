"""The evaluate stage: scoring decoded runs against their reference places (the paper's rules:
tolerance, insertion width, the paired place's channel rule) and frame accuracy; the test runs
decoded once at the chosen operating point, plus the diagnostic entry-penalty sweep."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from ...corpora.core import Run
from ...recognition.network import Network
from ...recognition.places import PAIR_IGNORE, channel_events
from ...recognition.protocol import grid_rows
from ...recognition.scoring import ScoreTable, distance_width, events_from_segments, score
from ..config import OperatingPointConfig, RecognitionConfig, RecognizeConfig, plain
from .compile import compile_networks
from .data import JobData, TrackFeatures
from .decode import Hypotheses, decode_runs
from .select import OperatingPoint
from .train import PlaceModels

__all__ = ["TestResult", "score_runs", "validation_grid", "frame_accuracy", "track_frame_accuracy", "evaluate_test"]


def score_runs(
    rec: RecognitionConfig, features: Mapping[str, TrackFeatures], runs: list[Run], hyps: Hypotheses
) -> ScoreTable:
    """The score table of ``hyps`` on ``runs``: every track's (the keys of ``features``, in order)
    events against its reference (the background labels are no events); with ``pair_places`` the
    two tracks' events combined into the paired place (``places.channel_events``, scored on the
    first track)."""
    tracks = list(features)
    background = list(rec.background)
    pairing = rec.pair_places
    items, widths = [], {}
    for k, r in enumerate(runs):
        prepared = features[tracks[0]].prepared[r.run_id]
        wf = (
            distance_width(prepared.aux[rec.width_column])
            if rec.width_column and rec.width_column in prepared.aux
            else None
        )
        refs = {t: events_from_segments(features[t].prepared[r.run_id].tracks[t], background) for t in tracks}
        hs = {t: events_from_segments(hyps[t][k], background) for t in tracks}
        if pairing is not None:
            first, second = pairing.tracks
            combined = channel_events(
                refs[first],
                refs[second],
                hs[first],
                hs[second],
                single=tuple(pairing.labels),
                paired=pairing.paired,
                min_overlap=float(pairing.min_overlap),
            )  # [(left channel, ...), (right channel, ...)]: named here by the pairing's tracks
            chans = [
                (track, ref_events, hyp_events) for track, (_, ref_events, hyp_events) in zip(pairing.tracks, combined)
            ]
        else:
            chans = [(t, refs[t], hs[t]) for t in tracks]
        for channel, ref_events, hyp_events in chans:
            key = f"{r.run_id}/{channel}"
            items.append((key, ref_events, hyp_events))
            if wf is not None:
                widths[key] = wf
    return score(
        items,
        list(rec.scored_labels),
        tolerance=int(rec.tolerance),
        min_insertion_width=float(rec.min_insertion_width),
        widths=widths,
        ignore=[PAIR_IGNORE],
    )


def validation_grid(cfg: RecognizeConfig, data: JobData, models: PlaceModels, grid: OperatingPointConfig) -> list[dict]:
    """The validation runs decoded and scored at every point of the grid (one row each)."""

    def evaluate(pen: float, sc: float):
        nets = compile_networks(models, pen, sc)
        return score_runs(
            cfg.recognition,
            data.features,
            data.val_runs,
            decode_runs(nets, data, data.val_runs, cfg.decode, cfg.missing),
        )

    return grid_rows(evaluate, plain(grid))


def frame_accuracy(refs: list, hyps: list) -> float:
    """Share of frames whose decoded label equals the reference label (refs: per-run segment
    lists; hyps: per-run recognised segments with .label/.start/.end)."""
    good = total = 0
    for ref, hyp in zip(refs, hyps):
        n_frames = max([s.end for s in ref] + [h.end for h in hyp] + [0])
        a = np.full(n_frames, "", dtype=object)
        b = np.full(n_frames, "\0", dtype=object)
        for s in ref:
            a[s.start : s.end] = s.label
        for h in hyp:
            b[h.start : h.end] = h.label
        good += int((a == b).sum())
        total += int(sum(s.end - s.start for s in ref))
    return good / max(total, 1)


def track_frame_accuracy(data: JobData, runs: list[Run], hyps: Hypotheses) -> dict[str, float]:
    return {
        t: frame_accuracy([data.features[t].prepared[r.run_id].tracks[t] for r in runs], hyps[t]) for t in data.tracks
    }


@dataclass
class TestResult:
    """The test runs decoded once at the chosen point: networks, hypotheses, the score table,
    frame accuracy per track, the penalty sweep's rows, the decode time and frame count."""

    networks: dict[str, Network]
    hyps: Hypotheses
    table: ScoreTable
    frame_accuracy: dict[str, float]
    sweep_rows: list[dict[str, Any]] = field(default_factory=list)
    decode_s: float = 0.0
    decode_frames: int = 0


def evaluate_test(cfg: RecognizeConfig, data: JobData, models: PlaceModels, point: OperatingPoint) -> TestResult:
    """Decode the test runs at ``point`` and score them; then the ``recognition.penalty_sweep``
    (decode and score only, at the chosen grammar scale)."""
    t0 = time.perf_counter()
    networks = compile_networks(models, point.entry_penalty, point.grammar_scale, cfg.decode.device)
    hyps = decode_runs(networks, data, data.test_runs, cfg.decode, cfg.missing)
    decode_s = time.perf_counter() - t0
    n_frames = sum(data.features[t].frames[r.run_id].shape[0] for t in data.tracks for r in data.test_runs)
    table = score_runs(cfg.recognition, data.features, data.test_runs, hyps)
    sweep = []
    for pen in cfg.recognition.penalty_sweep:
        nets = compile_networks(models, float(pen), point.grammar_scale, cfg.decode.device)
        t = score_runs(
            cfg.recognition,
            data.features,
            data.test_runs,
            decode_runs(nets, data, data.test_runs, cfg.decode, cfg.missing),
        )
        sweep.append({"entry_penalty": float(pen), **t.rates(), **{f"n_{k}": v for k, v in t.totals.items()}})
    return TestResult(
        networks, hyps, table, track_frame_accuracy(data, data.test_runs, hyps), sweep, decode_s, n_frames
    )
