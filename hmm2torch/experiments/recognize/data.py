"""The data stage: the corpus (loaded, simulated or from the cache), its places relabelled, the
validation runs split off (or one cross-validation fold held out), and every run through each
track's feature pipeline. ``prepare_data(cfg, ...) -> JobData``."""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import torch

import numpy as np

from ...corpora import Corpus, read_corpus
from ...corpora.baselines import MISSING_BASELINES, complete_frames, impute_means, keep_frames, training_means
from ...corpora.core import Run
from ...corpora.io import (
    MISSING_POLICIES,
    check_corpus_readings,
    corpus_from_state,
    corpus_state,
)
from ...recognition.places import opposite_places, pair_places, validation_fold, validation_split
from ..config import PairPlacesConfig, RecognitionConfig, RecognizeConfig, plain
from .cache import Cache

__all__ = [
    "REPO_ROOT",
    "TrackFeatures",
    "JobData",
    "start_dir",
    "resolve_data_path",
    "split_in_time",
    "wall_following_corpus",
    "load_corpus",
    "check_marginalisable",
    "check_job_missing",
    "reading_policy",
    "model_policy",
    "missing_summary",
    "place_models",
    "build_pipeline",
    "prepare_data",
    "with_seed",
]

REPO_ROOT = Path(__file__).resolve().parents[3]


def start_dir() -> Path:
    """The directory the command was started from: Hydra's original cwd inside a Hydra job (even
    with ``hydra.job.chdir=true``), the current directory otherwise."""
    from hydra.core.hydra_config import HydraConfig

    if HydraConfig.initialized():
        from hydra.utils import get_original_cwd

        return Path(get_original_cwd())
    return Path.cwd()


def resolve_data_path(path: str | os.PathLike) -> Path:
    """A data path from a config: absolute paths (and ``~``, ``$VAR``) as given; a relative path is
    looked up against the directory the command was started from, the current directory and the
    repository root (``../shared/data/...`` = the shared folder beside the clone), first existing
    wins. Returns the repo-root candidate when none exists (for the error)."""
    p = Path(os.path.expandvars(os.path.expanduser(str(path))))
    if p.is_absolute():
        return p
    for base in (start_dir(), Path(os.getcwd()), REPO_ROOT):
        if (base / p).exists():
            return (base / p).resolve()
    return (REPO_ROOT / p).resolve()


def split_in_time(run: Run, fraction: float, snap: bool = True, suffixes=("train", "test")) -> list[Run]:
    """Cut one run into two runs in time at ``fraction`` of its frames (snapped to the nearest
    segment boundary of the first track when ``snap``; ``corpora.loaders.cut_run_in_time`` with
    one cut). Segments are clipped to their part."""
    from ...corpora.loaders import cut_run_in_time

    if not 0 < float(fraction) < 1:
        raise ValueError(f"train_fraction: expected a value in (0, 1), got {fraction!r}")
    return cut_run_in_time(run, [float(fraction)], list(suffixes), snap=snap)


def wall_following_corpus(
    path: str | os.PathLike = "../shared/data/wall-following/sensor_readings_24.csv",
    train_fraction: float = 0.6,
    snap: bool = True,
) -> Corpus:
    """The real SCITOS G5 wall-following log (``corpora.loaders.load_wall_following``) as a
    train/test corpus: the first ``train_fraction`` of the run in time is ``train``, the rest
    ``test`` (cut at a command boundary). ``path`` as in ``resolve_data_path``."""
    from ...corpora.loaders import load_wall_following

    p = resolve_data_path(path)
    if not p.exists():
        raise FileNotFoundError(
            f"wall-following data not found: {p} (from {path!r}; put the shared folder "
            f"beside the repository as ../shared, or set corpus.path)"
        )
    c = load_wall_following(p)
    train, test = split_in_time(c.runs[0], train_fraction, snap=snap)
    return Corpus(
        name=c.name,
        sensors=c.sensors,
        label_sets=c.label_sets,
        runs=[train, test],
        splits={"train": [train.run_id], "test": [test.run_id]},
        generator={
            **c.generator,
            "split": "in time",
            "train_fraction": float(train_fraction),
            "cut_frame": train.n_frames,
        },
        seed=c.seed,
        frame_period=c.frame_period,
        aux_units=dict(c.aux_units),
    )


def load_corpus(cfg: Any) -> Corpus:
    """The corpus of a config (typed, or any node with ``corpus_path`` and ``corpus``): the
    directory ``corpus_path`` (``read_corpus``) or the ``corpus`` node instantiated; the readers
    of files follow the config's ``missing`` policy (default ``"error"``; the experiment baselines
    read missing readings as NaN, see :func:`reading_policy`)."""
    missing = reading_policy(getattr(cfg, "missing", "error"))
    if cfg.corpus_path:
        return read_corpus(resolve_data_path(cfg.corpus_path), missing=missing)
    if cfg.corpus is None:
        raise ValueError("corpus: no corpus node and no corpus_path")
    from hydra.utils import instantiate

    # the loaders of one's own files take relative paths from the directory the job started in
    target = str(cfg.corpus.get("_target_", ""))
    own_files = target.endswith((".table_corpus", ".rosbag_corpus"))
    return instantiate(cfg.corpus, **({"base_dir": str(start_dir()), "missing": missing} if own_files else {}))


def place_models(corpus: Corpus, rec: RecognitionConfig) -> tuple[Corpus, PairPlacesConfig | None, Any]:
    """The recognition config's place relabelling: door pairs as places of their own
    (``pair_places``, unless ``relabel: false``) and a plain wall facing a place on the other
    side (``opposite_places``). Returns the relabelled corpus and the two settings."""
    pairing, opposite = rec.pair_places, rec.opposite_places
    if pairing is not None and pairing.relabel:
        corpus = pair_places(corpus, pairing.tracks, pairing.labels, pairing.paired, float(pairing.min_overlap))
    if opposite is not None:
        corpus = opposite_places(
            corpus, opposite.tracks, opposite.background, opposite.labels, int(opposite.min_length)
        )
    return corpus, pairing, opposite


def build_pipeline(node: Any, corpus: Corpus):
    """The feature pipeline of a config node, fitted on the corpus's training runs."""
    from hydra.utils import instantiate

    pipe = instantiate(node, _convert_="all")
    pipe.fit(corpus.split_runs("train"))
    return pipe


@dataclass
class TrackFeatures:
    """One fitted feature pipeline and every run through it: ``frames[run_id]`` (T, D) float64,
    ``prepared[run_id]`` the run as the pipeline prepared it (its segments, aux columns)."""

    pipeline: Any
    frames: dict[str, torch.Tensor]
    prepared: dict[str, Run]
    node: Any  # the config node (plain), a part of the trained models' cache key
    # missing=drop_frames: run id -> the frames of ``prepared[run_id]`` that ``frames[run_id]``
    # holds, for the runs decoded on their complete frames only (validation and test)
    kept: dict[str, np.ndarray] = field(default_factory=dict)
    # missing=drop_frames: the corpus of this track's complete frames (every run cut to them),
    # which the segment EM reads; None: the job's corpus
    corpus: Corpus | None = None


@dataclass
class JobData:
    """What the data stage hands on: the corpus (places relabelled, validation split), the runs
    of each split, and each track's features (tracks with the same node share one object)."""

    corpus: Corpus
    train_runs: list[Run]
    val_runs: list[Run]
    test_runs: list[Run]
    tracks: list[str]
    features: dict[str, TrackFeatures]
    pairing: PairPlacesConfig | None
    opposite: Any
    corpus_key: str
    corpus_cached: bool
    n_val: int
    fold: tuple[int, int] | None  # (fold, folds) of a cross-validation fold
    timings: dict[str, float] = field(default_factory=dict)
    missing_readings: dict[str, int] = field(default_factory=dict)  # run id -> missing readings (all runs)


def check_job_missing(missing: Any) -> str:
    """The recognition job's ``missing``: a policy of the readers (``error`` | ``marginalise``) or
    one of the experiment baselines (``drop_frames`` | ``impute_mean``,
    :mod:`hmm2torch.corpora.baselines`); a ``ValueError`` naming ``missing`` otherwise."""
    if isinstance(missing, str) and missing in MISSING_BASELINES:
        return missing
    if not isinstance(missing, str) or missing not in MISSING_POLICIES:
        raise ValueError(
            f"missing: expected one of {list(MISSING_POLICIES)}, got {missing!r} (the recognition job also "
            f"takes the experiment baselines {list(MISSING_BASELINES)})"
        )
    return missing


def reading_policy(missing: Any) -> str:
    """How the corpus is read and checked under the job's ``missing``: an experiment baseline
    reads missing readings as NaN (``"marginalise"``) and removes them in :func:`prepare_data`."""
    missing = check_job_missing(missing)
    return "marginalise" if missing in MISSING_BASELINES else missing


def model_policy(missing: Any) -> str:
    """The policy the models train and decode under: ``"error"`` after an experiment baseline
    (no missing reading is left), the job's ``missing`` otherwise."""
    missing = check_job_missing(missing)
    return "error" if missing in MISSING_BASELINES else missing


def _impute_training_means(corpus: Corpus, train_runs: list[Run]) -> Corpus:
    """The ``impute_mean`` baseline: every missing reading of every run (training, validation,
    test) replaced by its sensor's mean over the readings present in ``train_runs``."""
    means = training_means(train_runs)
    print(
        "missing=impute_mean: missing readings set to the training runs' sensor means "
        + np.array2string(means, precision=3)
    )
    return replace(corpus, runs=[impute_means(r, means) for r in corpus.runs])


def _columns_read(pipe: Any, run: Run, n_frames: int = 50) -> list[int]:
    """The sensor columns a fitted feature pipeline reads: those whose missing readings make its
    features missing (the pipelines propagate NaN), probed on the first ``n_frames`` frames of
    ``run`` with their missing readings filled by the column means."""
    head = keep_frames(run, np.arange(run.n_frames) < n_frames)
    fill = np.nan_to_num(np.nanmean(np.where(np.isnan(head.frames).all(axis=0), 0.0, head.frames), axis=0))
    base = np.where(np.isnan(head.frames), fill[None, :], head.frames)
    used = []
    for j in range(base.shape[1]):
        probe = base.copy()
        probe[:, j] = np.nan
        x, _ = pipe.transform_run(replace(head, frames=probe))
        if bool(torch.isnan(x).any()):
            used.append(j)
    return used


def _features_on_complete_frames(
    node: Any, corpus: Corpus, train_runs: list[Run], held_runs: list[Run]
) -> tuple[TrackFeatures, str]:
    """The ``drop_frames`` baseline for one feature pipeline: every frame with a missing reading
    in a sensor the pipeline reads is dropped before the features are computed (and the pipeline
    fitted). Training runs keep their kept frames' segments; validation and test runs keep their
    full reference (``prepared``), their features cover the kept frames (``kept``), and the
    decode stage maps hypotheses back onto every frame. Returns the features and a log line."""
    columns = _columns_read(build_pipeline(node, corpus), train_runs[0])
    keeps = {r.run_id: complete_frames(r, columns) for r in train_runs + held_runs}
    empty = [r.run_id for r in train_runs if not keeps[r.run_id].any()]
    if empty:
        raise ValueError(
            f"missing: 'drop_frames': training runs {empty[:5]} have no frame with every reading present "
            f"(sensors {[corpus.sensor_names[j] for j in columns]})"
        )
    reduced = {r.run_id: keep_frames(r, keeps[r.run_id]) for r in train_runs + held_runs}
    cut = replace(corpus, runs=[reduced.get(r.run_id, r) for r in corpus.runs])
    pipe = build_pipeline(node, cut)  # fitted on the training runs' complete frames
    frames, prepared, kept = {}, {}, {}
    for r in train_runs:
        x, prepared[r.run_id] = pipe.transform_run(reduced[r.run_id])
        frames[r.run_id] = x.to(torch.float64)
    width = frames[train_runs[0].run_id].shape[1]
    for r in held_runs:
        prep = pipe.prepare_run(r)
        if prep.n_frames != r.n_frames:
            raise ValueError(
                "missing: 'drop_frames': the feature pipeline resamples the runs; use it without resampling"
            )
        prepared[r.run_id], kept[r.run_id] = prep, np.flatnonzero(keeps[r.run_id])
        if kept[r.run_id].size:
            frames[r.run_id] = pipe.transform_run(reduced[r.run_id])[0].to(torch.float64)
        else:
            frames[r.run_id] = torch.zeros(0, width, dtype=torch.float64)
    n_all = sum(r.n_frames for r in train_runs + held_runs)
    n_kept = sum(int(k.sum()) for k in keeps.values())
    line = (
        f"missing=drop_frames: {n_kept} of {n_all} frames kept ({100 * n_kept / max(n_all, 1):.1f} %) "
        f"with every reading of sensors {[corpus.sensor_names[j] for j in columns]} present"
    )
    return TrackFeatures(pipe, frames, prepared, plain(node), kept, cut), line


def check_marginalisable(missing_readings: dict[str, int], cfg: RecognizeConfig | None = None) -> None:
    """Print the missing readings of ``missing="marginalise"`` per run. The place-model EM, the
    embedded passes and the decoding marginalise them; the stages that cannot are refused by
    count, before any training: the hybrid job (``hybrid``: network emissions trained by gradient)
    and the discriminative step (``recognition.discriminative.enabled``, checked on its runs)."""
    total = sum(missing_readings.values())
    if not total:
        return
    runs = [r for r, n in missing_readings.items() if n]
    print(
        f"missing readings (missing={cfg.missing if cfg is not None else 'marginalise'}): {total} in {len(runs)} runs ("
        + ", ".join(f"{r} {missing_readings[r]}" for r in runs[:10])
        + (", ..." if len(runs) > 10 else "")
        + ")"
    )
    if cfg is not None and cfg.hybrid is not None:
        raise ValueError(
            f"missing: 'marginalise': {total} readings are missing ({len(runs)} runs, the first {runs[0]!r}), but "
            "the hybrid job's network training (hybrid) does not marginalise them; run the HMM2 job, or use "
            "missing=error on complete runs"
        )


def missing_summary(policy: str, missing_readings: dict[str, int]) -> dict[str, Any]:
    """The ``missing`` entry of summary.json: the policy, the total and the runs with missing readings."""
    return {
        "policy": policy,
        "readings": int(sum(missing_readings.values())),
        "per_run": {r: int(n) for r, n in missing_readings.items() if n},
    }


def with_seed(cfg: RecognizeConfig, seed: int) -> RecognizeConfig:
    """The config of simulator seed ``seed``: ``seed`` and, when the config builds its corpus
    from a node, ``corpus.seed``."""
    corpus = cfg.corpus if cfg.corpus is None else {**plain(cfg.corpus), "seed": seed}
    return replace(cfg, seed=seed, corpus=corpus)


def _corpus_key(cfg: RecognizeConfig, cache: Cache) -> str:
    return cache.key(
        {
            "code": cache.code,
            "corpus_path": cfg.corpus_path,
            "corpus": None if cfg.corpus_path else plain(cfg.corpus),
        }
    )


def prepare_data(
    cfg: RecognizeConfig, cache: Cache, fold: tuple[int, int] | None = None, hold_out: bool = True
) -> JobData:
    """Corpus -> places -> validation runs -> features. ``fold = (i, k)``: fold ``i`` of ``k``
    of the training runs is the validation split; ``hold_out=False``: no validation split (the
    hybrid job holds out its own)."""
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    key = _corpus_key(cfg, cache)
    missing = reading_policy(cfg.missing)
    corpus = cache.load(f"corpus_{key}.pt", lambda st: corpus_from_state(st, "cache file", missing=missing))
    cached = corpus is not None
    if corpus is None:
        corpus = load_corpus(cfg)
    # every reading under the policy, before any training: a simulated corpus with dropouts is
    # refused here under "error" (run, frame, column); the counts go to the log and summary.json
    missing_readings = check_corpus_readings(corpus, missing, source=f"corpus {corpus.name!r}")
    if not cached:
        cache.save(f"corpus_{key}.pt", corpus_state(corpus))
    check_marginalisable(missing_readings, cfg)
    timings["corpus_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    rec = cfg.recognition
    corpus, pairing, opposite = place_models(corpus, rec)
    tracks = list(rec.tracks)
    n_val = 0
    if fold is not None:
        if "validation" in corpus.splits:
            raise ValueError(
                "validation.folds: the corpus brings its own validation runs; folds split the training runs"
            )
        corpus = validation_fold(corpus, int(fold[0]), int(fold[1]))
        n_val = len(corpus.splits["validation"])
        for track in tracks:
            seen = {s.label for r in corpus.split_runs("train") for s in r.tracks[track]}
            held = {s.label for r in corpus.split_runs("validation") for s in r.tracks[track]}
            if held - seen:
                raise ValueError(
                    f"validation.folds: the training runs of fold {fold[0]} have no {sorted(held - seen)} on "
                    f"track {track!r} (only its held-out runs do); use fewer folds or more training runs"
                )
    elif "validation" in corpus.splits:  # the corpus brings its own validation runs (corpus=table, rosbag)
        n_val = len(corpus.splits["validation"])
    elif hold_out:
        v = cfg.validation
        n_val = int(v.n_runs) if v.n_runs is not None else int(round(float(v.fraction) * len(corpus.splits["train"])))
        corpus = validation_split(corpus, n_val)
    train_runs, test_runs = corpus.split_runs("train"), corpus.split_runs("test")
    val_runs = corpus.split_runs("validation") if n_val else []
    if cfg.missing == "impute_mean":
        corpus = _impute_training_means(corpus, train_runs)
        train_runs, test_runs = corpus.split_runs("train"), corpus.split_runs("test")
        val_runs = corpus.split_runs("validation") if n_val else []
    by_node: dict[str, TrackFeatures] = {}
    features: dict[str, TrackFeatures] = {}
    import json

    for track in tracks:
        node = rec.track_features[track] if track in rec.track_features else cfg.features
        node_key = json.dumps(plain(node), sort_keys=True, default=str)
        if node_key not in by_node and cfg.missing == "drop_frames":
            by_node[node_key], line = _features_on_complete_frames(node, corpus, train_runs, val_runs + test_runs)
            print(f"track {track!r}: {line}")
        elif node_key not in by_node:
            pipe = build_pipeline(node, corpus)
            frames, prepared = {}, {}
            for r in train_runs + val_runs + test_runs:
                x, prep = pipe.transform_run(r)
                frames[r.run_id], prepared[r.run_id] = x.to(torch.float64), prep
            by_node[node_key] = TrackFeatures(pipe, frames, prepared, plain(node))
        features[track] = by_node[node_key]
    timings["features_s"] = time.perf_counter() - t0
    return JobData(
        corpus=corpus,
        train_runs=train_runs,
        val_runs=val_runs,
        test_runs=test_runs,
        tracks=tracks,
        features=features,
        pairing=pairing,
        opposite=opposite,
        corpus_key=key,
        corpus_cached=cached,
        n_val=n_val,
        fold=fold,
        timings=timings,
        missing_readings=missing_readings,
    )
