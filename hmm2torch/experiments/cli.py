"""The console scripts (``[project.scripts]`` in pyproject.toml): thin ``@hydra.main`` functions
over each job's ``run(cfg)``, reading the one config root (``CONFIG_DIR``: the top-level ``conf/``, shipped in the wheel).

    hmm2-recognize experiment=indoor        # = scripts/recognize.py
    hmm2-train model.n_states=4             # = scripts/train.py
    hmm2-simulate corpus=rover out_dir=DIR  # = scripts/simulate.py
    hmm2-export checkpoint=...              # = scripts/export.py
    hmm2-detect artefact=...                # = scripts/detect.py
    hmm2-report RUN...                      # = scripts/report.py (docs tables from run folders)

Every command writes below ``paths.output_root`` (``outputs/`` under the current directory).
"""

from __future__ import annotations

import sys

import hydra
from omegaconf import DictConfig

from . import CONFIG_DIR

_CONF = CONFIG_DIR  # absolute: the source tree's conf/ or the wheel's hmm2torch/conf


@hydra.main(version_base="1.3", config_path=_CONF, config_name="recognize")
def _recognize(cfg: DictConfig) -> float:
    """The job's objective for Hydra sweepers: the test recognition rate of a run (the hybrid's
    for the hybrid job), the validation score of a selection job, the mean over seeds."""
    import numpy as np

    from .hybrid import HybridResult
    from .recognize import RunResult, SelectionResult, run

    res = run(cfg)
    if isinstance(res, (RunResult, HybridResult)):
        return float(res.table.rates()["recognized"])
    if isinstance(res, SelectionResult):
        return float(res.summary["validation_best"]["score"])
    return float(np.mean([r["recognized"] for r in res.rows]))


def recognize() -> None:
    """``hmm2-recognize``: a connected-recognition experiment (config root ``recognize``, typed by
    ``config.RecognizeConfig``; its ``callbacks`` / ``logger`` groups by the training schemas)."""
    from .train import register_configs

    register_configs()
    _recognize()


@hydra.main(version_base="1.3", config_path=_CONF, config_name="train")
def _train(cfg: DictConfig) -> float:
    from .train import train as train_job

    metrics = train_job(cfg)
    return metrics.get("final/train/loglik_per_frame", float("nan"))


def train() -> None:
    """``hmm2-train``: Baum-Welch / gradient training under Lightning (config root ``train``);
    a recognition-only override (``experiment=indoor``) is refused by name before Hydra runs."""
    from .train import foreign_override_message, register_configs

    refused = foreign_override_message(sys.argv[1:], CONFIG_DIR)
    if refused:
        sys.exit(refused)
    register_configs()
    _train()


@hydra.main(version_base="1.3", config_path=_CONF, config_name="simulate")
def _simulate(cfg: DictConfig) -> None:
    from .simulate import run

    run(cfg)


def simulate() -> None:
    """``hmm2-simulate``: write a simulated corpus (config root ``simulate``)."""
    _simulate()


@hydra.main(version_base="1.3", config_path=_CONF, config_name="export")
def _export(cfg: DictConfig) -> None:
    from .export import run

    run(cfg)


def export() -> None:
    """``hmm2-export``: a recogniser checkpoint -> TorchScript / ONNX / metadata (config root ``export``)."""
    _export()


@hydra.main(version_base="1.3", config_path=_CONF, config_name="detect")
def _detect(cfg: DictConfig) -> None:
    from .detect import run

    run(cfg)


def detect() -> None:
    """``hmm2-detect``: replay frames through an exported detector online (config root ``detect``)."""
    _detect()


def report() -> None:
    """``hmm2-report RUN...``: the generated docs sections of run folders (``report.json``)."""
    from .report import main

    sys.exit(main(sys.argv[1:]))
