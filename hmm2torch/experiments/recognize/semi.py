"""The train stage's part under ``recognition.semi_supervised`` (a labelled fraction below 1):
the place models of a track from a share of the training runs' labels.

The stage trains as usual (segment EM, the grammar's edges, the embedded passes) on
:func:`labelled_data` (the labelled training runs only), then :func:`semi_supervised_passes`
runs ``semi_supervised.n_iter`` passes of semi-supervised EM over every training run: the
labelled runs on their label sequence with every frame clamped to its place model, the
unlabelled runs on the free grammar's network of all place models (with ``pseudo_labels:
sequence`` on the network of the label sequence that network decodes; with
``confidence_keep`` below 1 only the most confident share of them, growing to
``confidence_keep_end``); ``variance_prior`` shrinks each state's variance toward the place
models' pooled within-state variance in every pass's M-step; ``tie_means`` ties the state
means of groups of place models in the named features.

Of the ``em`` keys the passes take ``normalization`` and ``variance_floor`` (their M-step and
the floor over every training run); ``n_iter``, ``tol`` and ``embedded_iter`` apply to the
supervised training before them (``semi_supervised.n_iter`` counts the passes). The passes do
not integrate missing readings out: under ``missing: marginalise`` a job whose training runs'
features hold a missing value is refused before any training (:func:`refuse_missing_readings`)."""

from __future__ import annotations

import dataclasses
import logging

import torch

from ...model import HMM2
from ...recognition.embedded import label_sequence
from ...recognition.grammar import Grammar
from ...recognition.semi_supervised import LabelledRun, frame_labels, semi_supervised_fit
from ...training.semi_supervised import check_tied_means, labelled_runs
from ..config import RecognizeConfig
from .data import JobData, TrackFeatures

__all__ = ["labelled_run_ids", "labelled_data", "refuse_missing_readings", "semi_supervised_passes"]

log = logging.getLogger("hmm2torch.recognition")


def labelled_run_ids(cfg: RecognizeConfig, data: JobData) -> list[str]:
    """The training runs whose labels are used: drawn by ``semi_supervised.seed`` and the job's
    seed, then completed so that every place of every track has a labelled example
    (``training.semi_supervised.labelled_runs``)."""
    ss = cfg.recognition.semi_supervised
    held = [
        {(t, s.label) for t in data.tracks for s in data.features[t].prepared[r.run_id].tracks[t]}
        for r in data.train_runs
    ]
    ids = [r.run_id for r in data.train_runs]
    return labelled_runs(ids, ss.labelled_fraction, int(ss.seed) + int(cfg.seed), held)


def labelled_data(cfg: RecognizeConfig, data: JobData) -> JobData:
    """``data`` with its training split (corpus and runs) cut to the labelled runs."""
    keep = set(labelled_run_ids(cfg, data))
    runs = [r for r in data.train_runs if r.run_id in keep]
    corpus = dataclasses.replace(data.corpus, splits={**data.corpus.splits, "train": [r.run_id for r in runs]})
    return dataclasses.replace(data, corpus=corpus, train_runs=runs)


def refuse_missing_readings(cfg: RecognizeConfig, data: JobData) -> None:
    """A ``ValueError`` naming ``missing`` and ``recognition.semi_supervised`` when the passes
    would meet a missing value (NaN) in the features of a track's training runs (possible only
    under ``missing: marginalise``): they score frames by their complete densities and would
    leave such a run out of every pass. Every track is checked, so the first call refuses
    before any track trains."""
    if cfg.missing != "marginalise" or cfg.recognition.semi_supervised.n_iter <= 0:
        return
    for track in data.tracks:
        frames = data.features[track].frames
        n = {r.run_id: int(torch.isnan(frames[r.run_id]).sum()) for r in data.train_runs}
        held = sorted(run for run, k in n.items() if k)
        if held:
            raise ValueError(
                f"missing: 'marginalise': the semi-supervised passes (recognition.semi_supervised, track "
                f"{track!r}) do not marginalise missing readings, and {len(held)} training run(s) hold "
                f"{sum(n.values())} missing feature value(s) (first {held[0]!r}); set "
                "recognition.semi_supervised.labelled_fraction=1, or use complete data"
            )


def semi_supervised_passes(
    cfg: RecognizeConfig, data: JobData, track: str, models: dict[str, HMM2], grammar: Grammar
) -> list[float]:
    """``semi_supervised.n_iter`` semi-supervised EM passes of ``models`` (in place) over all
    training runs of ``data``; their log-likelihoods."""
    ss = cfg.recognition.semi_supervised
    if ss.n_iter <= 0:
        return []
    feats: TrackFeatures = data.features[track]
    keep = set(labelled_run_ids(cfg, data))
    labels = list(models)
    runs = []
    examples = {name: 0 for name in labels}  # labelled segments per place model
    for r in data.train_runs:
        x = feats.frames[r.run_id]
        if r.run_id in keep:
            segs = feats.prepared[r.run_id].tracks[track]
            runs.append(LabelledRun(x, frame_labels(segs, x.shape[0], labels), label_sequence(segs)))
            for s in segs:
                examples[s.label] = examples.get(s.label, 0) + 1
        else:
            runs.append(LabelledRun(x))
    log.info("semi-supervised %s: labelled segments per place model %s", track, examples)
    names = list(getattr(feats.pipeline, "output_names", []) or [])
    tied = []
    for k, (group, features) in enumerate(check_tied_means(ss.tie_means)):
        if not set(group) & set(labels):
            continue  # a group of another track's models
        if set(group) - set(labels):
            raise ValueError(
                f"recognition.semi_supervised.tie_means[{k}].models: {sorted(set(group) - set(labels))} "
                f"are not place models of track {track!r} (models {labels})"
            )
        if set(features) - set(names):
            raise ValueError(
                f"recognition.semi_supervised.tie_means[{k}].features: {sorted(set(features) - set(names))} "
                f"are not features of track {track!r} (features {names})"
            )
        tied.append((group, [names.index(f) for f in features]))
    res = semi_supervised_fit(
        models,
        grammar,
        runs,
        int(ss.n_iter),
        normalization=cfg.em.normalization,
        variance_floor=float(cfg.em.variance_floor),
        unlabelled_weight=float(ss.unlabelled_weight),
        unlabelled_weight_end=None if ss.unlabelled_weight_end is None else float(ss.unlabelled_weight_end),
        pseudo_labels=str(ss.pseudo_labels),
        entry_penalty=float(ss.entry_penalty),
        confidence_keep=float(ss.confidence_keep),
        confidence_keep_end=None if ss.confidence_keep_end is None else float(ss.confidence_keep_end),
        variance_prior=float(ss.variance_prior),
        variance_pool=str(ss.variance_pool),
        tied_means=tied,
    )
    log.info(
        "semi-supervised %s: %d of %d training runs labelled; passes' log-likelihoods %s",
        track,
        len(keep),
        len(runs),
        [round(v, 1) for v in res.log_likelihoods],
    )
    return res.log_likelihoods
