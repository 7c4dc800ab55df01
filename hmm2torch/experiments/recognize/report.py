"""The report stage: everything a run writes, all of it below its run folder: the printed tables
(``tables/``), ``summary.json``, TensorBoard beside the training curves, the recogniser
checkpoint, and ``report.json``, the docs fragments that ``hmm2-report`` copies into the
generated sections of ``docs/`` (the job never writes there itself)."""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from pathlib import Path
from typing import Any, Mapping, Sequence

from ...recognition.checkpoint import save_recognition_checkpoint
from ...recognition.paper import PAPER, format_paper
from ...recognition.protocol import format_validation
from ...recognition.scoring import ScoreTable, confusion_figure, format_confusion, format_global, side_by_side
from ..config import RecognizeConfig, plain
from .data import JobData, missing_summary
from .evaluate import TestResult
from .select import OperatingPoint
from .train import PlaceModels

__all__ = [
    "REPORT_FILE",
    "command_line",
    "job_overrides",
    "paper_short",
    "result_text",
    "run_summary",
    "write_json",
    "log_tensorboard",
    "is_tensorboard",
    "save_checkpoint",
    "docs_fragment",
    "row_fragment",
    "write_report",
]

log = logging.getLogger("hmm2torch.recognition")

REPORT_FILE = "report.json"  # the run's docs fragments, read by hmm2-report


def command_line() -> str:
    """``python scripts/recognize.py <overrides>`` of the Hydra job, or '' outside one."""
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():
        return ""
    return f"python scripts/recognize.py {' '.join(HydraConfig.get().overrides.task)}".strip()


def job_overrides() -> str:
    """The Hydra job's override string (``a=1,b=2``), or '' outside a Hydra job."""
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():
        return ""
    return ",".join(HydraConfig.get().overrides.task)


def paper_short(cfg: RecognizeConfig) -> dict[str, str] | None:
    key = cfg.recognition.paper
    return PAPER[key]["short"] if key in PAPER else None


def result_text(cfg: RecognizeConfig, table: ScoreTable) -> str:
    """The confusion matrix and the global rates, beside the paper's when it has the experiment."""
    key, name = cfg.recognition.paper, cfg.name
    ours_c = format_confusion(table, paper_short(cfg), title=f"ours {name}")
    ours_g = format_global(table, title=f"ours {name}")
    if key in PAPER:
        paper_c, paper_g = format_paper(key)
        return ours_c + "\n\n" + paper_c + "\n\n" + side_by_side(ours_g, paper_g)
    return ours_c + "\n\n" + ours_g


def run_summary(
    cfg: RecognizeConfig,
    data: JobData,
    models: PlaceModels,
    point: OperatingPoint,
    test: TestResult,
    timings: dict[str, float],
    cache: dict[str, Any],
) -> dict[str, Any]:
    """summary.json of one run."""
    table = test.table
    return {
        "name": cfg.name,
        "rates_percent": table.rates(),
        "totals": table.totals,
        "timings": timings,
        "fit_log_lik_per_frame": {t: tm.fit_log_lik_per_frame for t, tm in models.tracks.items()},
        "embedded_log_lik": {
            t: tm.embedded_log_lik for t, tm in models.tracks.items() if tm.embedded_log_lik is not None
        },
        "penalty_sweep": test.sweep_rows,
        "frame_accuracy": test.frame_accuracy,
        "cache": cache,
        "hmm": plain(cfg.hmm),
        "em": plain(cfg.em),
        "entry_penalty": point.entry_penalty,
        "grammar_scale": point.grammar_scale,
        "validation": {"runs": [r.run_id for r in data.val_runs], "rows": point.rows},
        "recognition_percent": table.per_label_recognition(),
        "confusion": table.to_dict(),
        "n_train_runs": len(data.train_runs),
        "n_test_runs": len(data.test_runs),
        "missing": missing_summary(cfg.missing, data.missing_readings),
        "grammars": {t: test.networks[t].grammar.text for t in data.tracks},
        "network_sizes": {
            t: {"states": test.networks[t].n_states, "triples": test.networks[t].n_triples} for t in data.tracks
        },
    }


def write_json(path: str | os.PathLike, obj: Any) -> None:
    with open(path, "w") as f:
        json.dump(obj, f, indent=1, default=str)


def is_tensorboard(logger) -> bool:
    if logger is None:
        return False
    from lightning.pytorch.loggers import TensorBoardLogger

    return isinstance(logger, TensorBoardLogger)


# the recognition job's main hparams (dotted config keys, like its overrides)
RECOGNIZE_HPARAM_KEYS = (
    "name",
    "hmm.n_states",
    "hmm.n_components",
    "hmm.covariance_type",
    "hmm.topology",
    "hmm.skip",
    "em.n_iter",
    "em.normalization",
    "em.variance_floor",
    "em.embedded_iter",
    "seed",
)
_GRID_RATES = ("recognized", "substituted", "deleted", "inserted")


def _grid_table(rows: Sequence[Mapping], columns: Sequence[str]) -> str:
    """A markdown table of grid rows: the step (grid index) and ``columns``."""
    head = "| step | " + " | ".join(columns) + " |\n|" + "---|" * (len(columns) + 1) + "\n"
    body = "".join(
        f"| {i} | "
        + " | ".join(f"{r[c]:g}" if isinstance(r.get(c), (int, float)) else str(r.get(c)) for c in columns)
        + " |\n"
        for i, r in enumerate(rows)
    )
    return head + body


def _decoded_figures(writer, cfg: RecognizeConfig, data: JobData, test: TestResult, step: int) -> None:
    """The true / decoded figure of the first test run, a decoded panel under every track's true
    one: one figure when the tracks share their frames, else one per feature pipeline."""
    from ...corpora.plots import default_panels, log_run_plot

    run_id = data.test_runs[0].run_id
    groups: dict[int, list[str]] = {}
    for t in data.tracks:
        groups.setdefault(id(data.features[t]), []).append(t)
    lengths = {len(data.features[t].frames[run_id]) for t in data.tracks}
    if len(lengths) == 1:  # every track on the same frames: one figure with all of them
        groups = {0: list(data.tracks)}
    for tracks in groups.values():
        features = data.features[tracks[0]]
        prepared = features.prepared[run_id]
        decoded = {t: test.hyps[t][0] for t in tracks}
        tag = f"test/decoded/{run_id}" if len(groups) == 1 else f"test/decoded/{run_id}/{'+'.join(tracks)}"
        try:
            panels = [p for p in default_panels(prepared) if p[1] in decoded] or None
            log_run_plot(
                writer, tag, prepared, panels, step=step, decoded=decoded, background=tuple(cfg.recognition.background)
            )
        except (ValueError, KeyError) as exc:  # a run without plottable panels: the figure only
            log.warning("decoded-vs-true figure of %s: %s", run_id, exc)


def log_tensorboard(
    logger, cfg: RecognizeConfig, data: JobData, test: TestResult, text: str, summary: Mapping, point: OperatingPoint
) -> None:
    """The run's results beside the training curves, all in the run's one TensorBoard folder
    (step = the last EM iteration; the embedded passes log ``train/embedded/loglik/<track>``
    themselves, continuing the count): ``test/<rate>``, ``test/n_<count>`` and
    ``test/frame_accuracy/<track>`` once; the tables (text); the confusion matrix; the true /
    decoded figure of the first test run (every track). The validation grid as curves against
    the grid index: ``validation_grid/<rate>``, ``validation_grid/score``, ``validation_grid/chosen``,
    ``validation_grid/entry_penalty`` and ``validation_grid/grammar_scale`` at step = grid index,
    with the text table ``validation_grid/points`` (index -> values); the test penalty sweep the
    same way under ``test_sweep/``. One HParams session: the main keys, every key the overrides
    set, the chosen operating point, ``hp_metric`` = the test recognition rate, named by the
    overrides."""
    if logger is None:
        return
    step = cfg.em.n_iter
    table = test.table
    rates = {f"test/{k}": float(v) for k, v in table.rates().items()}
    rates.update({f"test/n_{k}": float(v) for k, v in table.totals.items()})
    rates.update({f"test/frame_accuracy/{t}": 100.0 * float(a) for t, a in test.frame_accuracy.items()})
    logger.log_metrics(rates, step=step)
    if not is_tensorboard(logger):
        logger.save()
        return
    writer = logger.experiment
    writer.add_text("test/tables", "<pre>" + text + "</pre>", global_step=step)
    writer.add_figure(
        "test/confusion", confusion_figure(table, paper_short(cfg), title=cfg.name), global_step=step, close=True
    )
    if data.test_runs:
        _decoded_figures(writer, cfg, data, test, step)
    for prefix, rows, columns in (
        ("validation_grid", point.rows, ("entry_penalty", "grammar_scale", *_GRID_RATES, "score", "chosen")),
        ("test_sweep", test.sweep_rows, ("entry_penalty", *_GRID_RATES)),
    ):
        if not rows:
            continue
        for i, r in enumerate(rows):
            for c in columns:
                value = float(bool(r.get(c))) if c == "chosen" else r.get(c)
                if isinstance(value, (int, float)):
                    writer.add_scalar(f"{prefix}/{c}", float(value), i)
        writer.add_text(f"{prefix}/points", _grid_table(rows, columns), global_step=0)
    from ...training.tb import log_session
    from ..train import job_hparams

    hparams, session = job_hparams(plain(cfg), RECOGNIZE_HPARAM_KEYS)
    pen = point.entry_penalty
    hparams["recognition.entry_penalty"] = pen if isinstance(pen, (int, float)) else str(pen)
    hparams["recognition.grammar_scale"] = float(point.grammar_scale)
    log_session(writer, hparams, rates["test/recognized"], step=step, group_name=session)
    writer.flush()


def save_checkpoint(
    path: str,
    cfg: RecognizeConfig,
    data: JobData,
    models: PlaceModels,
    test: TestResult,
    point: OperatingPoint,
    summary: Mapping,
) -> str:
    """The recogniser (plain tensors + config, ``weights_only=True``), written atomically; its
    config holds the chosen operating point."""
    chosen = dataclasses.replace(
        cfg,
        recognition=dataclasses.replace(
            cfg.recognition, entry_penalty=point.entry_penalty, grammar_scale=float(point.grammar_scale)
        ),
    )
    return save_recognition_checkpoint(
        path,
        models=models.models,
        pipelines={t: data.features[t].pipeline.state_dict() for t in data.tracks},
        grammars={t: test.networks[t].grammar for t in data.tracks},
        sensors=[dataclasses.asdict(s) for s in data.corpus.sensors],
        frame_period=data.corpus.frame_period,
        config=plain(chosen),
        summary=dict(summary),
    )


def docs_fragment(cfg: RecognizeConfig, section: str, text: str, image: str | None = None) -> dict[str, Any]:
    """A generated docs section: the command line (inside a Hydra job) and the printed text;
    ``image``: a file of the run folder shown below it (copied to ``img/<section>_<name>``)."""
    cmd = command_line()
    body = (f"`{cmd}`\n\n" if cmd else "") + "```\n" + text + "\n```"
    return {"kind": "section", "path": cfg.docs.path, "section": section, "body": body, "image": image}


def row_fragment(
    cfg: RecognizeConfig, section: str, header: Sequence[str], row_key: str, cells: Sequence[str], preamble: str
) -> dict[str, Any]:
    """One row of a generated docs table (each job of a multirun adds its own row, by key)."""
    return {
        "kind": "row",
        "path": cfg.docs.path,
        "section": section,
        "header": list(header),
        "row_key": row_key,
        "cells": list(cells),
        "preamble": preamble,
    }


def write_report(out_dir: str | os.PathLike, fragments: Sequence[Mapping[str, Any]]) -> Path | None:
    """``report.json`` of the run folder (nothing without fragments)."""
    if not fragments:
        return None
    p = Path(out_dir) / REPORT_FILE
    write_json(p, {"format": "hmm2torch.report/1", "fragments": list(fragments)})
    return p


def validation_text(rows: list[dict], n_runs: int) -> str:
    return format_validation(rows, title=f"validation grid ({n_runs} runs; % of seen)")
