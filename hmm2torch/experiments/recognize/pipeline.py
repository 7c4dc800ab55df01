"""The recognition job as a composition of stages:

    data (prepare_data) -> train (train_place_models) -> select (validation_grid, select_point)
    -> compile + decode + evaluate (evaluate_test) -> report (summary.json, TensorBoard,
    checkpoint, docs fragments)

``run(cfg)`` is what ``scripts/recognize.py`` calls (Hydra config ``recognize``). Cross-validation
folds (``validation.folds``) and seeds (``seeds``) are loops over the same stages: each fold runs
data -> train -> validation grid, the pooled grid selects the point, and one final run trains on
all training runs; each seed (and ``compare`` variant) is one run of its own config.
"""

from __future__ import annotations

import csv
import os
import time
from dataclasses import dataclass, field, replace
from typing import Any, Union

import torch

from ...corpora import Corpus
from ...model import HMM2
from ...recognition.network import Network
from ...recognition.paper import PAPER
from ...recognition.protocol import duration_text, format_seed_table, format_validation, seed_row
from ...recognition.scoring import ScoreTable
from ..config import RecognizeConfig, override, plain, to_recognize_config
from . import report
from .cache import Cache
from .data import JobData, prepare_data, resolve_data_path, with_seed
from .decode import Hypotheses
from .evaluate import evaluate_test, validation_grid
from .seeds import duration_curves, plot_durations, study_text
from .select import OperatingPoint, configured_point, select_point, select_pooled
from .train import PlaceModels, TrainContext, job_logger, resume_checkpoint, train_place_models

__all__ = [
    "RunResult",
    "SelectionResult",
    "SeedsResult",
    "JobResult",
    "run",
    "run_experiment",
    "run_single",
    "selection_only",
    "run_folds",
    "run_seeds",
]


@dataclass
class RunResult:
    """One run decoded on its test runs."""

    table: ScoreTable
    text: str
    summary: dict[str, Any]
    paths: list[str]
    networks: dict[str, Network]
    models: dict[str, dict[str, HMM2]]
    hyps: Hypotheses
    corpus: Corpus


@dataclass
class SelectionResult:
    """A validation-only (selection) job: its grid and chosen row; no test decode."""

    summary: dict[str, Any]
    validation_rows: list[dict]


@dataclass
class SeedsResult:
    """A run per seed (and variant): flat rows, the printed tables, every run's summary."""

    rows: list[dict]
    text: str
    summaries: list[dict] = field(default_factory=list)


JobResult = Union[RunResult, SelectionResult, SeedsResult]


def run(cfg: Any) -> JobResult:
    """Run the job of a config (``DictConfig`` from Hydra, or ``RecognizeConfig``): the hybrid job
    when ``hybrid`` is set, a seed study with ``seeds``, else one experiment. Every Trainer of
    the job runs where ``trainer`` says (``trainer=ddp``: each EM fit on several processes, their
    statistics all-reduced); every process runs the whole job (the same models, decodes and
    rates), rank 0 writes the run folder, the others ``<run folder>/.rank<k>/``."""
    from ...training.lightning import trainer_defaults
    from ..distributed import check_launcher, process_rank, trainer_placement

    cfg = to_recognize_config(cfg)
    check_study(cfg)
    check_launcher(cfg)
    rank = process_rank()
    if rank > 0:  # the other processes of trainer=ddp / slurm: the same job, its outputs apart
        cfg = replace(cfg, output_dir=os.path.join(_out_dir(cfg), f".rank{rank}"), logger=None)
    with trainer_defaults(**trainer_placement(cfg.trainer)):
        if cfg.hybrid is not None:
            from ..hybrid import run_hybrid

            return run_hybrid(cfg)
        if cfg.seeds:
            return run_seeds(cfg)
        return run_experiment(cfg)


def check_study(cfg: RecognizeConfig) -> None:
    """``ValueError`` before any work for study keys the job would not use: ``seeds`` or
    ``compare`` with ``hybrid`` (one run of one seed), ``compare`` without ``seeds`` (its variants
    run on every seed of the list), ``seeds`` with ``validation.only`` (a selection job pools
    seeds by ``validation.seeds``)."""
    if cfg.hybrid is not None and (cfg.seeds or cfg.compare):
        key = "seeds" if cfg.seeds else "compare"
        raise ValueError(f"{key}: the hybrid job is one run of one seed (seed=S); drop it ({key}=null)")
    if cfg.compare and not cfg.seeds:
        raise ValueError(
            f"compare: its variants {cfg.compare!r} run on every seed of `seeds`, which is empty; "
            "give seeds=[S] to compare on one seed, or compare=null for one run"
        )
    if cfg.seeds and cfg.validation.only:
        raise ValueError(
            "seeds: a validation.only selection job runs one seed (seeds=null seed=S) or pools the seeds "
            "of validation.seeds"
        )


def run_experiment(cfg: RecognizeConfig) -> RunResult | SelectionResult:
    """One experiment: with ``validation.folds`` by cross-validation, else one run."""
    if cfg.validation.folds is not None:
        return run_folds(cfg)
    return run_single(cfg)


def _out_dir(cfg: RecognizeConfig) -> str:
    out = cfg.output_dir or os.getcwd()
    os.makedirs(out, exist_ok=True)
    return out


def _cache(cfg: RecognizeConfig) -> Cache:
    return Cache(resolve_data_path(cfg.cache_dir) if cfg.cache_dir else None)


def _cache_info(cache: Cache, data: JobData, models: PlaceModels) -> dict[str, Any]:
    hits = {"corpus": data.corpus_cached, **{f"models/{t}": tm.cached for t, tm in models.tracks.items()}}
    return {"dir": None if cache.folder is None else str(cache.folder), **hits}


def _select(cfg: RecognizeConfig, data: JobData, models: PlaceModels, timings: dict) -> OperatingPoint:
    """The operating point: chosen on the validation runs when there are some and a grid."""
    grid = cfg.recognition.operating_point
    if not (data.val_runs and grid is not None):
        return configured_point(cfg.recognition)
    t0 = time.perf_counter()
    point = select_point(validation_grid(cfg, data, models, grid), grid)
    timings["validation_s"] = time.perf_counter() - t0
    print(
        f"operating point chosen on {len(data.val_runs)} validation runs ({grid.criterion}): "
        f"entry penalty {point.entry_penalty:g}, grammar scale {point.grammar_scale:g}"
    )
    return point


def run_single(cfg: RecognizeConfig) -> RunResult | SelectionResult:
    """data -> train -> select -> evaluate -> report, writing into ``cfg.output_dir``."""
    from ...training.lightning import use_one_log_handler

    t_start = time.perf_counter()
    out_dir = _out_dir(cfg)
    use_one_log_handler()
    resume = {t: resume_checkpoint(cfg.ckpt_path, t) for t in cfg.recognition.tracks}  # checked before any work
    logger = job_logger(cfg.logger, out_dir)
    torch.manual_seed(cfg.seed)
    cache = _cache(cfg)
    data = prepare_data(cfg, cache)
    ctx = TrainContext(out_dir, logger, cfg.callbacks, resume, cfg.ckpt_path)
    models = train_place_models(cfg, data, cache, ctx)
    timings: dict[str, float] = {**data.timings, **models.timings, "decode_s": 0.0}
    point = _select(cfg, data, models, timings)
    if cfg.validation.only:
        timings["total_s"] = time.perf_counter() - t_start
        return selection_only(cfg, out_dir, point, timings, [r.run_id for r in data.val_runs])
    test = evaluate_test(cfg, data, models, point)
    timings["decode_s"] = test.decode_s
    text = report.result_text(cfg, test.table)
    print(text)
    print(
        "\nframe accuracy (test frames whose decoded label is the true one): "
        + ", ".join(f"{t} {100 * a:.1f} %" for t, a in test.frame_accuracy.items())
    )
    if point.rows:
        print(report.validation_text(point.rows, len(data.val_runs)))
    cache_info = _cache_info(cache, data, models)
    if any(v for k, v in cache_info.items() if k != "dir"):
        print(
            f"cache ({cache.folder}): "
            + ", ".join(f"{k} {'hit' if v else 'miss'}" for k, v in cache_info.items() if k != "dir")
        )
    if test.sweep_rows:
        print("\nentry-penalty sweep (% of seen):")
        for r in test.sweep_rows:
            print(
                f"  penalty {r['entry_penalty']:7.1f}: recognised {r['recognized']:5.1f}  substituted "
                f"{r['substituted']:5.1f}  deleted {r['deleted']:5.1f}  inserted {r['inserted']:5.1f}"
            )
    timings["total_s"] = time.perf_counter() - t_start
    timings["decode_frames_per_s"] = test.decode_frames / max(timings["decode_s"], 1e-9)
    paths = test.table.save(os.path.join(out_dir, "tables"), cfg.name, report.paper_short(cfg))
    with open(os.path.join(out_dir, "tables", f"{cfg.name}.txt"), "w") as f:
        f.write(text + "\n")
    summary = report.run_summary(cfg, data, models, point, test, timings, cache_info)
    report.write_json(os.path.join(out_dir, "summary.json"), summary)
    report.log_tensorboard(logger, cfg, data, test, text, summary, point)
    ckpt = report.save_checkpoint(os.path.join(out_dir, "checkpoint.pt"), cfg, data, models, test, point, summary)
    if cfg.docs.section:
        p = report.write_report(out_dir, [report.docs_fragment(cfg, cfg.docs.section, text)])
        print(f"docs section {cfg.docs.section!r}: {p} (hmm2-report {out_dir} writes it)")
    print(
        f"\n{cfg.name}: {timings['total_s']:.1f} s (corpus {timings['corpus_s']:.1f}, train {timings['train_s']:.1f}, "
        f"embedded {timings['embedded_s']:.1f}, decode {timings['decode_s']:.2f} s = "
        f"{timings['decode_frames_per_s']:.0f} frames/s); outputs in {out_dir}"
        + (f" (tensorboard --logdir {logger.log_dir})" if report.is_tensorboard(logger) else "")
    )
    return RunResult(
        table=test.table,
        text=text,
        summary=summary,
        paths=paths + [str(ckpt)],
        networks=test.networks,
        models=models.models,
        hyps=test.hyps,
        corpus=data.corpus,
    )


def selection_only(
    cfg: RecognizeConfig, out_dir: str, point: OperatingPoint, timings: dict, runs: list[str]
) -> SelectionResult:
    """A selection job: the validation grid only (no test decoding), its best row in
    ``summary.json`` and, with ``docs.select_section``, a row of that generated docs table."""
    rows = point.rows
    if not rows:
        raise ValueError(
            "validation.only: needs validation runs (validation.n_runs > 0) and recognition.operating_point"
        )
    best = next(r for r in rows if r["chosen"])
    summary = {
        "name": cfg.name,
        "validation_best": best,
        "validation_rows": rows,
        "validation_runs": list(runs),
        "hmm": plain(cfg.hmm),
        "em": plain(cfg.em),
        "timings": timings,
    }
    report.write_json(os.path.join(out_dir, "summary.json"), summary)
    pen, scale = point.entry_penalty, point.grammar_scale
    print(
        f"{cfg.name}: validation best {best['score']:.1f} (recognised {best['recognized']:.1f}, inserted "
        f"{best['inserted']:.1f} %) at entry penalty {pen:g}, grammar scale {scale:g}"
    )
    section = cfg.docs.select_section
    if section:
        v = cfg.validation
        data = f"seeds {', '.join(map(str, v.seeds))}" if v.seeds else f"seed {cfg.seed}"
        if v.folds is not None:
            data += f", {v.folds}-fold cross-validation over the training runs"
        fragment = report.row_fragment(
            cfg,
            section,
            [
                "job overrides",
                "val. recognised %",
                "val. substituted %",
                "val. deleted %",
                "val. inserted %",
                "val. accuracy (rec - ins)",
                "chosen penalty / scale",
            ],
            report.job_overrides() or cfg.name,
            [
                f"{best['recognized']:.1f}",
                f"{best['substituted']:.1f}",
                f"{best['deleted']:.1f}",
                f"{best['inserted']:.1f}",
                f"{best['recognized'] - best['inserted']:.1f}",
                f"{pen:g} / {scale:g}",
            ],
            preamble=f"`python scripts/recognize.py -m experiment={cfg.name}` (validation runs only, {data}; "
            f"the test set is not decoded). Each row: the validation rates at the operating point its job chose by "
            f"`recognition.operating_point` ({plain(cfg.recognition.operating_point)}).",
        )
        print(f"docs row of {section!r}: {report.write_report(out_dir, [fragment])}")
    return SelectionResult(summary=summary, validation_rows=rows)


def _check_folds(cfg: RecognizeConfig) -> tuple[int, list[int] | None]:
    v = cfg.validation
    folds = v.folds
    if isinstance(folds, bool) or not isinstance(folds, int) or folds < 2:
        raise ValueError(f"validation.folds: must be an integer >= 2 (or null), got {folds!r}")
    if cfg.recognition.operating_point is None:
        raise ValueError("validation.folds: needs recognition.operating_point (the grid the folds are decoded on)")
    if cfg.ckpt_path is not None:
        raise ValueError("ckpt_path: resuming is not supported with validation.folds (each fold trains anew)")
    seeds = v.seeds
    if seeds is not None:
        if not v.only:
            raise ValueError(
                "validation.seeds: pools the folds of several seeds' training runs for selection jobs only "
                "(validation.only: true); an experiment's operating point comes from its own seed's folds"
            )
        if not seeds or len(set(seeds)) != len(seeds):
            raise ValueError(f"validation.seeds: expected a list of distinct integer seeds, got {seeds!r}")
    return folds, seeds


def _fold_rows(cfg: RecognizeConfig, fold: tuple[int, int], out_dir: str) -> tuple[list[dict], list[str]]:
    """One cross-validation fold: data (fold held out) -> train (no logger, no callbacks) ->
    validation grid; its rows and best row in ``<out_dir>/summary.json``. Returns (rows, held-out runs)."""
    t_start = time.perf_counter()
    os.makedirs(out_dir, exist_ok=True)
    torch.manual_seed(cfg.seed)
    cache = _cache(cfg)
    data = prepare_data(cfg, cache, fold=fold)
    models = train_place_models(cfg, data, cache, TrainContext(out_dir))
    timings: dict[str, float] = {**data.timings, **models.timings}
    point = _select(cfg, data, models, timings)
    timings["total_s"] = time.perf_counter() - t_start
    fold_cfg = replace(cfg, docs=replace(cfg.docs, section=None, select_section=None))
    res = selection_only(fold_cfg, out_dir, point, timings, [r.run_id for r in data.val_runs])
    return res.validation_rows, res.summary["validation_runs"]


def run_folds(cfg: RecognizeConfig) -> RunResult | SelectionResult:
    """k-fold cross-validation of the operating point (``validation.folds`` = k): the training
    runs are cut into k interleaved folds (``validation_fold``); for each, the models are trained
    on the other folds and the held-out fold is decoded on the whole ``recognition.operating_point``
    grid (``<output>/folds/fold_<i>``); the grids are pooled (counts summed: every training run is
    validated once) and the best point is chosen by the grid's rule. A selection job
    (``validation.only``) stops there; otherwise the models are trained once more on all training
    runs and the test runs decoded at that point."""
    t_start = time.perf_counter()
    folds, sel_seeds = _check_folds(cfg)
    out_dir = _out_dir(cfg)
    grid = cfg.recognition.operating_point
    rows_by_fold, held = [], []
    for s in sel_seeds or [None]:
        seed_cfg = cfg if s is None else with_seed(cfg, s)
        for f in range(folds):
            print(f"\n===== {cfg.name}: " + ("" if s is None else f"seed {s}, ") + f"fold {f + 1} of {folds} =====")
            fold_dir = os.path.join(out_dir, "folds", *([] if s is None else [f"seed_{s}"]), f"fold_{f}")
            rows, runs = _fold_rows(seed_cfg, (f, folds), fold_dir)
            rows_by_fold.append(rows)
            held += [r if s is None else f"seed_{s}/{r}" for r in runs]
    point = select_pooled(rows_by_fold, grid)
    penalty, scale = point.entry_penalty, point.grammar_scale
    over = f"{len(held)} training runs" + ("" if sel_seeds is None else f" of seeds {', '.join(map(str, sel_seeds))}")
    grid_text = format_validation(
        point.rows, title=f"validation grid, {folds}-fold cross-validation over {over} (% of seen)"
    )
    print(
        f"\n{grid_text}\noperating point chosen by {folds}-fold cross-validation "
        f"({grid.criterion}): entry penalty {penalty:g}, grammar scale {scale:g}"
    )
    report.write_json(
        os.path.join(out_dir, "validation.json"),
        {"folds": folds, "held_out_runs": len(held), "rows": point.rows, "rows_by_fold": rows_by_fold},
    )
    if cfg.validation.only:
        timings = {"folds": folds, "total_s": time.perf_counter() - t_start}
        return selection_only(cfg, out_dir, point, timings, held)
    final = replace(
        cfg,
        validation=replace(cfg.validation, folds=None, n_runs=0),
        recognition=replace(cfg.recognition, operating_point=None, entry_penalty=penalty, grammar_scale=scale),
    )
    print(f"\n===== {cfg.name}: all training runs, entry penalty {penalty:g}, grammar scale {scale:g} =====")
    res = run_single(final)
    assert isinstance(res, RunResult)
    res.summary["validation"] = {"folds": folds, "held_out_runs": len(held), "rows": point.rows}
    res.summary["timings"]["cross_validation_s"] = time.perf_counter() - t_start - res.summary["timings"]["total_s"]
    report.write_json(os.path.join(out_dir, "summary.json"), res.summary)
    print(grid_text)
    return res


def run_seeds(cfg: RecognizeConfig) -> SeedsResult:
    """The experiment once per seed in ``cfg.seeds`` (and per ``cfg.compare`` variant: a mapping
    ``key: [values]`` of config overrides tried on the same corpus), each in
    ``<output>/seed_<s>[_<value>]``; ``seeds.csv`` (one row per seed and variant),
    ``seeds_summary.json``, the mean +- std tables beside the paper's and the study's counts and
    duration figure in the output folder; a docs fragment for ``docs.section``."""
    seeds = list(cfg.seeds or [])
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds: repeated values in {seeds}")
    out_dir = _out_dir(cfg)
    compare = cfg.compare or {}
    if not isinstance(compare, dict) or not all(isinstance(v, list) for v in compare.values()):
        raise ValueError(f"compare: expected {{key: [values]}}, got {compare!r}")
    if len(compare) > 1:
        raise ValueError(f"compare: one key at a time, got {sorted(compare)}")
    variants: list[tuple[str, dict]] = [("", {})]
    if compare:
        ((key, values),) = compare.items()
        variants = [(f"{key}={v}", {key: v}) for v in values]
    rows, summaries = [], []
    durations: dict[str, dict] = {}
    empirical: dict = {}
    for s in seeds:
        for vname, updates in variants:
            sub = os.path.join(out_dir, f"seed_{s}" + (f"_{vname.split('=')[-1]}" if vname else ""))
            one = replace(
                with_seed(cfg, s), seeds=None, compare=None, output_dir=sub, docs=replace(cfg.docs, section=None)
            )
            one = override(one, updates) if updates else one
            print(f"\n===== {cfg.name}: seed {s}" + (f", {vname}" if vname else "") + " =====")
            res = run_experiment(one)
            rows.append(seed_row(res.summary, s, vname))
            if s == seeds[0] and cfg.study.duration_labels:
                durations[vname] = duration_curves(cfg.study, res.corpus, res.models, empirical)
            summaries.append({"seed": s, "variant": vname, "summary": res.summary})
    rec = cfg.recognition
    paper = dict(PAPER[rec.paper], key=rec.paper) if rec.paper in PAPER else None
    short = paper["short"] if paper else None
    keys = sorted({k for r in rows for k in r}, key=lambda k: (k not in rows[0], k))
    with open(os.path.join(out_dir, "seeds.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    texts = [format_seed_table(rows, list(rec.scored_labels), short, paper, v) for v, _ in variants]
    extra = study_text(cfg.study, summaries, [v for v, _ in variants])
    text = "\n\n".join(texts + ([extra] if extra else []))
    print(f"\n===== {cfg.name}: {len(seeds)} seeds =====\n" + text)
    report.write_json(
        os.path.join(out_dir, "seeds_summary.json"),
        {"name": cfg.name, "seeds": seeds, "variants": [v for v, _ in variants], "rows": rows, "runs": summaries},
    )
    figure = None
    if durations:
        figure = plot_durations(
            durations,
            empirical,
            os.path.join(out_dir, "duration_pmf.png"),
            title=f"{cfg.name}, seed {seeds[0]}: model duration pmfs vs training segment lengths",
        )
        print(f"duration pmfs plotted: {figure}")
        text += "\n\n" + duration_text(durations, empirical)
    if cfg.docs.section:
        fragment = report.docs_fragment(cfg, cfg.docs.section, text, os.path.basename(figure) if figure else None)
        p = report.write_report(out_dir, [fragment])
        print(f"docs section {cfg.docs.section!r}: {p} (hmm2-report {out_dir} writes it)")
    return SeedsResult(rows=rows, text=text, summaries=summaries)
