"""The jobs: Hydra entry points over the library (recognition experiments, training, simulation,
export, online detection, the demo). ``CONFIG_DIR`` is the config root shipped inside the package
(``hmm2torch/conf``); :mod:`hmm2torch.experiments.cli` holds the console scripts."""

from __future__ import annotations

from pathlib import Path

CONFIG_DIR = str(Path(__file__).resolve().parent.parent / "conf")

__all__ = ["CONFIG_DIR"]
