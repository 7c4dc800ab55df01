"""The hybrid HMM2 / network recognition job (``hybrid`` set; ``experiment=*_hybrid``; the
recogniser's own pieces - decoding, checkpoints - are :mod:`hmm2torch.recognition.hybrid`): the
recognition pipeline's data, evaluate and report stages around another train stage.

For every track, measured in one run on the same split and features:

* ``gaussian`` - the Gaussian-mixture recogniser as the plain job's train stage trains it (segment
  EM and the grammar), at the configured operating point;
* ``random_forest`` - a per-frame random forest (scikit-learn, ``hybrid.forest_trees`` trees)
  on the raw sensor frames, its frame labels cut into segments (no HMM);
* ``forest_hmm2`` - the frozen forest (on the features) as scaled-likelihood emissions of the
  hybrid HMM2s (:class:`~hmm2torch.neural.FrozenClassifierEmission`), transitions by EM;
* ``hybrid`` - the network emission (:class:`~hmm2torch.neural.NeuralEmission`) trained at frame
  level on forced alignments, optionally then by sequence training (MMI or ML), transitions by
  EM with the network fixed; with ``hybrid.expert_weight_grid`` decoded as a product of experts
  with the frozen forest's posteriors (:class:`~hmm2torch.neural.ExpertProductEmission`, the
  weight chosen with the point; the checkpoint holds the network alone and records the weight).

Decode-time settings of the HMM2 systems (entry penalty, prior scale alpha, emission scale
``hybrid.scale_grid``) are chosen on a
validation split of the training part (the last ``hybrid.val_fraction`` of the training runs,
or of the training run in time), never on the test part, by the protocol's operating-point rule
(``hybrid.point_criterion``: by default ``protocol.best_row``, recognised - inserted, ties by frame
accuracy; or frame accuracy first), and so is the frame decoder (``hybrid.decoder_grid``: the
Viterbi path and / or the maximum-posterior-marginal labelling); with ``hybrid.refit`` the
network and the forest are then retrained on the whole training part (the network for the chosen
number of epochs: by default the fit part's network trained on, with ``hybrid.refit_from:
scratch`` a new network trained as the fit part's was, its normalisation and bins from the whole
training part). Frame accuracy and segment scores of every system go to a table, summary.json,
the job's TensorBoard logger and one safe checkpoint per track (``recognition.hybrid.save_hybrid``).

Under ``trainer=ddp`` / ``slurm`` the network's frame and sequence training are shared out over
the processes (each computes its share of every global batch: the network of one process); the
alignments, transition EM, forests and decodes run whole on every process.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from ..corpora import Corpus
from ..neural import ExpertProductEmission, FrozenClassifierEmission, NeuralEmission
from ..recognition.embedded import label_sequence
from ..recognition.grammar import Grammar, sequence_grammar
from ..recognition.hybrid import DECODERS, decode_runs, drop_self_edges, frame_segments, save_hybrid
from ..recognition.network import compile_network
from ..recognition.places import PAIR_IGNORE
from ..recognition.protocol import best_row
from ..recognition.scoring import ScoreTable, events_from_segments, format_confusion, format_global, score
from ..training.hybrid import (
    HybridModels,
    Seg,
    SequenceTarget,
    align,
    build_hybrid_models,
    chunk_runs,
    fit_transitions,
    frame_train,
    sequence_train,
    split_runs,
    state_counts,
    train_frames,
    uniform_alignment,
)
from .config import HybridConfig, HybridSequenceConfig, RecognizeConfig, plain, to_recognize_config
from .recognize import report
from .recognize.cache import Cache
from .recognize.data import JobData, missing_summary, prepare_data, split_in_time
from .recognize.evaluate import frame_accuracy, score_runs
from .recognize.train import TrainContext, job_logger, segment_em, track_grammar

__all__ = ["HybridResult", "run_hybrid", "validation_corpus", "format_comparison", "HYBRID_POINT_TIES"]

log = logging.getLogger("hmm2torch.recognition")

SYSTEMS = ("gaussian", "random_forest", "forest_hmm2", "hybrid")
# the refit's network: the fit part's network trained on, or a new one trained from scratch
REFIT_FROM = ("trained", "scratch")
# the operating point of the hybrid systems: recognised - inserted, then frame accuracy (exact)
HYBRID_POINT_TIES = ("frame_accuracy",)


def validation_corpus(
    source: str = "hmm2torch.experiments.recognize.wall_following_corpus",
    validation_fraction: float = 0.25,
    snap: bool = True,
    **source_kwargs,
) -> Corpus:
    """The corpus of a model-selection run: ``source(**source_kwargs)``'s training part only,
    its last ``validation_fraction`` held out as ``test`` (the last runs when there are at least
    4 training runs, else the end of every training run in time, cut at a segment boundary when
    ``snap``, which is also given to a source that takes it); the source's test part is dropped,
    so nothing chosen on this corpus has seen it."""
    import importlib
    import inspect

    if not 0 < float(validation_fraction) < 1:
        raise ValueError(f"validation_fraction: expected a value in (0, 1), got {validation_fraction!r}")
    mod, _, fn = str(source).rpartition(".")
    try:
        factory = getattr(importlib.import_module(mod), fn)
    except (ImportError, AttributeError, ValueError) as exc:
        raise ValueError(f"source: cannot import {source!r}: {exc}") from exc
    if "snap" in inspect.signature(factory).parameters:
        source_kwargs["snap"] = snap
    c: Corpus = factory(**source_kwargs)
    train = c.split_runs("train")
    if not train:
        raise ValueError(f"source: corpus {c.name!r} has no training runs")
    if len(train) >= 4:
        k = max(1, int(round(float(validation_fraction) * len(train))))
        fit, held = train[:-k], train[-k:]
    else:
        parts = [split_in_time(r, 1.0 - float(validation_fraction), snap=snap, suffixes=("fit", "val")) for r in train]
        fit, held = [p[0] for p in parts], [p[1] for p in parts]
    return Corpus(
        name=f"{c.name}_validation",
        sensors=c.sensors,
        label_sets=c.label_sets,
        runs=fit + held,
        splits={"train": [r.run_id for r in fit], "test": [r.run_id for r in held]},
        generator={**c.generator, "validation_of": str(source), "validation_fraction": float(validation_fraction)},
        seed=c.seed,
        frame_period=c.frame_period,
        aux_units=dict(c.aux_units),
    )


def score_track(cfg: RecognizeConfig, refs_by_run: list, hyps_by_run: list, track: str) -> ScoreTable:
    """One track's segments scored run by run (no paired-place rule, no insertion widths): the
    validation score of the hybrid systems' operating point."""
    rec = cfg.recognition
    background = list(rec.background)
    items = [
        (f"{k}/{track}", events_from_segments(r, background), events_from_segments(h, background))
        for k, (r, h) in enumerate(zip(refs_by_run, hyps_by_run))
    ]
    return score(
        items,
        list(rec.scored_labels),
        tolerance=int(rec.tolerance),
        min_insertion_width=float(rec.min_insertion_width),
        ignore=[PAIR_IGNORE],
    )


@dataclass
class HybridPoint:
    """An HMM2 system's chosen entry penalty, prior scale, frame decoder and emission scale, and
    its validation rows."""

    entry_penalty: float
    alpha: float
    rows: list[dict]
    decoder: str = "viterbi"
    scale: float = 1.0


POINT_CRITERIA = ("segments", "frames")


def best_point_row(rows: list[dict], criterion: str) -> dict:
    """The best validation row under ``hybrid.point_criterion``: ``segments`` is
    ``protocol.best_row`` (recognised - inserted, then frame accuracy, exact), ``frames`` frame
    accuracy, then recognised - inserted; then the first row of the grid order."""
    if criterion == "segments":
        return dict(best_row(rows, "accuracy", ties=HYBRID_POINT_TIES, digits=None))
    if criterion == "frames":
        return max(rows, key=lambda r: (r["frame_accuracy"], r["recognized"] - r["inserted"]))
    raise ValueError(f"hybrid.point_criterion: expected one of {list(POINT_CRITERIA)}, got {criterion!r}")


def choose_hybrid_point(
    cfg: RecognizeConfig, grammar: Grammar, hm: HybridModels, val_runs: list, track: str
) -> HybridPoint:
    """Every (alpha, emission scale, entry penalty, decoder) of the grids decoded on the
    validation runs; the best row by ``hybrid.point_criterion`` (``segments``: recognised -
    inserted, then frame accuracy; ``frames``: frame accuracy, then recognised - inserted; then
    the first row of the grid order). ``hm.shared.alpha`` and ``scale`` are left as they were."""
    hybrid_cfg = cfg.hybrid
    criterion = str(hybrid_cfg.point_criterion)
    if criterion not in POINT_CRITERIA:
        raise ValueError(f"hybrid.point_criterion: expected one of {list(POINT_CRITERIA)}, got {criterion!r}")
    decoders = [str(d) for d in hybrid_cfg.decoder_grid]
    bad = [d for d in decoders if d not in DECODERS]
    if bad or not decoders:
        raise ValueError(f"hybrid.decoder_grid: expected values of {list(DECODERS)}, got {decoders!r}")
    scales = [float(v) for v in hybrid_cfg.scale_grid]
    if not scales or not all(math.isfinite(v) and v > 0 for v in scales):
        raise ValueError(f"hybrid.scale_grid: expected finite positive values, got {scales!r}")
    scale = float(cfg.recognition.grammar_scale)
    rows = []
    old_alpha, old_scale = hm.shared.alpha, hm.shared.scale
    refs = [segs for _, segs in val_runs]
    # one network per entry penalty: alpha and the emission scale live in the shared emission
    nets = {
        float(pen): hm.attach(compile_network(grammar, hm.models, entry_penalty=float(pen), grammar_scale=scale))
        for pen in hybrid_cfg.penalty_grid
    }
    try:
        for a in hybrid_cfg.alpha_grid:
            hm.shared.alpha = float(a)
            for s in scales:
                hm.shared.scale = s
                for pen in hybrid_cfg.penalty_grid:
                    net = nets[float(pen)]
                    for dec in decoders:
                        hyps = decode_runs(net, [x for x, _ in val_runs], hm.shared, decoder=dec)
                        rates = score_track(cfg, refs, hyps, track).rates()
                        rows.append(
                            {
                                "decoder": dec,
                                "alpha": float(a),
                                "scale": s,
                                "entry_penalty": float(pen),
                                "frame_accuracy": frame_accuracy(refs, hyps),
                                **rates,
                            }
                        )
    finally:
        hm.shared.alpha, hm.shared.scale = old_alpha, old_scale
    best = best_point_row(rows, criterion)
    return HybridPoint(best["entry_penalty"], best["alpha"], rows, best["decoder"], best["scale"])


def with_emission(hm: HybridModels, emission) -> HybridModels:
    """The same label models scoring their states with another shared emission (``attach``)."""
    return HybridModels(hm.labels, hm.offsets, emission, hm.models, hm.sizes)


def choose_expert_point(
    cfg: RecognizeConfig,
    grammar: Grammar,
    hm: HybridModels,
    val_runs: list,
    track: str,
    expert: FrozenClassifierEmission,
) -> tuple[HybridPoint, float]:
    """The network hybrid's point with the weight of a frozen classifier's posteriors as a
    second expert (``hybrid.expert_weight_grid``; weight 0: the network alone, without the
    classifier): every weight's grid decoded on the validation runs, the best row of all of them
    by the point rule (the grid order weight-major). Returns the point (its rows carry
    ``expert_weight``) and the chosen weight."""
    weights = [float(w) for w in cfg.hybrid.expert_weight_grid]
    if not weights or not all(math.isfinite(w) and w >= 0 for w in weights):
        raise ValueError(f"hybrid.expert_weight_grid: expected finite non-negative values, got {weights!r}")
    rows = []
    for w in weights:
        em = hm.shared if w == 0 else ExpertProductEmission(hm.shared, expert, w)
        p = choose_hybrid_point(cfg, grammar, hm if w == 0 else with_emission(hm, em), val_runs, track)
        rows += [{"expert_weight": w, **r} for r in p.rows]
    best = best_point_row(rows, str(cfg.hybrid.point_criterion))
    point = HybridPoint(best["entry_penalty"], best["alpha"], rows, best["decoder"], best["scale"])
    return point, float(best["expert_weight"])


def _sequence_targets(hm: HybridModels, runs, chunk_frames: int) -> list[SequenceTarget]:
    out = []
    number = {lab: k for k, lab in enumerate(hm.labels)}
    for x, segs in chunk_runs(runs, chunk_frames):
        segs = [s for s in segs if s.label in hm.offsets]
        if not segs:
            continue
        net = compile_network(sequence_grammar(label_sequence(segs)), hm.models)
        frame_labels = torch.full((x.shape[0],), -1, dtype=torch.long)
        for s in segs:
            frame_labels[max(int(s.start), 0) : min(int(s.end), x.shape[0])] = number[s.label]
        out.append(SequenceTarget(x, net.model.log_params(), hm.composite_index(net), frame_labels))
    return out


def _sequence(
    hm: HybridModels,
    runs,
    grammar: Grammar,
    sq: HybridSequenceConfig,
    log_dir: str,
    name: str,
    val_runs=None,
    n_epochs: int | None = None,
) -> list[dict]:
    """Sequence training of the shared network on chunks of ``runs`` (denominator: the free
    grammar) for ``n_epochs`` (default ``sq.n_epochs``); with ``sq.patience`` and ``val_runs``
    the validation objective on their chunks stops it early and chooses its epoch."""
    targets = _sequence_targets(hm, runs, sq.chunk_frames)
    validated = sq.patience is not None and bool(val_runs)
    val_targets = _sequence_targets(hm, val_runs, sq.chunk_frames) if validated else None
    den = compile_network(grammar, hm.models)
    return sequence_train(
        hm.shared,
        targets,
        den.model.log_params(),
        hm.composite_index(den),
        objective=sq.objective,
        n_epochs=sq.n_epochs if n_epochs is None else n_epochs,
        lr=sq.lr,
        batch_size=sq.batch_size,
        weight_decay=sq.weight_decay,
        log_dir=log_dir,
        name=name,
        boost=float(sq.boost),
        frame_weight=float(sq.frame_weight),
        state_labels=torch.tensor([hm.labels.index(lab) for lab in hm.state_labels()]),
        val_targets=val_targets or None,
        patience=sq.patience if val_targets else None,
    )


def _frame_labels(n_frames: int, segs) -> np.ndarray:
    y = np.full(n_frames, "", dtype=object)
    for s in segs:
        y[s.start : s.end] = s.label
    return y


def _forest(hybrid_cfg: HybridConfig, seed: int):
    from sklearn.ensemble import RandomForestClassifier

    return RandomForestClassifier(hybrid_cfg.forest_trees, random_state=seed, n_jobs=hybrid_cfg.forest_jobs)


def _build_network_emission(hybrid_cfg: HybridConfig, n_states: int, n_features: int) -> NeuralEmission:
    from hydra.utils import instantiate

    shared = instantiate(hybrid_cfg.emission, _convert_="all")
    if not isinstance(shared, NeuralEmission) and callable(shared):  # a _partial_ factory
        shared = shared(n_states=n_states, n_features=n_features)
    if not isinstance(shared, NeuralEmission):
        raise ValueError(f"hybrid.emission: expected a NeuralEmission factory, got {type(shared).__name__}")
    return shared


@dataclass
class HybridTrack:
    """The hybrid train stage's result for one track: each system's test hypotheses, the
    validation sweeps and chosen points, the training histories, the checkpoint written."""

    hyps: dict[str, list]
    sweeps: dict[str, Any]
    history: dict[str, Any]
    checkpoint: str
    timings: dict[str, float] = field(default_factory=dict)


def train_hybrid_track(cfg: RecognizeConfig, data: JobData, track: str, out_dir: str) -> HybridTrack:
    """The four systems of one track, trained and decoded on the test runs."""
    hybrid_cfg, hmm, em, seed = cfg.hybrid, cfg.hmm, cfg.em, cfg.seed
    if hybrid_cfg.refit_from not in REFIT_FROM:
        raise ValueError(f"hybrid.refit_from: expected one of {REFIT_FROM}, got {hybrid_cfg.refit_from!r}")
    if not float(hybrid_cfg.refit_epochs_scale) > 0:
        raise ValueError(f"hybrid.refit_epochs_scale: expected a positive value, got {hybrid_cfg.refit_epochs_scale}")
    tb_dir = os.path.join(out_dir, "tb", track)
    # the network's frame trainings checkpoint every epoch here: a rerun in the run folder resumes
    ckpt_dir = os.path.join(out_dir, "checkpoints", track)
    feats = data.features[track]
    timings = {"gaussian_s": 0.0, "forest_s": 0.0, "hybrid_train_s": 0.0, "hybrid_decode_s": 0.0}
    xs_test = [feats.frames[r.run_id] for r in data.test_runs]
    train_all = [
        (feats.frames[r.run_id], [Seg(s.start, s.end, s.label) for s in feats.prepared[r.run_id].tracks[track]])
        for r in data.train_runs
    ]
    hyps: dict[str, list] = {}
    # ---- Gaussian recogniser (the plain job's segment EM and grammar)
    t0 = time.perf_counter()
    gaussian, _, _ = segment_em(cfg, data, track, TrainContext(out_dir))
    grammar = track_grammar(cfg.recognition, track, list(gaussian), [label_sequence(s) for _, s in train_all])
    # one-state hybrid models: their grammar has no node self-edges
    hybrid_grammar = drop_self_edges(grammar) if hybrid_cfg.n_states == 1 else grammar
    scale = float(cfg.recognition.grammar_scale)
    net = compile_network(grammar, gaussian, entry_penalty=plain(cfg.recognition.entry_penalty), grammar_scale=scale)
    hyps["gaussian"] = decode_runs(net, xs_test)
    timings["gaussian_s"] += time.perf_counter() - t0
    labels = list(gaussian)
    # ---- validation split of the training part
    fit_runs, val_runs = split_runs(train_all, float(hybrid_cfg.val_fraction))
    sizes = {lab: hybrid_cfg.n_states for lab in labels}
    n_features = xs_test[0].shape[1]
    # ---- per-frame random forest on the raw frames of the part the other systems' test models
    # train on: all of the training part with hybrid.refit, else its fit part
    t0 = time.perf_counter()
    raw_runs = [
        (
            torch.as_tensor(np.asarray(r.frames, dtype=np.float64)),
            [Seg(s.start, s.end, s.label) for s in r.tracks[track]],
        )
        for r in data.train_runs
    ]
    if not hybrid_cfg.refit:
        raw_runs = split_runs(raw_runs, float(hybrid_cfg.val_fraction))[0]
    raw_train = np.concatenate([x.numpy() for x, _ in raw_runs])
    y_train = np.concatenate([_frame_labels(x.shape[0], segs) for x, segs in raw_runs])
    keep = y_train != ""
    raw_forest = _forest(hybrid_cfg, seed).fit(raw_train[keep], y_train[keep].astype(str))
    hyps["random_forest"] = [
        frame_segments(raw_forest.predict(np.asarray(r.frames, dtype=np.float64))) for r in data.test_runs
    ]

    # ---- the frozen forest (on the features) as HMM2 emissions
    def forest_on(runs_xy):
        x = torch.cat([x for x, _ in runs_xy]).numpy()
        y = np.concatenate([_frame_labels(x.shape[0], s) for x, s in runs_xy])
        k = np.isin(y, labels)
        return _forest(hybrid_cfg, seed).fit(x[k], y[k].astype(str))

    state_classes = [lab for lab in labels for _ in range(sizes[lab])]
    fit_forest = forest_on(fit_runs)
    # the same forest frame by frame on the validation runs (no HMM): the per-frame reference there
    val_refs = [segs for _, segs in val_runs]
    val_forest = [frame_segments(fit_forest.predict(x.numpy())) for x, _ in val_runs]
    forest_validation = {
        "frame_accuracy": frame_accuracy(val_refs, val_forest),
        **score_track(cfg, val_refs, val_forest, track).rates(),
    }
    frozen = FrozenClassifierEmission(fit_forest, n_features, state_classes, unknown_classes="floor")
    forest_models = build_hybrid_models(frozen, labels, sizes, topology=hmm.topology, skip=hmm.skip)
    frozen.set_priors(state_counts(forest_models, uniform_alignment(forest_models, fit_runs)))
    fit_transitions(forest_models, fit_runs, hybrid_cfg.transition_iter, em.normalization)
    forest_point = choose_hybrid_point(cfg, hybrid_grammar, forest_models, val_runs, track)
    if hybrid_cfg.refit:
        frozen.set_classifier(forest_on(train_all))
    frozen.alpha, frozen.scale = forest_point.alpha, forest_point.scale
    net = forest_models.attach(
        compile_network(
            hybrid_grammar, forest_models.models, entry_penalty=forest_point.entry_penalty, grammar_scale=scale
        )
    )
    hyps["forest_hmm2"] = decode_runs(net, xs_test, frozen, decoder=forest_point.decoder)
    timings["forest_s"] += time.perf_counter() - t0
    # ---- the network hybrid
    t0 = time.perf_counter()
    shared = _build_network_emission(hybrid_cfg, sum(sizes.values()), n_features)
    from_gaussian = hybrid_cfg.n_states == hmm.n_states
    hm = build_hybrid_models(
        shared, labels, sizes, topology=hmm.topology, skip=hmm.skip, init_from=gaussian if from_gaussian else None
    )
    initial = gaussian if (from_gaussian and hybrid_cfg.initial == "gaussian") else "uniform"
    train_kw = plain(hybrid_cfg.train)
    rounds = frame_train(
        hm,
        fit_runs,
        val_runs,
        n_rounds=hybrid_cfg.n_rounds,
        initial=initial,
        transition_iter=hybrid_cfg.transition_iter,
        normalization=em.normalization,
        log_dir=tb_dir,
        checkpoint_dir=os.path.join(ckpt_dir, "frames"),
        seed=seed,
        **train_kw,
    )
    seq_history, refit_rounds = [], []
    if hybrid_cfg.sequence is not None and hybrid_cfg.sequence.objective:
        seq_history = _sequence(hm, fit_runs, hybrid_grammar, hybrid_cfg.sequence, tb_dir, "sequence", val_runs)
    # the point, and with hybrid.expert_weight_grid the weight of the forest expert (the fit
    # part's forest on the validation runs, the test model's forest on the test runs)
    point, expert_weight = choose_expert_point(
        cfg,
        hybrid_grammar,
        hm,
        val_runs,
        track,
        FrozenClassifierEmission(fit_forest, n_features, state_classes, unknown_classes="floor"),
    )
    if hybrid_cfg.refit:
        epochs = max(1, round(float(hybrid_cfg.refit_epochs_scale) * (max(h["best_epoch"] for h in rounds) + 1)))
        kw = {k: v for k, v in train_kw.items() if k not in ("max_epochs", "patience")}
        if hybrid_cfg.refit_from == "scratch":
            # a new network (the same draw), normalisation, bins, priors and transitions from the
            # whole training part, trained as the fit part's network was (the same rounds and
            # learning-rate schedule, stopped at the chosen epochs)
            shared = _build_network_emission(hybrid_cfg, sum(sizes.values()), n_features)
            hm = build_hybrid_models(
                shared,
                labels,
                sizes,
                topology=hmm.topology,
                skip=hmm.skip,
                init_from=gaussian if from_gaussian else None,
            )
            refit_rounds = frame_train(
                hm,
                train_all,
                None,
                n_rounds=hybrid_cfg.n_rounds,
                initial=initial,
                transition_iter=hybrid_cfg.transition_iter,
                normalization=em.normalization,
                log_dir=tb_dir,
                checkpoint_dir=os.path.join(ckpt_dir, "refit_scratch"),
                seed=seed,
                max_epochs=epochs,
                schedule_epochs=max(epochs, int(train_kw.get("max_epochs", epochs))),
                **kw,
            )
        else:
            targets_all = align(hm, train_all)
            shared.set_priors(state_counts(hm, targets_all))
            refit_rounds = [
                train_frames(
                    shared,
                    [x for x, _ in train_all],
                    targets_all,
                    max_epochs=epochs,
                    log_dir=tb_dir,
                    name="refit",
                    checkpoint_dir=os.path.join(ckpt_dir, "refit"),
                    seed=seed,
                    **kw,
                )
            ]
        if hybrid_cfg.sequence is not None and hybrid_cfg.sequence.objective:
            chosen = seq_history[-1].get("best_epoch") if seq_history else None  # validated: the chosen epochs
            seq_epochs = None if chosen is None else chosen + 1
            _sequence(hm, train_all, hybrid_grammar, hybrid_cfg.sequence, tb_dir, "refit_seq", n_epochs=seq_epochs)
        fit_transitions(hm, train_all, hybrid_cfg.transition_iter, em.normalization)
    timings["hybrid_train_s"] += time.perf_counter() - t0
    shared.alpha, shared.scale = point.alpha, point.scale
    decode_hm = hm
    if expert_weight > 0:
        expert = FrozenClassifierEmission(frozen.classifier, n_features, state_classes, unknown_classes="floor")
        decode_hm = with_emission(hm, ExpertProductEmission(shared, expert, expert_weight))
    net = decode_hm.attach(
        compile_network(hybrid_grammar, hm.models, entry_penalty=point.entry_penalty, grammar_scale=scale)
    )
    t0 = time.perf_counter()
    hyps["hybrid"] = decode_runs(net, xs_test, decode_hm.shared, decoder=point.decoder)
    timings["hybrid_decode_s"] += time.perf_counter() - t0
    sweeps = {
        "hybrid": point.rows,
        "forest_hmm2": forest_point.rows,
        "random_forest_features": forest_validation,  # the fit part's forest per frame, validation runs
        "random_forest_train_frames": int(keep.sum()),  # the frames the per-frame forest trained on
        "chosen": {
            "hybrid": {
                "entry_penalty": point.entry_penalty,
                "alpha": point.alpha,
                "decoder": point.decoder,
                "scale": point.scale,
                "expert_weight": expert_weight,
            },
            "forest_hmm2": {
                "entry_penalty": forest_point.entry_penalty,
                "alpha": forest_point.alpha,
                "decoder": forest_point.decoder,
                "scale": forest_point.scale,
            },
        },
    }
    ckpt = save_hybrid(
        os.path.join(out_dir, f"hybrid_{track}.pt"),
        hm,
        hybrid_grammar,
        extra={
            "entry_penalty": point.entry_penalty,
            "alpha": point.alpha,
            "decoder": point.decoder,
            "scale": point.scale,
            # > 0: the job decoded with the network times the forest expert, which this
            # checkpoint cannot hold (recognition.hybrid.load_hybrid refuses it unless network_only)
            "expert_weight": expert_weight,
            "pipeline": feats.pipeline.state_dict() if hasattr(feats.pipeline, "state_dict") else None,
        },
    )
    history = {"frame_rounds": rounds, "sequence": seq_history, "refit_rounds": refit_rounds}
    return HybridTrack(hyps, sweeps, history, ckpt, timings)


def _table_row(system: str, track: str, table: ScoreTable, accuracy: float) -> dict:
    return {
        "system": system,
        "track": track,
        "frame_accuracy": 100.0 * accuracy,
        **table.rates(),
        **{f"n_{k}": v for k, v in table.totals.items()},
    }


def format_comparison(rows: list[dict], title: str) -> str:
    head = (
        f"{'system':<16}{'track':<10}{'frame acc %':>12}{'recognised %':>14}{'substituted %':>15}"
        f"{'deleted %':>11}{'inserted %':>12}"
    )
    lines = [title, head, "-" * len(head)]
    for r in rows:
        lines.append(
            f"{r['system']:<16}{r['track']:<10}{r['frame_accuracy']:>12.2f}{r['recognized']:>14.1f}"
            f"{r['substituted']:>15.1f}{r['deleted']:>11.1f}{r['inserted']:>12.1f}"
        )
    return "\n".join(lines)


@dataclass
class HybridResult:
    rows: list[dict]
    text: str
    summary: dict[str, Any]
    checkpoints: dict[str, str]
    tables: dict[str, ScoreTable]

    @property
    def table(self) -> ScoreTable:
        """The hybrid system's test table."""
        return self.tables["hybrid"]


def run_hybrid(cfg: Any) -> HybridResult:
    """data -> hybrid train stage (per track: the four systems, decoded on the test runs) ->
    evaluate (every system scored as the plain job scores) -> report."""
    cfg = to_recognize_config(cfg)
    if cfg.hybrid is None:
        raise ValueError("hybrid: the hybrid job needs the hybrid node (experiment=*_hybrid)")
    t_start = time.perf_counter()
    out_dir = cfg.output_dir or os.getcwd()
    os.makedirs(out_dir, exist_ok=True)
    torch.manual_seed(cfg.seed)
    data = prepare_data(cfg, Cache(None), hold_out=False)  # the hybrid holds out the end of its training part
    timings: dict[str, float] = {"corpus_s": data.timings["corpus_s"]}
    per_track = {track: train_hybrid_track(cfg, data, track, out_dir) for track in data.tracks}
    for k in ("gaussian_s", "forest_s", "hybrid_train_s", "hybrid_decode_s"):
        timings[k] = sum(t.timings[k] for t in per_track.values())
    decode_frames = sum(data.features[t].frames[r.run_id].shape[0] for t in data.tracks for r in data.test_runs)
    tracks, test_runs = data.tracks, data.test_runs
    rows, tables = [], {}
    for system in SYSTEMS:
        hyps = {t: per_track[t].hyps[system] for t in tracks}
        tables[system] = score_runs(cfg.recognition, data.features, test_runs, hyps)
        refs = {t: [data.features[t].prepared[r.run_id].tracks[t] for r in test_runs] for t in tracks}
        accuracy = {t: frame_accuracy(refs[t], hyps[t]) for t in tracks}
        n_frames = {t: sum(s.end - s.start for segs in refs[t] for s in segs) for t in tracks}
        overall = sum(accuracy[t] * n_frames[t] for t in tracks) / max(1, sum(n_frames.values()))
        rows.append(
            {
                **_table_row(system, "+".join(tracks), tables[system], overall),
                "frame_accuracy_per_track": {t: 100.0 * a for t, a in accuracy.items()},
            }
        )
    timings["total_s"] = time.perf_counter() - t_start
    timings["hybrid_decode_frames_per_s"] = decode_frames / max(timings["hybrid_decode_s"], 1e-9)
    name = cfg.name
    text = format_comparison(rows, f"{name}: test part, every system measured in this run")
    for system in ("hybrid", "gaussian"):
        text += (
            "\n\n"
            + format_confusion(tables[system], None, title=f"{system} {name}")
            + "\n\n"
            + format_global(tables[system], title=f"{system} {name}")
        )
    sweeps = {t: per_track[t].sweeps for t in tracks}
    checkpoints = {t: per_track[t].checkpoint for t in tracks}
    text += "\n\nchosen on the validation split: " + json.dumps({t: s["chosen"] for t, s in sweeps.items()})
    print(text)
    os.makedirs(os.path.join(out_dir, "tables"), exist_ok=True)
    with open(os.path.join(out_dir, "tables", f"{name}.txt"), "w") as f:
        f.write(text + "\n")
    summary = {
        "name": name,
        "rows": rows,
        "validation_sweeps": sweeps,
        "training": {t: per_track[t].history for t in tracks},
        "timings": timings,
        "hybrid": plain(cfg.hybrid),
        "hmm": plain(cfg.hmm),
        "em": plain(cfg.em),
        "checkpoints": checkpoints,
        "missing": missing_summary(cfg.missing, data.missing_readings),
    }
    report.write_json(os.path.join(out_dir, "summary.json"), summary)
    _log_tables(job_logger(cfg.logger, out_dir), text, rows)
    if cfg.docs.section:
        report.write_report(out_dir, [report.docs_fragment(cfg, cfg.docs.section, text)])
    print(
        f"\n{name}: {timings['total_s']:.1f} s (gaussian {timings['gaussian_s']:.1f}, forest {timings['forest_s']:.1f}, "
        f"hybrid training {timings['hybrid_train_s']:.1f}, hybrid decoding {timings['hybrid_decode_s']:.2f} s); "
        f"outputs in {out_dir}"
    )
    return HybridResult(rows, text, summary, checkpoints, tables)


def _log_tables(logger, text: str, rows: list[dict]) -> None:
    """The comparison in the job's logger: one ``test/<track>/<system>/<rate>`` per row, and
    the tables as text (TensorBoard)."""
    if logger is None:
        return
    metrics = {
        f"test/{r['track']}/{r['system']}/{k}": float(r[k])
        for r in rows
        for k in ("frame_accuracy", "recognized", "inserted")
    }
    logger.log_metrics(metrics, step=0)
    if report.is_tensorboard(logger):
        logger.experiment.add_text("test/tables", "<pre>" + text + "</pre>")
        logger.experiment.flush()
    else:
        logger.save()
