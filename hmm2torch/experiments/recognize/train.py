"""The train stage: per track, the place models by Baum-Welch on their training segments (through
Lightning: callbacks, logger, resume), the grammar with its edges estimated from the training
runs, then the embedded passes on whole runs; cached by the hash of what it depends on.
``train_place_models(cfg, data, ...) -> PlaceModels``.

Each track goes through :func:`train_track`: ``segment_em`` -> ``track_grammar`` ->
``embedded_passes``, one call each. The cache holds those EM-trained models; the discriminative
fine-tuning (``recognition.discriminative``, off by default) runs after them, cached or not
(:func:`discriminative_step`)."""

from __future__ import annotations

import dataclasses
import logging
import os
import re
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch

from ...checkpoint import load_checkpoint, model_from_spec, model_spec
from ...corpora import Corpus
from ...corpora.datasets import segment_shards
from ...model import HMM2
from ...recognition.checkpoint import grammar_from_spec, grammar_spec, plain_json
from ...recognition.discriminative_lightning import fine_tune_place_models
from ...recognition.embedded import embedded_fit_lightning, label_sequence
from ...recognition.grammar import Grammar, estimate_edges, parse_grammar
from ...training.build import build_emission, build_model
from ..warmup import DecodeWarmUp, prepare_kernels
from ..config import HMMConfig, PlaceEMConfig, RecognitionConfig, RecognizeConfig, plain
from .cache import Cache
from .data import JobData, TrackFeatures, model_policy, resolve_data_path

__all__ = [
    "TrackModels",
    "PlaceModels",
    "TrainContext",
    "train_track_models",
    "segment_em",
    "track_grammar",
    "embedded_passes",
    "train_track",
    "discriminative_step",
    "model_key",
    "train_place_models",
    "job_logger",
    "track_callbacks",
    "resume_checkpoint",
]

log = logging.getLogger("hmm2torch.recognition")


@dataclass
class TrackModels:
    """One track's trained recogniser parts: label -> HMM2, the grammar over them, the last EM
    log-likelihood per frame of each model, the embedded passes' log-likelihoods (or None)."""

    models: dict[str, HMM2]
    grammar: Grammar
    fit_log_lik_per_frame: dict[str, float]
    embedded_log_lik: list[float] | None
    cached: bool = False


@dataclass
class PlaceModels:
    tracks: dict[str, TrackModels]
    timings: dict[str, float] = field(default_factory=dict)  # train_s, embedded_s

    @property
    def models(self) -> dict[str, dict[str, HMM2]]:
        return {t: tm.models for t, tm in self.tracks.items()}

    @property
    def grammars(self) -> dict[str, Grammar]:
        return {t: tm.grammar for t, tm in self.tracks.items()}


@dataclass
class TrainContext:
    """Where training writes: the run folder, the job's logger, the callbacks node (None: no
    callbacks, as in the cross-validation folds), the Lightning checkpoint of each track to resume."""

    out_dir: str
    logger: Any = None
    callbacks: Any = None
    resume: dict[str, str | None] = field(default_factory=dict)
    ckpt_path: Any = None
    progress_bar: bool = True


# segments per EM batch: each batch is padded to its longest segment and cast to the models'
# dtype on its own, so no padded copy of a label's segments exists
SEGMENT_BATCH_SIZE = 256


def train_track_models(
    corpus: Corpus,
    track: str,
    pipeline,
    hmm: HMMConfig,
    em: PlaceEMConfig,
    labels: list[str] | None = None,
    min_length: int = 1,
    *,
    callbacks: Sequence = (),
    logger=None,
    ckpt_path: str | None = None,
    val_split: str | None = None,
    progress_bar: bool = True,
    decode: DecodeWarmUp | None = None,
    run_features: Mapping[str, tuple[torch.Tensor, Any]] | None = None,
    batch_size: int = SEGMENT_BATCH_SIZE,
) -> tuple[dict[str, HMM2], dict]:
    """One left-right HMM2 (``end="exit"``) per label of ``track``, trained by Baum-Welch on its
    training segments (those of at least ``min_length`` frames) through Lightning
    (an :class:`~hmm2torch.training.lightning.EMModule` fitted by ``fit_module``: one epoch per
    EM iteration, ``em.n_iter`` of them). The segments are views of their runs' features
    (computed once per run by ``pipeline``, or ``run_features[run_id] = (frames, prepared
    run)`` where the job holds them) read batch by batch: ``batch_size`` segments padded to
    their longest, cast to the models' dtype per batch; under DDP each rank reads its own shard
    of the segments, as many batches on every rank
    (:class:`~hmm2torch.training.lightning.ShardedSequenceDataModule`). The variance floors and
    the initialisation come from statistics summed over the ranks' shards where that equals
    the in-memory initialisation (:func:`shard_setup_is_exact`), else from each label's segments
    read whole (one label at a time); the validation and final log-likelihoods are summed over
    the ranks' shards.
    ``callbacks`` and ``logger`` (tags ``train/loglik/<track>/<label>``, ...) go to its Trainer,
    which resumes from ``ckpt_path`` when given; ``val_split``: a split whose segments give the
    ``val/loglik_per_frame`` curves. Before the first progress bar the kernels of these
    models' EM, validation and (with ``decode``) embedded passes and decoding are prepared, as
    a step of its own (:func:`..warmup.prepare_kernels`). Returns (label -> model, label ->
    FitResult)."""
    from ...training.em import EMConfig
    from ...training.lightning import EMModule, ShardedSequenceDataModule, fit_module

    labels = labels or [
        lab
        for lab in corpus.label_sets[track]
        if any(s.label == lab for r in corpus.split_runs("train") for s in r.tracks.get(track, []))
    ]
    options = em.options()
    read = dict(
        pipeline=pipeline, min_length=min_length, features=run_features, allow_nan=options["missing"] == "marginalise"
    )
    train = segment_shards(corpus, track, labels, "train", **read)
    counts = np.bincount(train.labels, minlength=len(labels))
    for lab, n in zip(labels, counts):
        if n == 0:
            raise ValueError(f"label {lab!r} (track {track!r}) has no training segment of >= {min_length} frames")
    val = segment_shards(corpus, track, labels, val_split, **read) if val_split else None
    models = []
    for i in range(len(labels)):
        emission = place_emission(hmm, train.dim, seed=i)
        models.append(build_model(emission, hmm.n_states, topology=hmm.topology, skip=hmm.skip, end="exit"))
    frames = [np.bincount(d.labels, weights=d.lengths, minlength=len(labels)) for d in (train, val) if d is not None]
    largest = int(max(float(f.max()) for f in frames))  # the initialisation reads a label's segments at once
    prepare_kernels(
        models, names=labels, em=options, missing=model_policy(em.missing), decode=decode, largest_frames=largest
    )
    config = EMConfig(**options)
    dm = ShardedSequenceDataModule(
        train,
        val if val is not None and len(val) else None,
        batch_size=batch_size,
        reduced_setup=shard_setup_is_exact(models, config, train),
    )
    module = EMModule(models, names=labels, config=config, scope=track)
    with warnings.catch_warnings():
        # EM validates in its epoch hook, not in a validation_step: Lightning's advice does not apply
        warnings.filterwarnings("ignore", message=".*Skipping val loop.*")
        fit_module(
            module,
            max_epochs=em.n_iter,
            datamodule=dm,
            scope=track,
            callbacks=callbacks,
            logger=logger,
            ckpt_path=ckpt_path,
            progress_bar=progress_bar,
        )
    return dict(zip(labels, models)), dict(zip(labels, module.fit_results()))


def shard_setup_is_exact(models: Sequence[HMM2], config, train) -> bool:
    """Whether the variance floors and the initialisation from statistics summed over the
    ranks' shards (:func:`hmm2torch.training.reduced.initialise_from_shards`) equal the
    in-memory ones to round-off for ``models`` on the segments ``train``: left-right models
    with one diagonal Gaussian per state initialised by segment means (``config.init`` auto or
    left_right, no restarts), complete readings, and every state of every model given at least
    two frames by the uniform segmentation (the in-memory initialisation falls back on the
    global variance for a state with fewer)."""
    from ...emissions import GaussianMixture
    from ...training.em import is_left_right

    return (
        config.init in ("auto", "left_right")
        and config.n_init == 1
        and config.missing == "error"
        and all(int((train.lengths[train.labels == c] // int(m.n_states)).sum()) >= 2 for c, m in enumerate(models))
        and all(
            type(m.emission) is GaussianMixture
            and m.emission.n_components == 1
            and m.emission.covariance_type == "diag"
            and is_left_right(m)
            for m in models
        )
    )


def place_emission(hmm: HMMConfig, n_features: int, seed: int):
    """A place model's emission: a Gaussian mixture, or ``hmm.emission``'s factory (a partial
    node such as conf/emission/robust.yaml) with the ``hmm`` sizes."""
    kw = dict(n_components=hmm.n_components, covariance_type=hmm.covariance_type, seed=seed)
    if hmm.emission is None:
        return build_emission(hmm.n_states, n_features, **kw)
    from hydra.utils import instantiate

    factory = instantiate(hmm.emission)
    if not callable(factory):
        raise ValueError(f"hmm.emission: expected a partial emission factory (_partial_: true), got {factory!r}")
    return factory(n_states=hmm.n_states, dim=n_features, **kw)


def grammar_text(rec: RecognitionConfig, track: str) -> str:
    return rec.grammar[track] if isinstance(rec.grammar, dict) else str(rec.grammar)


def segment_em(
    cfg: RecognizeConfig, data: JobData, track: str, ctx: TrainContext
) -> tuple[dict[str, HMM2], dict[str, float], int]:
    """The place models of ``track`` by EM on their segments. Returns (models, last log-likelihood
    per frame of each, the number of EM iterations run)."""
    models, res = train_track_models(
        data.features[track].corpus or data.corpus,  # drop_frames: the track's complete frames
        track,
        data.features[track].pipeline,
        cfg.hmm,
        cfg.em,
        min_length=cfg.min_segment_length,
        callbacks=track_callbacks(ctx.callbacks, ctx.out_dir, track),
        logger=ctx.logger,
        ckpt_path=ctx.resume.get(track),
        val_split="validation" if data.val_runs else None,
        progress_bar=ctx.progress_bar,
        decode=decode_warm_up(cfg, track),
        run_features=job_run_features(data.features[track]),
    )
    fits = {
        k: (v.log_likelihoods[-1] / max(v.n_frames, 1) if v.log_likelihoods else float("nan")) for k, v in res.items()
    }
    return models, fits, max((len(v.log_likelihoods) for v in res.values()), default=0)


def job_run_features(feats: TrackFeatures) -> dict[str, tuple[torch.Tensor, Any]]:
    """The features the job holds for each run with its segments as the pipeline prepared
    them, for the segment EM to take views of (no second copy); a run whose ``prepared`` is
    the full reference of fewer feature frames (``missing=drop_frames``' held-out runs) is left
    out, so its segments come from the track's own corpus."""
    return {rid: (x, feats.prepared[rid]) for rid, x in feats.frames.items() if rid not in feats.kept}


def decode_warm_up(cfg: RecognizeConfig, track: str) -> DecodeWarmUp | None:
    """What the job decodes ``track`` with, for the kernels' warm-up: its grammar, the beam and
    whether embedded passes run (None when decoding runs off the CPU: no numba kernel)."""
    if str(cfg.decode.device) != "cpu":
        return None
    return DecodeWarmUp(grammar_text(cfg.recognition, track), cfg.decode.beam, cfg.em.embedded_iter > 0)


def track_grammar(rec: RecognitionConfig, track: str, labels: list[str], label_sequences: list[list[str]]) -> Grammar:
    """The track's grammar over ``labels``, its edges estimated from the training runs' label
    sequences when ``rec.estimate_edges``."""
    g = parse_grammar(grammar_text(rec, track), models=list(labels))
    if rec.estimate_edges:
        g = estimate_edges(g, label_sequences, smoothing=float(rec.edge_smoothing))
    return g


def embedded_passes(
    cfg: RecognizeConfig,
    models: dict[str, HMM2],
    runs_xy: list,
    track: str,
    ctx: TrainContext,
    step_offset: int,
) -> list[float] | None:
    """``em.embedded_iter`` embedded re-estimation passes of the models on whole training runs
    (``runs_xy``: (frames, label sequence) per run), in place; their log-likelihoods (None: off)."""
    if cfg.em.embedded_iter <= 0:
        return None
    from lightning.pytorch.callbacks import ModelCheckpoint

    return embedded_fit_lightning(
        models,
        runs_xy,
        cfg.em.embedded_iter,
        normalization=cfg.em.normalization,
        variance_floor=float(cfg.em.variance_floor),
        missing=model_policy(cfg.em.missing),
        scope=track,
        step_offset=step_offset,
        callbacks=[  # checkpoints only: the EM monitors (early stopping, ...) see no pass
            cb
            for cb in track_callbacks(ctx.callbacks, ctx.out_dir, f"{track}/embedded")
            if isinstance(cb, ModelCheckpoint)
        ],
        logger=ctx.logger,
        ckpt_path=_embedded_resume(ctx, track, step_offset),
    ).log_likelihoods


def _embedded_resume(ctx: TrainContext, track: str, n_em: int) -> str | None:
    """The embedded passes' checkpoint to resume from: only when the track's EM resumed at
    ``n_em`` iterations and trained none since (the passes then start from the models they
    started from in the earlier run); after further EM iterations they run anew."""
    em_ckpt = ctx.resume.get(track)
    if not em_ckpt or checkpoint_step(em_ckpt) != n_em:
        return None
    return resume_checkpoint(ctx.ckpt_path, f"{track}/embedded")


def train_track(cfg: RecognizeConfig, data: JobData, track: str, ctx: TrainContext, timings: dict) -> TrackModels:
    """Segment EM -> grammar -> embedded passes for one track; with
    ``recognition.semi_supervised`` (a labelled fraction below 1) on the labelled training runs
    only, then semi-supervised EM passes over all of them (:mod:`.semi`)."""
    if not cfg.recognition.semi_supervised.active:
        return _supervised_track(cfg, data, track, ctx, timings)
    from .semi import labelled_data, refuse_missing_readings, semi_supervised_passes

    refuse_missing_readings(cfg, data)
    tm = _supervised_track(cfg, labelled_data(cfg, data), track, ctx, timings)
    t0 = time.perf_counter()
    passes = semi_supervised_passes(cfg, data, track, tm.models, tm.grammar)
    timings["embedded_s"] += time.perf_counter() - t0
    return dataclasses.replace(tm, embedded_log_lik=(tm.embedded_log_lik or []) + passes)


def _supervised_track(cfg: RecognizeConfig, data: JobData, track: str, ctx: TrainContext, timings: dict) -> TrackModels:
    feats: TrackFeatures = data.features[track]
    t0 = time.perf_counter()
    models, fits, n_done = segment_em(cfg, data, track, ctx)
    timings["train_s"] += time.perf_counter() - t0
    seqs = [label_sequence(feats.prepared[r.run_id].tracks[track]) for r in data.train_runs]
    grammar = track_grammar(cfg.recognition, track, list(models), seqs)
    t0 = time.perf_counter()
    runs_xy = [(feats.frames[r.run_id], s) for r, s in zip(data.train_runs, seqs)]
    embedded = embedded_passes(cfg, models, runs_xy, track, ctx, n_done)
    if embedded is not None:
        timings["embedded_s"] += time.perf_counter() - t0
    return TrackModels(models, grammar, fits, embedded)


def discriminative_step(cfg: RecognizeConfig, data: JobData, track: str, tm: TrackModels, ctx: TrainContext) -> None:
    """``recognition.discriminative`` (off by default): MMI / bMMI fine-tuning of one track's
    EM-trained place models in place, on whole training runs against the free grammar, the best
    epoch chosen on the validation runs' objective."""
    feats: TrackFeatures = data.features[track]
    node = cfg.recognition.discriminative
    if getattr(node, "enabled", False) and cfg.missing == "marginalise":
        n = sum(int(torch.isnan(feats.frames[r.run_id]).sum()) for r in [*data.train_runs, *data.val_runs])
        if n:
            raise ValueError(
                f"missing: 'marginalise': the discriminative step (recognition.discriminative, track {track!r}) "
                f"does not marginalise missing readings, and its runs hold {n}; set "
                "recognition.discriminative.enabled=false or use complete data"
            )

    def runs(split: list) -> list:
        return [(feats.frames[r.run_id], feats.prepared[r.run_id].tracks[track]) for r in split]

    fine_tune_place_models(
        tm.models,
        tm.grammar,
        runs(data.train_runs),
        runs(data.val_runs),
        dataclasses.asdict(cfg.recognition.discriminative),
        out_dir=ctx.out_dir,
        scope=track,
        logger=ctx.logger,
    )


def model_key(cfg: RecognizeConfig, data: JobData, track: str, cache: Cache) -> str:
    """What a track's trained models depend on (decode-time settings are not in it)."""
    rec = cfg.recognition
    return cache.key(
        {
            "corpus": data.corpus_key,
            "track": track,
            "features": data.features[track].node,
            "hmm": {k: v for k, v in plain(cfg.hmm).items() if k != "emission" or v is not None},
            "em": plain(cfg.em),
            "grammar": grammar_text(rec, track),
            "estimate_edges": bool(rec.estimate_edges),
            "edge_smoothing": float(rec.edge_smoothing),
            "seed": int(cfg.seed),
            "min_segment_length": int(cfg.min_segment_length),
            "pair_places": plain(data.pairing),
            "opposite_places": plain(data.opposite),
            "validation_runs": data.n_val,
            "validation_fold": None if data.fold is None else [int(data.fold[0]), int(data.fold[1])],
            **({"semi_supervised": plain(rec.semi_supervised)} if rec.semi_supervised.active else {}),
        }
    )


def _state(tm: TrackModels) -> dict:
    return {
        "models": {k: model_spec(m) for k, m in tm.models.items()},
        "grammar": grammar_spec(tm.grammar),
        "fits": plain_json(tm.fit_log_lik_per_frame),
        "embedded": plain_json(tm.embedded_log_lik),
    }


def _from_state(st: dict) -> TrackModels:
    return TrackModels(
        {k: model_from_spec(s, f"cached model {k!r}") for k, s in st["models"].items()},
        grammar_from_spec(st["grammar"]),
        st["fits"],
        st["embedded"],
        cached=True,
    )


def train_place_models(cfg: RecognizeConfig, data: JobData, cache: Cache, ctx: TrainContext) -> PlaceModels:
    """Every track's models, from the cache when it holds them (``cache_dir``)."""
    timings = {"train_s": 0.0, "embedded_s": 0.0}
    tracks: dict[str, TrackModels] = {}
    for track in data.tracks:
        name = f"models_{model_key(cfg, data, track, cache)}.pt"
        tm = cache.load(name, _from_state)
        if tm is None:
            tm = train_track(cfg, data, track, ctx, timings)
            cache.save(name, _state(tm))
        discriminative_step(cfg, data, track, tm, ctx)
        tracks[track] = tm
    return PlaceModels(tracks, timings)


# ----------------------------------------------------------------------------- Lightning parts
def job_logger(node: Any, out_dir: str):
    """The job's Lightning logger from the ``logger`` group's node, writing under ``out_dir``
    whatever its ``save_dir`` (every output of the job lies in its run folder); None for
    ``logger=none`` or no node."""
    if node is None:
        return None
    from hydra.utils import instantiate

    return instantiate(node, **({"save_dir": str(out_dir)} if "save_dir" in node else {}))


def track_callbacks(node: Any, out_dir: str, track: str) -> list:
    """Fresh callbacks of the ``callbacks`` group's node for one track's Trainer; a checkpoint
    callback saves under ``<out_dir>/checkpoints/<track>`` (iter001.ckpt, ..., last.ckpt)."""
    from hydra.utils import instantiate

    out = []
    for sub in (node or {}).values():
        if sub is None:
            continue
        extra = {"dirpath": os.path.join(str(out_dir), "checkpoints", track)} if "dirpath" in sub else {}
        out.append(instantiate(sub, **extra))
    return out


def resume_checkpoint(spec: Any, track: str) -> str | None:
    """The Lightning checkpoint a track's EM resumes from, by ``ckpt_path`` (``spec``): an
    earlier run's output folder or its ``checkpoints/`` folder (each track from its
    ``<track>/last.ckpt`` there, or a later ``iterNNN.ckpt``; a track without one trains from the
    start), a checkpoint file in such a folder (its track from it, the others as from the
    folder) or a mapping ``{track: file}``. Paths as in ``resolve_data_path``; a missing one is a
    ``ValueError``."""
    if not spec:
        return None
    if isinstance(spec, dict):
        if spec.get(track) is None:
            return None
        p = resolve_data_path(spec[track])
        if not p.is_file():
            raise ValueError(f"ckpt_path.{track}: no checkpoint file {p}")
        return str(p)
    root = resolve_data_path(spec)
    if root.is_file():
        return _checkpoint_file(root, track)
    if not root.is_dir():
        raise ValueError(
            f"ckpt_path: {root} is neither a folder (an earlier run's output folder or its checkpoints/ "
            f"folder) nor a checkpoint file in one (<run>/checkpoints/<track>/iterNNN.ckpt); or give "
            f"{{track: file}}"
        )
    for d in (root / "checkpoints" / track, root / track):
        latest = _latest_checkpoint(d)
        if latest is not None:
            return latest
    log.info("ckpt_path: no %s/last.ckpt under %s: track %s trains from the start", track, root, track)
    return None


def _checkpoint_file(path: Path, track: str) -> str | None:
    """A checkpoint file of an earlier run (``<run>/checkpoints/<track>/<file>``): ``track``'s
    own resumes from it, every other track from the run's checkpoints as for a run folder."""
    folder = next((p for p in path.parents if p.name == "checkpoints"), None)
    if folder is None:
        raise ValueError(
            f"ckpt_path: {path} is not in a run's checkpoints/<track>/ folder, so its track is unknown; "
            f"give {{track: file}}"
        )
    if path.parent.relative_to(folder).as_posix() == track:
        return str(path)
    return resume_checkpoint(str(folder), track)


def checkpoint_step(path: str) -> int:
    """The global step (EM iterations done) a Lightning checkpoint was saved at (-1: none)."""
    ck = load_checkpoint(path, "training checkpoint")
    return int(ck.get("global_step", -1)) if isinstance(ck, dict) else -1


def _latest_checkpoint(folder: Path) -> str | None:
    """``last.ckpt`` of a checkpoint folder, or its ``iterNNN.ckpt`` of a later iteration (a run
    killed between writing the two)."""
    last = folder / "last.ckpt"
    if not last.is_file():
        return None
    step = checkpoint_step(str(last))
    later = [
        (int(m.group(1)), p)
        for p in folder.glob("iter*.ckpt")
        if (m := re.fullmatch(r"iter(\d+)\.ckpt", p.name)) and int(m.group(1)) > step
    ]
    return str(max(later)[1]) if later else str(last)
