"""The end-to-end recognition experiment: corpus -> features -> per-label HMM2s -> grammar ->
(embedded training) -> connected decoding of the test runs -> scoring -> tables, TensorBoard,
checkpoint. ``run(cfg)`` is what ``scripts/recognize.py`` calls (Hydra config ``recognize``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..checkpoint import load_checkpoint, model_from_spec, model_spec, save_checkpoint
from ..corpora import Corpus, SegmentDataset, pad_collate, read_corpus
from ..corpora.io import corpus_from_state, corpus_state
from ..training.build import build_emission, build_model
from ..recognition.checkpoint import grammar_from_spec, grammar_spec, plain_json, save_recognition_checkpoint
from ..recognition.decode import recognize
from ..recognition.discriminative_lightning import fine_tune_place_models
from ..recognition.embedded import embedded_fit_lightning, label_sequence
from ..recognition.grammar import estimate_edges, parse_grammar
from ..recognition.network import compile_network
from ..recognition.paper import PAPER, format_paper
from ..recognition.places import (
    PAIR_IGNORE,
    channel_events,
    opposite_places,
    pair_places,
    validation_fold,
    validation_split,
)
from ..recognition.protocol import (
    _command,
    _get,
    _override,
    _plain,
    choose_operating_point,
    docs_path,
    docs_section,
    format_validation,
    job_key,
    pool_fold_rows,
    run_seeds,
    seed_overrides,
    upsert_docs_row,
    write_docs_section,
)
from ..recognition.scoring import (
    ScoreTable,
    confusion_figure,
    distance_width,
    events_from_segments,
    format_confusion,
    format_global,
    score,
    side_by_side,
)

__all__ = [
    "run",
    "train_track_models",
    "indoor_channels",
    "ExperimentResult",
    "resolve_data_path",
    "split_in_time",
    "wall_following_corpus",
    "frame_accuracy",
]

log = logging.getLogger("hmm2torch.recognition")


REPO_ROOT = Path(__file__).resolve().parents[2]


def start_dir() -> Path:
    """The directory the command was started from: Hydra's original cwd inside a Hydra job (even
    with ``hydra.job.chdir=true``), the current directory otherwise."""
    from hydra.core.hydra_config import HydraConfig

    if HydraConfig.initialized():
        from hydra.utils import get_original_cwd

        return Path(get_original_cwd())
    return Path.cwd()


def resolve_data_path(path: str | os.PathLike) -> Path:
    """A data path from a config: absolute paths (and ``~``) as given; a relative path is looked up
    against the directory the command was started from (Hydra's original cwd), the current
    directory and the repository root (``../shared/data/...`` = the shared folder beside the
    clone), first existing wins. Returns the repo-root candidate when none exists (for the error)."""
    p = Path(os.path.expandvars(os.path.expanduser(str(path))))
    if p.is_absolute():
        return p
    bases = [str(start_dir()), os.getcwd(), str(REPO_ROOT)]
    for b in bases:
        if (Path(b) / p).exists():
            return (Path(b) / p).resolve()
    return (REPO_ROOT / p).resolve()


def split_in_time(run, fraction: float, snap: bool = True, suffixes=("train", "test")):
    """Cut one run into two runs in time at ``fraction`` of its frames (snapped to the nearest
    segment boundary of the first track when ``snap``; ``corpora.loaders.cut_run_in_time`` with
    one cut). Segments are clipped to their part."""
    from ..corpora.loaders import cut_run_in_time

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
    from ..corpora.loaders import load_wall_following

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


def load_corpus(cfg) -> Corpus:
    path = _get(cfg, "corpus_path")
    if path:
        return read_corpus(resolve_data_path(path))
    from hydra.utils import instantiate

    # the loaders of one's own files take relative paths from the directory the job started in
    own_files = str(cfg.corpus.get("_target_", "")).endswith((".table_corpus", ".rosbag_corpus"))
    return instantiate(cfg.corpus, **({"base_dir": str(start_dir())} if own_files else {}))


# ----------------------------------------------------------------------------- cache
def _code_fingerprint() -> str:
    """Hash of the package's Python sources: any code change invalidates the cache."""
    h = hashlib.sha256()
    pkg = Path(__file__).resolve().parents[1]
    for f in sorted(pkg.rglob("*.py")):
        h.update(str(f.relative_to(pkg)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


def _key(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:20]


def _cache_load(path: Path, rebuild):
    """A cached object (``rebuild`` of the safe checkpoint at ``path``), None when absent or unreadable."""
    if path.exists():
        try:
            return rebuild(load_checkpoint(path, "cache file"))
        except (ValueError, KeyError, TypeError) as exc:
            log.warning("cache %s unreadable (%s): recomputing", path, exc)
    return None


def _cache_save(path: Path, obj) -> None:
    save_checkpoint(obj, path)  # plain tensors + data, atomic


def _models_state(models, grammar, fits, embedded) -> dict:
    return {
        "models": {k: model_spec(m) for k, m in models.items()},
        "grammar": grammar_spec(grammar),
        "fits": plain_json(fits),
        "embedded": plain_json(embedded),
    }


def _models_from_state(st: dict) -> dict:
    return {
        "models": {k: model_from_spec(s, f"cached model {k!r}") for k, s in st["models"].items()},
        "grammar": grammar_from_spec(st["grammar"]),
        "fits": st["fits"],
        "embedded": st["embedded"],
    }


def build_pipeline(node, corpus: Corpus):
    from hydra.utils import instantiate

    pipe = instantiate(node, _convert_="all")
    pipe.fit(corpus.split_runs("train"))
    return pipe


HMM_KEYS = ("n_states", "n_components", "covariance_type", "topology", "skip")  # the recognize root's hmm node


def train_track_models(
    corpus: Corpus,
    track: str,
    pipeline,
    hmm: dict,
    em: dict,
    labels: list[str] | None = None,
    min_length: int = 1,
    *,
    callbacks=(),
    logger=None,
    ckpt_path: str | None = None,
    val_split: str | None = None,
    progress_bar: bool = True,
):
    """One left-right HMM2 (``end="exit"``) per label of ``track``, trained by Baum-Welch on its
    training segments (those of at least ``min_length`` frames) through Lightning
    (``training.lightning.fit_em``: one epoch per EM iteration, ``em.n_iter`` of them; the
    other ``em`` keys but ``embedded_iter`` are EM options). ``callbacks`` (e.g. a checkpoint
    after every iteration) and ``logger`` (tags ``train/loglik/<track>/<label>``, ...) go to its
    Trainer, which resumes from ``ckpt_path`` when given; ``val_split``: a split whose segments
    give the ``val/loglik_per_frame`` curves. Returns (name -> model, name -> FitResult)."""
    from ..training.lightning import fit_em

    unknown = sorted(set(hmm) - set(HMM_KEYS))
    if unknown:
        raise ValueError(f"hmm: unknown key(s) {unknown} (the place models take {list(HMM_KEYS)})")
    labels = labels or [
        lab
        for lab in corpus.label_sets[track]
        if any(s.label == lab for r in corpus.split_runs("train") for s in r.tracks.get(track, []))
    ]
    xs, lens, models, val = [], [], [], []
    D = len(pipeline.output_names) if pipeline.output_names else None
    for i, lab in enumerate(labels):
        ds = SegmentDataset(corpus, lab, track, "train", pipeline, min_length=min_length)
        if len(ds) == 0:
            raise ValueError(f"label {lab!r} (track {track!r}) has no training segment of >= {min_length} frames")
        batch = pad_collate([ds[k] for k in range(len(ds))])
        D = batch.x.shape[-1]
        xs.append(batch.x.double())
        lens.append(batch.lengths)
        if val_split:
            vs = SegmentDataset(corpus, lab, track, val_split, pipeline, min_length=min_length)
            vb = pad_collate([vs[k] for k in range(len(vs))]) if len(vs) else None
            val.append((vb.x.double(), vb.lengths) if vb is not None else None)
        emis = build_emission(
            int(hmm["n_states"]), D, int(hmm.get("n_components", 1)), hmm.get("covariance_type", "diag"), seed=i
        )
        models.append(
            build_model(
                emis,
                int(hmm["n_states"]),
                topology=hmm.get("topology", "left_right"),
                skip=bool(hmm.get("skip", False)),
                end="exit",
            )
        )
    options = {k: v for k, v in em.items() if k not in ("n_iter", "embedded_iter")}
    _, res = fit_em(
        models,
        xs,
        lens,
        names=labels,
        max_epochs=int(em.get("n_iter", 20)),
        em=options,
        val=val if val_split else None,
        scope=track,
        callbacks=callbacks,
        logger=logger,
        ckpt_path=ckpt_path,
        progress_bar=progress_bar,
    )
    return dict(zip(labels, models)), dict(zip(labels, res))


def indoor_channels(left_ref, right_ref, left_hyp, right_hyp):
    """The paper's indoor places from the two per-side tracks (``places.channel_events``): an
    open door on the left that overlaps an open door on the right (or a ``door_door`` of either
    side's network) is one ``door_door`` place, scored on the left channel (the right channel
    ignores it). Returns [(channel, ref events, hyp events)]."""
    return channel_events(left_ref, right_ref, left_hyp, right_hyp)


class ExperimentResult(dict):
    """Plain dict: tables (name -> ScoreTable), texts, timings, paths."""


def _features(pipeline, run, dtype=torch.float64):
    x, prepared = pipeline.transform_run(run)
    return x.to(dtype), prepared


def place_models(corpus: Corpus, rec) -> tuple[Corpus, Any, Any]:
    """The recognition config's place relabelling: door pairs as places of their own
    (``pair_places``) and a plain wall facing a place on the other side (``opposite_places``).
    Returns the relabelled corpus and the two (plain) settings."""
    pairing = _plain(_get(rec, "pair_places"))
    if pairing and pairing.get("relabel", True):  # relabel: false = the scoring rule only, no paired model
        corpus = pair_places(
            corpus, pairing["tracks"], pairing["labels"], pairing["paired"], float(pairing.get("min_overlap", 0.0))
        )
    opposite = _plain(_get(rec, "opposite_places"))
    if opposite:
        corpus = opposite_places(
            corpus, opposite["tracks"], opposite["background"], opposite["labels"], int(opposite.get("min_length", 5))
        )
    return corpus, pairing, opposite


def run(cfg) -> ExperimentResult:
    """Run one experiment from a Hydra/OmegaConf config (see conf/recognize.yaml). With a list
    ``seeds`` the experiment runs once per simulator seed (``protocol.run_seeds``)."""
    if _plain(_get(cfg, "seeds")):
        return run_seeds(cfg, run)
    vcfg = _get(cfg, "validation", {}) or {}
    if _get(vcfg, "folds") is not None and _get(vcfg, "fold") is None:
        return run_folds(cfg)
    t_start = time.perf_counter()
    out_dir = _get(cfg, "output_dir") or os.getcwd()
    os.makedirs(out_dir, exist_ok=True)
    name = str(_get(cfg, "name", "recognize"))
    rec = cfg.recognition
    from ..training.lightning import use_one_log_handler

    use_one_log_handler()
    resume = {t: resume_checkpoint(cfg, t) for t in _plain(rec.tracks)}  # checked before any work
    logger = job_logger(cfg, out_dir)
    hmm, em = dict(_plain(cfg.hmm)), dict(_plain(cfg.em))
    torch.manual_seed(int(_get(cfg, "seed", 0)))
    timings: dict[str, float] = {}
    cache_dir = _get(cfg, "cache_dir")
    cache_dir = resolve_data_path(cache_dir) if cache_dir else None
    code = _code_fingerprint() if cache_dir else ""
    corpus_key = _key(
        {
            "code": code,
            "corpus_path": _get(cfg, "corpus_path"),
            "corpus": None if _get(cfg, "corpus_path") else _plain(_get(cfg, "corpus")),
        }
    )
    cache_hits = {}
    t0 = time.perf_counter()
    corpus = _cache_load(cache_dir / f"corpus_{corpus_key}.pt", corpus_from_state) if cache_dir else None
    cache_hits["corpus"] = corpus is not None
    if corpus is None:
        corpus = load_corpus(cfg)
        if cache_dir:
            _cache_save(cache_dir / f"corpus_{corpus_key}.pt", corpus_state(corpus))
    timings["corpus_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    corpus, pairing, opposite = place_models(corpus, rec)
    n_val = _get(vcfg, "n_runs")
    n_val = (
        int(n_val)
        if n_val is not None
        else int(round(float(_get(vcfg, "fraction", 0.0)) * len(corpus.splits.get("train", []))))
    )
    fold = _get(vcfg, "fold")
    if fold is not None:  # one fold of run_folds' cross-validation
        if "validation" in corpus.splits:
            raise ValueError(
                "validation.folds: the corpus brings its own validation runs; folds split the training runs"
            )
        corpus = validation_fold(corpus, int(fold), int(_get(vcfg, "folds", 0)))
        n_val = len(corpus.splits["validation"])
        for track in _plain(rec.tracks):
            seen = {s.label for r in corpus.split_runs("train") for s in r.tracks[track]}
            held = {s.label for r in corpus.split_runs("validation") for s in r.tracks[track]}
            if held - seen:
                raise ValueError(
                    f"validation.folds: the training runs of fold {fold} have no {sorted(held - seen)} on track "
                    f"{track!r} (only its held-out runs do); use fewer folds or more training runs"
                )
    elif "validation" in corpus.splits:  # the corpus brings its own validation runs (corpus=table, rosbag)
        n_val = len(corpus.splits["validation"])
    else:
        corpus = validation_split(corpus, n_val)
    train_runs, test_runs = corpus.split_runs("train"), corpus.split_runs("test")
    val_runs = corpus.split_runs("validation") if n_val else []
    tracks = list(_plain(rec.tracks))
    track_features = _get(rec, "track_features") or {}
    pipelines, feats_by_track = {}, {}
    for track in tracks:
        node = track_features[track] if track in track_features else cfg.features
        key = json.dumps(_plain(node), sort_keys=True, default=str)
        if key not in pipelines:
            pipe = build_pipeline(node, corpus)
            pipelines[key] = (pipe, {r.run_id: _features(pipe, r) for r in train_runs + val_runs + test_runs})
        feats_by_track[track] = pipelines[key]
    timings["features_s"] = time.perf_counter() - t0
    background = list(_plain(rec.background))
    grammars_cfg = _plain(rec.grammar)
    device = str(_get(cfg.decode, "device", "cpu"))
    beam = _get(cfg.decode, "beam")
    penalty = _plain(_get(rec, "entry_penalty", 0.0))
    scale = float(_get(rec, "grammar_scale", 1.0))
    all_models, networks, hyps, fits, emb = {}, {}, {}, {}, {}
    timings["train_s"] = timings["embedded_s"] = timings["decode_s"] = 0.0
    decode_frames = 0
    min_len = int(_get(cfg, "min_segment_length", 1))
    for track in tracks:
        pipeline, feats = feats_by_track[track]
        text = grammars_cfg[track] if isinstance(grammars_cfg, dict) else str(grammars_cfg)
        # everything up to here depends on training settings only: decode-time settings
        # (entry_penalty, grammar_scale, beam, decode.*, scoring) are not in the key
        model_key = _key(
            {
                "corpus": corpus_key,
                "track": track,
                "features": _plain(track_features[track] if track in track_features else cfg.features),
                "hmm": hmm,
                "em": em,
                "grammar": text,
                "estimate_edges": bool(_get(rec, "estimate_edges", True)),
                "edge_smoothing": float(_get(rec, "edge_smoothing", 0.5)),
                "seed": int(_get(cfg, "seed", 0)),
                "min_segment_length": min_len,
                "pair_places": pairing,
                "opposite_places": opposite,
                "validation_runs": n_val,
                "validation_fold": None if fold is None else [int(fold), int(_get(vcfg, "folds", 0))],
            }
        )
        cpath = cache_dir / f"models_{model_key}.pt" if cache_dir else None
        cached = _cache_load(cpath, _models_from_state) if cpath else None
        cache_hits[f"models/{track}"] = cached is not None
        if cached is not None:
            models, g, fits[track] = cached["models"], cached["grammar"], cached["fits"]
            if cached["embedded"] is not None:
                emb[track] = cached["embedded"]
        else:
            t0 = time.perf_counter()
            models, res = train_track_models(
                corpus,
                track,
                pipeline,
                hmm,
                em,
                min_length=min_len,
                callbacks=track_callbacks(cfg, out_dir, track),
                logger=logger,
                ckpt_path=resume[track],
                val_split="validation" if val_runs else None,
            )
            timings["train_s"] += time.perf_counter() - t0
            fits[track] = {
                k: (v.log_likelihoods[-1] / max(v.n_frames, 1) if v.log_likelihoods else float("nan"))
                for k, v in res.items()
            }
            g = parse_grammar(text, models=list(models))
            seqs = [label_sequence(feats[r.run_id][1].tracks[track]) for r in train_runs]
            if bool(_get(rec, "estimate_edges", True)):
                g = estimate_edges(g, seqs, smoothing=float(_get(rec, "edge_smoothing", 0.5)))
            n_emb = int(_get(em, "embedded_iter", 0))
            if n_emb > 0:
                from lightning.pytorch.callbacks import ModelCheckpoint

                t0 = time.perf_counter()
                runs_xy = [(feats[r.run_id][0], s) for r, s in zip(train_runs, seqs)]
                emb[track] = embedded_fit_lightning(
                    models,
                    runs_xy,
                    n_emb,
                    normalization=em.get("normalization", "second_order"),
                    variance_floor=float(em.get("variance_floor", 0.01)),
                    scope=track,
                    step_offset=max((len(v.log_likelihoods) for v in res.values()), default=0),
                    callbacks=[  # checkpoints only: the EM monitors (early stopping, ...) see no pass
                        cb
                        for cb in track_callbacks(cfg, out_dir, f"{track}/embedded")
                        if isinstance(cb, ModelCheckpoint)
                    ],
                    logger=logger,
                    ckpt_path=resume_checkpoint(cfg, f"{track}/embedded") if resume[track] else None,
                ).log_likelihoods
                timings["embedded_s"] += time.perf_counter() - t0
            if cpath:
                _cache_save(cpath, _models_state(models, g, fits[track], emb.get(track)))
        fine_tune_place_models(  # recognition.discriminative (off by default): MMI / bMMI fine-tuning
            models,
            g,
            [(feats[r.run_id][0], feats[r.run_id][1].tracks[track]) for r in train_runs],
            [(feats[r.run_id][0], feats[r.run_id][1].tracks[track]) for r in val_runs],
            _plain(_get(rec, "discriminative")),
            out_dir=out_dir,
            scope=track,
            logger=logger,
        )
        networks[track] = compile_network(g, models, entry_penalty=penalty, grammar_scale=scale)
        all_models[track] = models
    batch_size = int(_get(cfg.decode, "batch_size", 16))

    def decode_at(runs, pen, sc, dev="cpu"):
        """Decode ``runs`` on every track at one operating point -> (track -> segments, networks)."""
        hs, nets = {}, {}
        for track in tracks:
            net = compile_network(networks[track].grammar, all_models[track], entry_penalty=pen, grammar_scale=sc)
            if dev != "cpu":
                net.to(dev)
            nets[track] = net
            hs[track] = _decode(net, [feats_by_track[track][1][r.run_id][0] for r in runs], batch_size, beam, dev)
        return hs, nets

    # operating point: entry penalty and grammar scale chosen on the validation runs (decode only)
    validation_rows, op_cfg = [], _plain(_get(rec, "operating_point"))
    if val_runs and op_cfg:
        t0 = time.perf_counter()
        point, validation_rows = choose_operating_point(
            lambda pen, sc: _score_all(
                cfg, corpus, val_runs, feats_by_track, decode_at(val_runs, pen, sc)[0], tracks, background
            ),
            op_cfg,
        )
        penalty, scale = point["entry_penalty"], point["grammar_scale"]
        _record_point(cfg, penalty, scale)  # the saved config (checkpoint, export) holds the chosen point
        timings["validation_s"] = time.perf_counter() - t0
        print(
            f"operating point chosen on {len(val_runs)} validation runs ({op_cfg.get('criterion', 'accuracy')}): "
            f"entry penalty {penalty:g}, grammar scale {scale:g}"
        )
    if bool(_get(_get(cfg, "validation", {}), "only", False)):
        return _validation_only(
            cfg, name, out_dir, validation_rows, penalty, scale, hmm, em, timings, t_start, [r.run_id for r in val_runs]
        )
    t0 = time.perf_counter()
    hyps, networks = decode_at(test_runs, penalty, scale, device)
    timings["decode_s"] = time.perf_counter() - t0
    decode_frames = sum(feats_by_track[t][1][r.run_id][0].shape[0] for t in tracks for r in test_runs)
    table = _score_all(cfg, corpus, test_runs, feats_by_track, hyps, tracks, background)
    frame_acc = {
        t: frame_accuracy([feats_by_track[t][1][r.run_id][1].tracks[t] for r in test_runs], hyps[t]) for t in tracks
    }
    paper_key = _get(rec, "paper")
    short = PAPER[paper_key]["short"] if paper_key in PAPER else None
    ours_c = format_confusion(table, short, title=f"ours {name}")
    ours_g = format_global(table, title=f"ours {name}")
    text = ours_c + "\n\n" + ours_g
    if paper_key in PAPER:
        pc, pg = format_paper(paper_key)
        text = ours_c + "\n\n" + pc + "\n\n" + side_by_side(ours_g, pg)
    print(text)
    print(
        "\nframe accuracy (test frames whose decoded label is the true one): "
        + ", ".join(f"{t} {100 * a:.1f} %" for t, a in frame_acc.items())
    )
    if validation_rows:
        print(format_validation(validation_rows, title=f"validation grid ({len(val_runs)} runs; % of seen)"))
    if any(cache_hits.values()):
        print(f"cache ({cache_dir}): " + ", ".join(f"{k} {'hit' if v else 'miss'}" for k, v in cache_hits.items()))
    # penalty sweep (decode + score only: training does not depend on the penalty)
    sweep_rows = []
    for pen in list(_plain(_get(rec, "penalty_sweep", [])) or []):
        hs = {}
        for track in tracks:
            net = compile_network(
                networks[track].grammar, all_models[track], entry_penalty=float(pen), grammar_scale=scale
            )
            hs[track] = _decode(net, [feats_by_track[track][1][r.run_id][0] for r in test_runs], 16, beam, "cpu")
        t = _score_all(cfg, corpus, test_runs, feats_by_track, hs, tracks, background)
        sweep_rows.append({"entry_penalty": float(pen), **t.rates(), **{f"n_{k}": v for k, v in t.totals.items()}})
    if sweep_rows:
        print("\nentry-penalty sweep (% of seen):")
        for r in sweep_rows:
            print(
                f"  penalty {r['entry_penalty']:7.1f}: recognised {r['recognized']:5.1f}  substituted "
                f"{r['substituted']:5.1f}  deleted {r['deleted']:5.1f}  inserted {r['inserted']:5.1f}"
            )
    timings["total_s"] = time.perf_counter() - t_start
    timings["decode_frames_per_s"] = decode_frames / max(timings["decode_s"], 1e-9)
    # outputs
    paths = table.save(os.path.join(out_dir, "tables"), name, short)
    with open(os.path.join(out_dir, "tables", f"{name}.txt"), "w") as f:
        f.write(text + "\n")
    summary = {
        "name": name,
        "rates_percent": table.rates(),
        "totals": table.totals,
        "timings": timings,
        "fit_log_lik_per_frame": fits,
        "embedded_log_lik": emb,
        "penalty_sweep": sweep_rows,
        "frame_accuracy": frame_acc,
        "cache": {"dir": str(cache_dir) if cache_dir else None, **cache_hits},
        "hmm": hmm,
        "em": em,
        "entry_penalty": penalty,
        "grammar_scale": scale,
        "validation": {"runs": [r.run_id for r in val_runs], "rows": validation_rows},
        "recognition_percent": table.per_label_recognition(),
        "confusion": table.to_dict(),
        "n_train_runs": len(train_runs),
        "n_test_runs": len(test_runs),
        "grammars": {t: networks[t].grammar.text for t in tracks},
        "network_sizes": {t: {"states": networks[t].n_states, "triples": networks[t].n_triples} for t in tracks},
    }
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1, default=str)
    _tensorboard(
        logger,
        name,
        table,
        short,
        text,
        summary,
        sweep_rows,
        validation_rows,
        int(em.get("n_iter", 0)),
        test_runs[0].run_id if test_runs else None,
        feats_by_track,
        hyps,
        tracks,
        background,
    )
    ckpt = os.path.join(out_dir, "checkpoint.pt")
    save_recognition_checkpoint(  # plain tensors + config (weights_only=True), written atomically
        ckpt,
        models=all_models,
        pipelines={t: feats_by_track[t][0].state_dict() for t in tracks},
        grammars={t: networks[t].grammar for t in tracks},
        sensors=[dataclasses.asdict(s) for s in corpus.sensors],
        frame_period=corpus.frame_period,
        config=_plain(cfg),
        summary=summary,
    )
    section = docs_section(cfg)
    if section:
        body = f"`{_command()}`\n\n```\n{text}\n```" if _command() else f"```\n{text}\n```"
        print(f"docs section {section!r} written to {write_docs_section(docs_path(cfg), str(section), body)}")
    print(
        f"\n{name}: {timings['total_s']:.1f} s (corpus {timings['corpus_s']:.1f}, train {timings['train_s']:.1f}, "
        f"embedded {timings['embedded_s']:.1f}, decode {timings['decode_s']:.2f} s = "
        f"{timings['decode_frames_per_s']:.0f} frames/s); outputs in {out_dir}"
        + (f" (tensorboard --logdir {logger.log_dir})" if _is_tensorboard(logger) else "")
    )
    return ExperimentResult(
        table=table,
        text=text,
        summary=summary,
        paths=paths + [ckpt],
        networks=networks,
        models=all_models,
        hyps=hyps,
        corpus=corpus,
    )


def run_folds(cfg) -> ExperimentResult:
    """k-fold cross-validation of the operating point (``validation.folds`` = k): the training
    runs are cut into k interleaved folds (``validation_fold``); for each, the models are trained
    on the other folds and the held-out fold is decoded on the whole ``recognition.operating_point``
    grid (a ``validation.only`` job in ``<output>/folds/fold_<i>``, no logger or callbacks); the
    grids are pooled (counts summed: every training run is validated once) and the best point is
    chosen by the grid's rule. A selection job (``validation.only``) stops there; otherwise the
    models are trained once more on all training runs and the test runs decoded at that point."""
    t_start = time.perf_counter()
    folds = _get(cfg.validation, "folds")
    if isinstance(folds, bool) or not isinstance(folds, int) or folds < 2:
        raise ValueError(f"validation.folds: must be an integer >= 2 (or null), got {folds!r}")
    op_cfg = _plain(_get(cfg.recognition, "operating_point"))
    if not op_cfg:
        raise ValueError("validation.folds: needs recognition.operating_point (the grid the folds are decoded on)")
    if _get(cfg, "ckpt_path") is not None:
        raise ValueError("ckpt_path: resuming is not supported with validation.folds (each fold trains anew)")
    only = bool(_get(cfg.validation, "only", False))
    sel_seeds = _plain(_get(cfg.validation, "seeds"))
    if sel_seeds is not None:
        if not only:
            raise ValueError(
                "validation.seeds: pools the folds of several seeds' training runs for selection jobs only "
                "(validation.only: true); an experiment's operating point comes from its own seed's folds"
            )
        if (
            not isinstance(sel_seeds, list)
            or not sel_seeds
            or not all(isinstance(v, int) and not isinstance(v, bool) for v in sel_seeds)
            or len(set(sel_seeds)) != len(sel_seeds)
        ):
            raise ValueError(f"validation.seeds: expected a list of distinct integer seeds, got {sel_seeds!r}")
    out_dir = _get(cfg, "output_dir") or os.getcwd()
    os.makedirs(out_dir, exist_ok=True)
    name = str(_get(cfg, "name", "recognize"))
    rows_by_fold, held = [], []
    for s in sel_seeds or [None]:
        for f in range(folds):
            c = _override(
                cfg,
                **{
                    "validation.fold": f,
                    "validation.only": True,
                    "validation.seeds": None,
                    "docs.section": None,
                    "docs.select_section": None,
                    "output_dir": os.path.join(
                        str(out_dir), "folds", *([] if s is None else [f"seed_{s}"]), f"fold_{f}"
                    ),
                    "logger": None,
                    "callbacks": None,
                    **({} if s is None else seed_overrides(cfg, s)),
                },
            )
            print(f"\n===== {name}: " + ("" if s is None else f"seed {s}, ") + f"fold {f + 1} of {folds} =====")
            res = run(c)
            rows_by_fold.append(res["validation_rows"])
            held += [r if s is None else f"seed_{s}/{r}" for r in res["summary"]["validation_runs"]]
    point, rows = pool_fold_rows(rows_by_fold, op_cfg)
    n_held = len(held)
    penalty, scale = point["entry_penalty"], point["grammar_scale"]
    _record_point(cfg, penalty, scale)
    over = f"{n_held} training runs" + ("" if sel_seeds is None else f" of seeds {', '.join(map(str, sel_seeds))}")
    grid_text = format_validation(rows, title=f"validation grid, {folds}-fold cross-validation over {over} (% of seen)")
    print(
        f"\n{grid_text}\noperating point chosen by {folds}-fold cross-validation "
        f"({op_cfg.get('criterion', 'accuracy')}): entry penalty {penalty:g}, grammar scale {scale:g}"
    )
    with open(os.path.join(str(out_dir), "validation.json"), "w") as fh:
        json.dump({"folds": folds, "held_out_runs": n_held, "rows": rows, "rows_by_fold": rows_by_fold}, fh, indent=1)
    if only:
        hmm, em = dict(_plain(cfg.hmm)), dict(_plain(cfg.em))
        return _validation_only(cfg, name, out_dir, rows, penalty, scale, hmm, em, {"folds": folds}, t_start, held)
    final = _override(
        cfg,
        **{
            "validation.folds": None,
            "validation.fold": None,
            "validation.n_runs": 0,
            "recognition.operating_point": None,
            "recognition.entry_penalty": float(penalty),
            "recognition.grammar_scale": float(scale),
        },
    )
    print(f"\n===== {name}: all training runs, entry penalty {penalty:g}, grammar scale {scale:g} =====")
    res = run(final)
    res["summary"]["validation"] = {"folds": folds, "held_out_runs": n_held, "rows": rows}
    res["summary"]["timings"]["cross_validation_s"] = (
        time.perf_counter() - t_start - res["summary"]["timings"]["total_s"]
    )
    with open(os.path.join(str(out_dir), "summary.json"), "w") as fh:
        json.dump(res["summary"], fh, indent=1, default=str)
    print(grid_text)
    return res


def _record_point(cfg, penalty: float, scale: float) -> None:
    """Write the chosen operating point into ``cfg.recognition`` (in place)."""
    try:
        from omegaconf import OmegaConf, open_dict

        if OmegaConf.is_config(cfg):
            with open_dict(cfg):
                cfg.recognition.entry_penalty = float(penalty)
                cfg.recognition.grammar_scale = float(scale)
            return
    except ImportError:
        pass
    cfg.recognition["entry_penalty"] = float(penalty)
    cfg.recognition["grammar_scale"] = float(scale)


def _validation_only(
    cfg, name, out_dir, rows, penalty, scale, hmm, em, timings, t_start, runs: list[str] | None = None
) -> ExperimentResult:
    """A selection job: the validation grid only (no test decoding), its best row in
    ``summary.json`` and, with ``docs.select_section``, as a row of that generated docs table."""
    if not rows:
        raise ValueError(
            "validation.only: needs validation runs (validation.n_runs > 0) and recognition.operating_point"
        )
    best = next(r for r in rows if r["chosen"])
    timings["total_s"] = time.perf_counter() - t_start
    summary = {
        "name": name,
        "validation_best": best,
        "validation_rows": rows,
        "validation_runs": list(runs or []),
        "hmm": hmm,
        "em": em,
        "timings": timings,
    }
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1, default=str)
    print(
        f"{name}: validation best {best['score']:.1f} (recognised {best['recognized']:.1f}, inserted "
        f"{best['inserted']:.1f} %) at entry penalty {penalty:g}, grammar scale {scale:g}"
    )
    section = _get(_get(cfg, "docs", {}) or {}, "select_section")
    vcfg = _get(cfg, "validation", {}) or {}
    seeds, folds = _plain(_get(vcfg, "seeds")), _get(vcfg, "folds")
    data = f"seeds {', '.join(map(str, seeds))}" if seeds else f"seed {int(_get(cfg, 'seed', 0))}"
    if folds is not None:
        data += f", {folds}-fold cross-validation over the training runs"
    if section and (_command() or bool(_get(_get(cfg, "docs", {}) or {}, "force", False))):
        p = upsert_docs_row(
            docs_path(cfg),
            str(section),
            [
                "job overrides",
                "val. recognised %",
                "val. substituted %",
                "val. deleted %",
                "val. inserted %",
                "val. accuracy (rec - ins)",
                "chosen penalty / scale",
            ],
            job_key() or name,
            [
                f"{best['recognized']:.1f}",
                f"{best['substituted']:.1f}",
                f"{best['deleted']:.1f}",
                f"{best['inserted']:.1f}",
                f"{best['recognized'] - best['inserted']:.1f}",
                f"{penalty:g} / {scale:g}",
            ],
            preamble=f"`python scripts/recognize.py -m experiment={name}` (validation runs only, {data}; "
            f"the test set is not decoded). Each row: the validation rates at the operating point its job chose by "
            f"`recognition.operating_point` ({_plain(_get(cfg.recognition, 'operating_point'))}).",
        )
        print(f"docs row written to {p}")
    return ExperimentResult(summary=summary, validation_rows=rows)


def frame_accuracy(refs: list, hyps: list) -> float:
    """Share of frames whose decoded label equals the reference label (refs: per-run segment
    lists; hyps: per-run recognised segments with .label/.start/.end)."""
    good = total = 0
    for ref, hyp in zip(refs, hyps):
        T = max([s.end for s in ref] + [h.end for h in hyp] + [0])
        a = np.full(T, "", dtype=object)
        b = np.full(T, "\0", dtype=object)
        for s in ref:
            a[s.start : s.end] = s.label
        for h in hyp:
            b[h.start : h.end] = h.label
        good += int((a == b).sum())
        total += int(sum(s.end - s.start for s in ref))
    return good / max(total, 1)


def _decode(net, xs: list, batch_size: int, beam, device: str) -> list:
    out = []
    order = np.argsort([x.shape[0] for x in xs])
    res = [None] * len(xs)
    for s in range(0, len(xs), batch_size):
        idx = order[s : s + batch_size]
        L = torch.tensor([xs[i].shape[0] for i in idx])
        X = torch.zeros(len(idx), int(L.max()), xs[0].shape[1], dtype=torch.float64)
        for b, i in enumerate(idx):
            X[b, : L[b]] = xs[i]
        r = recognize(net, X.to(device), L, beam=beam)
        for b, i in enumerate(idx):
            res[i] = r.segments[b]
    out.extend(res)
    return out


def _score_all(cfg, corpus, test_runs, feats_by_track, hyps, tracks, background) -> ScoreTable:
    rec = cfg.recognition
    tol = int(_get(rec, "tolerance", 0))
    min_w = float(_get(rec, "min_insertion_width", 0.0))
    width_col = _get(rec, "width_column")
    labels = list(_plain(rec.scored_labels))
    items, widths = [], {}
    for k, r in enumerate(test_runs):
        prepared = feats_by_track[tracks[0]][1][r.run_id][1]
        if width_col and width_col in prepared.aux:
            wf = distance_width(prepared.aux[width_col])
        else:
            wf = None
        refs = {t: events_from_segments(feats_by_track[t][1][r.run_id][1].tracks[t], background) for t in tracks}
        hs = {t: events_from_segments(hyps[t][k], background) for t in tracks}
        if bool(_get(rec, "indoor_channels", False)):
            pairing = _plain(_get(rec, "pair_places")) or {}
            chans = channel_events(
                refs["left"], refs["right"], hs["left"], hs["right"], min_overlap=float(pairing.get("min_overlap", 0.0))
            )
        else:
            chans = [(t, refs[t], hs[t]) for t in tracks]
        for ch, rf, hp in chans:
            key = f"{r.run_id}/{ch}"
            items.append((key, rf, hp))
            if wf is not None:
                widths[key] = wf
    return score(items, labels, tolerance=tol, min_insertion_width=min_w, widths=widths, ignore=[PAIR_IGNORE])


def job_logger(cfg, out_dir: str):
    """The job's Lightning logger from ``cfg.logger`` (the ``logger`` group), writing under
    ``out_dir`` whatever its ``save_dir`` (every output of the job lies in its output folder;
    ``run_seeds`` gives each seed its own); None for ``logger=none`` or no node."""
    node = _get(cfg, "logger")
    if node is None:
        return None
    from hydra.utils import instantiate

    return instantiate(node, **({"save_dir": str(out_dir)} if "save_dir" in node else {}))


def track_callbacks(cfg, out_dir: str, track: str) -> list:
    """Fresh callbacks of ``cfg.callbacks`` (the ``callbacks`` group) for one track's Trainer;
    a checkpoint callback saves under ``<out_dir>/checkpoints/<track>`` (iter001.ckpt, ...,
    last.ckpt)."""
    from hydra.utils import instantiate

    out = []
    for node in (_get(cfg, "callbacks") or {}).values():
        if node is None:
            continue
        extra = {"dirpath": os.path.join(str(out_dir), "checkpoints", track)} if "dirpath" in node else {}
        out.append(instantiate(node, **extra))
    return out


def resume_checkpoint(cfg, track: str) -> str | None:
    """The Lightning checkpoint a track's EM resumes from, by ``cfg.ckpt_path``: an earlier run's
    output folder or its ``checkpoints/`` folder (each track from its ``<track>/last.ckpt``
    there, or a later ``iterNNN.ckpt``; a track without one trains from the start) or a mapping
    ``{track: file}`` (any ``iterNNN.ckpt``). Paths as in ``resolve_data_path``; a missing one is
    a ``ValueError``."""
    spec = _plain(_get(cfg, "ckpt_path"))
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
    if not root.is_dir():
        raise ValueError(
            f"ckpt_path: {root} is not a folder (an earlier run's output folder or its checkpoints/ "
            f"folder; or {{track: file}} for single checkpoints)"
        )
    for d in (root / "checkpoints" / track, root / track):
        latest = _latest_checkpoint(d)
        if latest is not None:
            return latest
    log.info("ckpt_path: no %s/last.ckpt under %s: track %s trains from the start", track, root, track)
    return None


def _latest_checkpoint(folder: Path) -> str | None:
    """``last.ckpt`` of a checkpoint folder, or its ``iterNNN.ckpt`` of a later iteration (a run
    killed between writing the two)."""
    import re

    last = folder / "last.ckpt"
    if not last.is_file():
        return None
    ck = load_checkpoint(last, "training checkpoint")
    step = int(ck.get("global_step", -1)) if isinstance(ck, dict) else -1
    later = [
        (int(m.group(1)), p)
        for p in folder.glob("iter*.ckpt")
        if (m := re.fullmatch(r"iter(\d+)\.ckpt", p.name)) and int(m.group(1)) > step
    ]
    return str(max(later)[1]) if later else str(last)


def _is_tensorboard(logger) -> bool:
    if logger is None:
        return False
    from lightning.pytorch.loggers import TensorBoardLogger

    return isinstance(logger, TensorBoardLogger)


def _tensorboard(
    logger,
    name,
    table,
    short,
    text,
    summary,
    sweep_rows,
    validation_rows,
    n_iter,
    run_id,
    feats_by_track,
    hyps,
    tracks,
    background,
) -> None:  # run_id: the first test run
    """The job's results in TensorBoard beside the training curves (step = EM iteration; the
    embedded passes log ``train/embedded/loglik/<track>`` themselves, continuing the count):
    ``test/<rate>`` and ``test/n_<count>`` at the last iteration, the tables (text), the
    confusion matrix and the decoded-vs-true figure of one test run; one HParams session per
    validation grid point, test sweep penalty and the chosen point (``hparams/...``)."""
    if logger is None:
        return
    rates = {f"test/{k}": float(v) for k, v in table.rates().items()}
    rates.update({f"test/n_{k}": float(v) for k, v in table.totals.items()})
    rates.update({f"test/frame_accuracy/{t}": 100.0 * float(a) for t, a in summary.get("frame_accuracy", {}).items()})
    logger.log_metrics(rates, step=n_iter)
    if not _is_tensorboard(logger):
        logger.save()
        return
    w = logger.experiment
    w.add_text("test/tables", "<pre>" + text + "</pre>", global_step=n_iter)
    w.add_figure("test/confusion", confusion_figure(table, short, title=name), global_step=n_iter, close=True)
    if run_id is not None:  # the first test run (hyps[track][0])
        from ..corpora.plots import log_run_plot

        prepared = feats_by_track[tracks[0]][1][run_id][1]
        # the tracks decoded on the same frames (features of one pipeline)
        decoded = {t: hyps[t][0] for t in tracks if feats_by_track[t] is feats_by_track[tracks[0]]}
        try:
            log_run_plot(
                w, f"test/decoded/{run_id}", prepared, None, step=n_iter, decoded=decoded, background=tuple(background)
            )
        except (ValueError, KeyError) as exc:  # a run without plottable panels: the figure only
            log.warning("decoded-vs-true figure of %s: %s", run_id, exc)
    job = {"hmm/" + k: v for k, v in summary["hmm"].items()}
    job.update({"em/" + k: v for k, v in summary["em"].items()})
    job["name"] = name
    sessions = []
    for r in validation_rows:
        sessions.append(
            (
                f"validation/penalty_{r['entry_penalty']:g}_scale_{r['grammar_scale']:g}",
                {
                    **job,
                    "split": "validation",
                    "entry_penalty": float(r["entry_penalty"]),
                    "grammar_scale": float(r["grammar_scale"]),
                },
                {
                    **{f"val/{k}": r[k] for k in ("recognized", "substituted", "deleted", "inserted", "score")},
                    "val/chosen": float(bool(r.get("chosen"))),
                },
            )
        )
    for r in sweep_rows:
        sessions.append(
            (
                f"test_sweep/penalty_{r['entry_penalty']:g}",
                {
                    **job,
                    "split": "test_sweep",
                    "entry_penalty": float(r["entry_penalty"]),
                    "grammar_scale": float(summary["grammar_scale"]),
                },
                {f"test/{k}": r[k] for k in ("recognized", "substituted", "deleted", "inserted")},
            )
        )
    pen = summary["entry_penalty"]
    sessions.append(
        (
            "test",
            {
                **job,
                "split": "test",
                "entry_penalty": pen if isinstance(pen, (int, float)) else str(pen),
                "grammar_scale": float(summary["grammar_scale"]),
            },
            rates,
        )
    )
    from ..training.tb import log_hparam_sessions

    log_hparam_sessions(w, sessions)
    w.flush()
