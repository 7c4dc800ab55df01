"""Hybrid HMM2 / network recognition experiments (``cfg.hybrid`` set; ``experiment=*_hybrid``; the
recogniser's own pieces - decoding, checkpoints - are :mod:`hmm2torch.recognition.hybrid`).

For every track, measured in one run on the same split and features:

* ``gaussian`` - the Gaussian-mixture recogniser exactly as the plain experiment trains it;
* ``random_forest`` - a per-frame random forest (scikit-learn, ``hybrid.forest_trees`` trees)
  on the raw sensor frames, its frame labels cut into segments (no HMM);
* ``forest_hmm2`` - the frozen forest (on the features) as scaled-likelihood emissions of the
  hybrid HMM2s (:class:`~hmm2torch.neural.FrozenClassifierEmission`), transitions by EM;
* ``hybrid`` - the network emission (:class:`~hmm2torch.neural.NeuralEmission`) trained at frame
  level on forced alignments, optionally then by sequence training (MMI or ML), transitions by
  EM with the network fixed.

Decode-time settings of the HMM2 systems (entry penalty, prior scale alpha) are chosen on a
validation split of the training part (the last ``hybrid.val_fraction`` of the training runs,
or of the training run in time), never on the test part; with ``hybrid.refit`` the network and
the forest are then retrained on the whole training part (the network for the chosen number
of epochs). Frame accuracy and segment scores of every system go to a table, summary.json,
TensorBoard and a checkpoint (configs + state dicts, no pickled objects).
"""

from __future__ import annotations

import json
import logging
import os
import time

import numpy as np
import torch

from ..corpora import Corpus
from ..neural import FrozenClassifierEmission, NeuralEmission
from ..training.hybrid import (
    HybridModels,
    Seg,
    SequenceTarget,
    build_hybrid_models,
    chunk_runs,
    fit_transitions,
    frame_train,
    split_runs,
    state_counts,
    train_frames,
    uniform_alignment,
)
from ..recognition.embedded import label_sequence
from ..recognition.grammar import estimate_edges, parse_grammar, sequence_grammar
from ..recognition.hybrid import decode_runs, drop_self_edges, frame_segments, save_hybrid
from ..recognition.network import compile_network
from ..recognition.scoring import ScoreTable, events_from_segments, format_confusion, format_global, score

__all__ = ["run_hybrid", "validation_corpus", "format_comparison"]

log = logging.getLogger("hmm2torch.recognition")


def _exp():
    from . import (
        recognition as experiment,
    )  # the plain experiment's helpers (corpus, features, Gaussian models, scoring)

    return experiment


def validation_corpus(
    source: str = "hmm2torch.experiments.recognition.wall_following_corpus",
    validation_fraction: float = 0.25,
    snap: bool = True,
    **source_kwargs,
) -> Corpus:
    """The corpus of a model-selection run: ``source(**source_kwargs)``'s training part only,
    its last ``validation_fraction`` held out as ``test`` (the last runs when there are at least
    4 training runs, else the end of every training run in time, cut at a segment boundary when
    ``snap``, which is also given to a source that takes it); the source's test part is dropped, so nothing chosen on this corpus has seen it."""
    import importlib

    if not 0 < float(validation_fraction) < 1:
        raise ValueError(f"validation_fraction: expected a value in (0, 1), got {validation_fraction!r}")
    mod, _, fn = str(source).rpartition(".")
    try:
        factory = getattr(importlib.import_module(mod), fn)
    except (ImportError, AttributeError, ValueError) as exc:
        raise ValueError(f"source: cannot import {source!r}: {exc}") from exc
    import inspect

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
        parts = [
            _exp().split_in_time(r, 1.0 - float(validation_fraction), snap=snap, suffixes=("fit", "val")) for r in train
        ]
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


def _frame_acc(refs: list, hyps: list) -> float:
    return _exp().frame_accuracy(refs, hyps)


def _score(cfg, refs_by_run: list, hyps_by_run: list, track: str, background) -> ScoreTable:
    rec = cfg.recognition
    g = _exp()._get
    items = [
        (f"{k}/{track}", events_from_segments(r, background), events_from_segments(h, background))
        for k, (r, h) in enumerate(zip(refs_by_run, hyps_by_run))
    ]
    return score(
        items,
        list(_exp()._plain(rec.scored_labels)),
        tolerance=int(g(rec, "tolerance", 0)),
        min_insertion_width=float(g(rec, "min_insertion_width", 0.0)),
        ignore=[_exp().PAIR_IGNORE],
    )


def _choose(cfg, grammar, hm: HybridModels, val_runs, track, background, penalties, alphas, scale):
    """Entry penalty and alpha maximising recognised - inserted % (then frame accuracy) on the
    validation runs. Returns (penalty, alpha, rows)."""
    rows, best = [], None
    old_alpha = hm.shared.alpha
    for a in alphas:
        hm.shared.alpha = float(a)
        for pen in penalties:
            net = hm.attach(compile_network(grammar, hm.models, entry_penalty=float(pen), grammar_scale=scale))
            hyps = decode_runs(net, [x for x, _ in val_runs], hm.shared)
            refs = [segs for _, segs in val_runs]
            t = _score(cfg, refs, hyps, track, background)
            r = t.rates()
            fa = _frame_acc(refs, hyps)
            row = {"alpha": float(a), "entry_penalty": float(pen), "frame_accuracy": fa, **r}
            rows.append(row)
            key = (r["recognized"] - r["inserted"], fa)
            if best is None or key > best[0]:
                best = (key, float(pen), float(a))
    hm.shared.alpha = old_alpha
    return best[1], best[2], rows


def _grammar(cfg, track, labels, train_runs_segs):
    rec = cfg.recognition
    g_ = _exp()._get
    grammars_cfg = _exp()._plain(rec.grammar)
    text = grammars_cfg[track] if isinstance(grammars_cfg, dict) else str(grammars_cfg)
    g = parse_grammar(text, models=list(labels))
    if bool(g_(rec, "estimate_edges", True)):
        g = estimate_edges(
            g, [label_sequence(s) for s in train_runs_segs], smoothing=float(g_(rec, "edge_smoothing", 0.5))
        )
    return g, text


def _sequence_targets(hm: HybridModels, runs, chunk_frames: int):
    out = []
    for x, segs in chunk_runs(runs, chunk_frames):
        segs = [s for s in segs if s.label in hm.offsets]
        if not segs:
            continue
        labels = label_sequence(segs)
        net = compile_network(sequence_grammar(labels), hm.models)
        out.append(SequenceTarget(x, net.model.log_params(), hm.composite_index(net)))
    return out


def _table_row(name, track, table: ScoreTable, fa: float) -> dict:
    r = table.rates()
    return {
        "system": name,
        "track": track,
        "frame_accuracy": 100.0 * fa,
        **r,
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


# ----------------------------------------------------------------------------- the experiment
def run_hybrid(cfg) -> dict:
    """The hybrid experiment of one config (see the module docstring and conf/experiment/*_hybrid.yaml)."""
    from hydra.utils import instantiate
    from sklearn.ensemble import RandomForestClassifier

    ex = _exp()
    g_, plain = ex._get, ex._plain
    t_start = time.perf_counter()
    out_dir = g_(cfg, "output_dir") or os.getcwd()
    os.makedirs(out_dir, exist_ok=True)
    name = str(g_(cfg, "name", "hybrid"))
    rec, hy = cfg.recognition, cfg.hybrid
    hmm, em = dict(plain(cfg.hmm)), dict(plain(cfg.em))
    seed = int(g_(cfg, "seed", 0))
    torch.manual_seed(seed)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    corpus: Corpus = ex.load_corpus(cfg)
    corpus, _, _ = ex.place_models(corpus, cfg.recognition)
    train_runs, test_runs = corpus.split_runs("train"), corpus.split_runs("test")
    timings["corpus_s"] = time.perf_counter() - t0
    tracks = list(plain(rec.tracks))
    track_features = g_(rec, "track_features") or {}
    background = list(plain(rec.background))
    scale = float(g_(rec, "grammar_scale", 1.0))
    gauss_pen = plain(g_(rec, "entry_penalty", 0.0))
    min_len = int(g_(cfg, "min_segment_length", 1))
    tb_dir = os.path.join(out_dir, "tb")
    rows, sweeps, histories, ckpts, hyps_sys, feats_by_track = [], {}, {}, {}, {}, {}
    timings.update(gaussian_s=0.0, forest_s=0.0, hybrid_train_s=0.0, hybrid_decode_s=0.0)
    decode_frames = 0
    for track in tracks:
        node = track_features[track] if track in track_features else cfg.features
        pipe = ex.build_pipeline(node, corpus)
        feats = {r.run_id: ex._features(pipe, r) for r in train_runs + test_runs}
        xs_test = [feats[r.run_id][0] for r in test_runs]
        tr_all = [
            (feats[r.run_id][0], [Seg(s.start, s.end, s.label) for s in feats[r.run_id][1].tracks[track]])
            for r in train_runs
        ]
        # ---- Gaussian recogniser (as the plain experiment)
        t0 = time.perf_counter()
        gmodels, _ = ex.train_track_models(corpus, track, pipe, hmm, em, min_length=min_len)
        g, _ = _grammar(cfg, track, list(gmodels), [s for _, s in tr_all])
        # hybrid models may have one state: their grammar has no node self-edges
        gh = drop_self_edges(g) if int(g_(hy, "n_states", 1)) == 1 else g
        gnet = compile_network(g, gmodels, entry_penalty=gauss_pen, grammar_scale=scale)
        hyps_g = decode_runs(gnet, xs_test)
        timings["gaussian_s"] += time.perf_counter() - t0
        feats_by_track[track] = (pipe, feats)
        hyps_sys.setdefault("gaussian", {})[track] = hyps_g
        labels = list(gmodels)
        # ---- validation split of the training part
        val_frac = float(g_(hy, "val_fraction", 0.2))
        tr, va = split_runs(tr_all, val_frac)
        n_st = int(g_(hy, "n_states", 1))
        sizes = {lab: n_st for lab in labels}
        N = sum(sizes.values())
        D = xs_test[0].shape[1]
        pen_grid = [float(p) for p in plain(g_(hy, "penalty_grid", [0.0]))]
        alpha_grid = [float(a) for a in plain(g_(hy, "alpha_grid", [1.0]))]
        # ---- per-frame random forest on the raw frames (all of the training part)
        t0 = time.perf_counter()
        n_trees = int(g_(hy, "forest_trees", 300))

        def frame_labels(run, n=None):
            y = np.full(run.n_frames if n is None else n, "", dtype=object)
            for s in run.tracks[track]:
                y[s.start : s.end] = s.label
            return y

        raw_tr = np.concatenate([np.asarray(r.frames, dtype=np.float64) for r in train_runs])
        y_tr = np.concatenate([frame_labels(r) for r in train_runs])
        keep = y_tr != ""
        rf = RandomForestClassifier(n_trees, random_state=seed, n_jobs=int(g_(hy, "forest_jobs", 1)))
        rf.fit(raw_tr[keep], y_tr[keep].astype(str))
        hyps_rf = [frame_segments(rf.predict(np.asarray(r.frames, dtype=np.float64))) for r in test_runs]
        hyps_sys.setdefault("random_forest", {})[track] = hyps_rf

        # ---- the frozen forest (on the features) as HMM2 emissions
        def forest_on(runs_xy):
            X = torch.cat([x for x, _ in runs_xy]).numpy()
            Y = np.concatenate([frame_labels_xy(x, s) for x, s in runs_xy])
            k = np.isin(Y, labels)
            f = RandomForestClassifier(n_trees, random_state=seed, n_jobs=int(g_(hy, "forest_jobs", 1)))
            return f.fit(X[k], Y[k].astype(str))

        def frame_labels_xy(x, segs):
            y = np.full(x.shape[0], "", dtype=object)
            for s in segs:
                y[s.start : s.end] = s.label
            return y

        state_classes = [lab for lab in labels for _ in range(sizes[lab])]
        frozen = FrozenClassifierEmission(forest_on(tr), D, state_classes, unknown_classes="floor")
        fhm = build_hybrid_models(
            frozen, labels, sizes, topology=hmm.get("topology", "left_right"), skip=bool(hmm.get("skip", False))
        )
        frozen.set_priors(state_counts(fhm, uniform_alignment(fhm, tr)))
        fit_transitions(fhm, tr, int(g_(hy, "transition_iter", 3)), em.get("normalization", "second_order"))
        f_pen, f_alpha, f_rows = _choose(cfg, gh, fhm, va, track, background, pen_grid, alpha_grid, scale)
        if bool(g_(hy, "refit", True)):
            frozen.set_classifier(forest_on(tr_all))
        frozen.alpha = f_alpha
        fnet = fhm.attach(compile_network(gh, fhm.models, entry_penalty=f_pen, grammar_scale=scale))
        hyps_f = decode_runs(fnet, xs_test, frozen)
        hyps_sys.setdefault("forest_hmm2", {})[track] = hyps_f
        timings["forest_s"] += time.perf_counter() - t0
        # ---- the network hybrid
        t0 = time.perf_counter()
        shared = instantiate(hy.emission, _convert_="all")
        if not isinstance(shared, NeuralEmission) and callable(shared):  # a _partial_ factory
            shared = shared(n_states=N, n_features=D)
        if not isinstance(shared, NeuralEmission):
            raise ValueError(f"hybrid.emission: expected a NeuralEmission factory, got {type(shared).__name__}")
        hm = build_hybrid_models(
            shared,
            labels,
            sizes,
            topology=hmm.get("topology", "left_right"),
            skip=bool(hmm.get("skip", False)),
            init_from=gmodels if n_st == int(hmm["n_states"]) else None,
        )
        initial = (
            gmodels
            if (n_st == int(hmm["n_states"]) and str(g_(hy, "initial", "gaussian")) == "gaussian")
            else "uniform"
        )
        train_kw = dict(plain(g_(hy, "train", {})))
        hist = frame_train(
            hm,
            tr,
            va,
            n_rounds=int(g_(hy, "n_rounds", 2)),
            initial=initial,
            transition_iter=int(g_(hy, "transition_iter", 3)),
            normalization=em.get("normalization", "second_order"),
            log_dir=os.path.join(tb_dir, track),
            seed=seed,
            **train_kw,
        )
        seq_cfg = plain(g_(hy, "sequence", None))
        seq_hist = []
        if seq_cfg and seq_cfg.get("objective"):
            sq = dict(seq_cfg)
            targets = _sequence_targets(hm, tr, int(sq.pop("chunk_frames", 200)))
            den = compile_network(gh, hm.models)
            seq_hist = _sequence(hm, targets, den, sq, os.path.join(tb_dir, track))
        h_pen, h_alpha, h_rows = _choose(cfg, gh, hm, va, track, background, pen_grid, alpha_grid, scale)
        if bool(g_(hy, "refit", True)):
            epochs = max(1, max(h["best_epoch"] for h in hist) + 1)
            targets_all = _realign(hm, tr_all)
            shared.set_priors(state_counts(hm, targets_all))
            kw = {k: v for k, v in train_kw.items() if k not in ("max_epochs", "patience")}
            train_frames(
                shared,
                [x for x, _ in tr_all],
                targets_all,
                max_epochs=epochs,
                log_dir=os.path.join(tb_dir, track),
                name="refit",
                seed=seed,
                **kw,
            )
            if seq_cfg and seq_cfg.get("objective"):
                sq = dict(seq_cfg)
                targets = _sequence_targets(hm, tr_all, int(sq.pop("chunk_frames", 200)))
                _sequence(
                    hm, targets, compile_network(gh, hm.models), sq, os.path.join(tb_dir, track), name="refit_seq"
                )
            fit_transitions(hm, tr_all, int(g_(hy, "transition_iter", 3)), em.get("normalization", "second_order"))
        timings["hybrid_train_s"] += time.perf_counter() - t0
        shared.alpha = h_alpha
        net = hm.attach(compile_network(gh, hm.models, entry_penalty=h_pen, grammar_scale=scale))
        t0 = time.perf_counter()
        hyps_h = decode_runs(net, xs_test, shared)
        timings["hybrid_decode_s"] += time.perf_counter() - t0
        decode_frames += sum(x.shape[0] for x in xs_test)
        hyps_sys.setdefault("hybrid", {})[track] = hyps_h
        sweeps[track] = {
            "hybrid": h_rows,
            "forest_hmm2": f_rows,
            "chosen": {
                "hybrid": {"entry_penalty": h_pen, "alpha": h_alpha},
                "forest_hmm2": {"entry_penalty": f_pen, "alpha": f_alpha},
            },
        }
        histories[track] = {"frame_rounds": hist, "sequence": seq_hist}
        ckpts[track] = save_hybrid(
            os.path.join(out_dir, f"hybrid_{track}.pt"),
            hm,
            gh,
            extra={
                "entry_penalty": h_pen,
                "alpha": h_alpha,
                "pipeline": pipe.state_dict() if hasattr(pipe, "state_dict") else None,
            },
        )
    tables = {}
    for system, hyps in hyps_sys.items():
        tables[system] = ex._score_all(cfg, corpus, test_runs, feats_by_track, hyps, tracks, background)
        fa = {
            t: ex.frame_accuracy([feats_by_track[t][1][r.run_id][1].tracks[t] for r in test_runs], hyps[t])
            for t in tracks
        }
        nf = {
            t: sum(s.end - s.start for r in test_runs for s in feats_by_track[t][1][r.run_id][1].tracks[t])
            for t in tracks
        }
        acc = sum(fa[t] * nf[t] for t in tracks) / max(1, sum(nf.values()))
        rows.append(
            {
                **_table_row(system, "+".join(tracks), tables[system], acc),
                "frame_accuracy_per_track": {t: 100.0 * a for t, a in fa.items()},
            }
        )
    timings["total_s"] = time.perf_counter() - t_start
    timings["hybrid_decode_frames_per_s"] = decode_frames / max(timings["hybrid_decode_s"], 1e-9)
    text = format_comparison(rows, f"{name}: test part, every system measured in this run")
    for system in ("hybrid", "gaussian"):
        text += (
            "\n\n"
            + format_confusion(tables[system], None, title=f"{system} {name}")
            + "\n\n"
            + format_global(tables[system], title=f"{system} {name}")
        )
    text += "\n\nchosen on the validation split: " + json.dumps({t: s["chosen"] for t, s in sweeps.items()})
    print(text)
    os.makedirs(os.path.join(out_dir, "tables"), exist_ok=True)
    with open(os.path.join(out_dir, "tables", f"{name}.txt"), "w") as f:
        f.write(text + "\n")
    summary = {
        "name": name,
        "rows": rows,
        "validation_sweeps": sweeps,
        "training": histories,
        "timings": timings,
        "hybrid": plain(hy),
        "hmm": hmm,
        "em": em,
        "checkpoints": ckpts,
    }
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1, default=str)
    try:
        from torch.utils.tensorboard import SummaryWriter

        w = SummaryWriter(os.path.join(tb_dir, "tables"))
        w.add_text("tables", "<pre>" + text + "</pre>")
        for r in rows:
            for k in ("frame_accuracy", "recognized", "inserted"):
                w.add_scalar(f"{r['track']}/{r['system']}/{k}", r[k])
        w.close()
    except ImportError:  # pragma: no cover
        log.warning("tensorboard is not installed: no TensorBoard tables")
    print(
        f"\n{name}: {timings['total_s']:.1f} s (gaussian {timings['gaussian_s']:.1f}, forest {timings['forest_s']:.1f}, "
        f"hybrid training {timings['hybrid_train_s']:.1f}, hybrid decoding {timings['hybrid_decode_s']:.2f} s); "
        f"outputs in {out_dir}"
    )
    return {
        "rows": rows,
        "text": text,
        "summary": summary,
        "checkpoints": ckpts,
        "table": tables["hybrid"],
        "tables": tables,
    }


def _realign(hm, runs):
    from ..training.hybrid import align

    return align(hm, runs)


def _sequence(hm, targets, den_net, sq: dict, log_dir: str, name: str = "sequence"):
    from ..training.hybrid import sequence_train

    sq = dict(sq)
    objective = str(sq.pop("objective"))
    return sequence_train(
        hm.shared,
        targets,
        den_net.model.log_params(),
        hm.composite_index(den_net),
        objective=objective,
        log_dir=log_dir,
        name=name,
        **sq,
    )
