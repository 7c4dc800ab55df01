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


def log_tensorboard(
    logger, cfg: RecognizeConfig, data: JobData, test: TestResult, text: str, summary: Mapping, point: OperatingPoint
) -> None:
    """The run's results beside the training curves (step = the last EM iteration; the embedded
    passes log ``train/embedded/loglik/<track>`` themselves, continuing the count): ``test/<rate>``
    and ``test/n_<count>``, the tables (text), the confusion matrix and the decoded-vs-true figure
    of the first test run; one HParams session per validation grid point, test sweep penalty and
    the chosen point (``hparams/...``)."""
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
        from ...corpora.plots import log_run_plot

        run_id = data.test_runs[0].run_id
        first = data.features[data.tracks[0]]
        prepared = first.prepared[run_id]
        # the tracks decoded on the same frames (features of one pipeline)
        decoded = {t: test.hyps[t][0] for t in data.tracks if data.features[t] is first}
        try:
            log_run_plot(
                writer,
                f"test/decoded/{run_id}",
                prepared,
                None,
                step=step,
                decoded=decoded,
                background=tuple(cfg.recognition.background),
            )
        except (ValueError, KeyError) as exc:  # a run without plottable panels: the figure only
            log.warning("decoded-vs-true figure of %s: %s", run_id, exc)
    job = {"hmm/" + k: v for k, v in summary["hmm"].items()}
    job.update({"em/" + k: v for k, v in summary["em"].items()})
    job["name"] = cfg.name
    sessions = []
    for r in point.rows:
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
    for r in test.sweep_rows:
        sessions.append(
            (
                f"test_sweep/penalty_{r['entry_penalty']:g}",
                {
                    **job,
                    "split": "test_sweep",
                    "entry_penalty": float(r["entry_penalty"]),
                    "grammar_scale": float(point.grammar_scale),
                },
                {f"test/{k}": r[k] for k in ("recognized", "substituted", "deleted", "inserted")},
            )
        )
    pen = point.entry_penalty
    sessions.append(
        (
            "test",
            {
                **job,
                "split": "test",
                "entry_penalty": pen if isinstance(pen, (int, float)) else str(pen),
                "grammar_scale": float(point.grammar_scale),
            },
            rates,
        )
    )
    from ...training.tb import log_hparam_sessions

    log_hparam_sessions(writer, sessions)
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
