"""The jobs: Hydra entry points over the library (recognition experiments, training, simulation,
export, online detection, the demo). ``CONFIG_DIR`` is the one config root: the top-level ``conf/``
of the source tree (an editable install reads it there), which the wheel ships as the package
``hmm2torch.conf``; :mod:`hmm2torch.experiments.cli` holds the console scripts."""

from __future__ import annotations

from pathlib import Path

_PACKAGE = Path(__file__).resolve().parent.parent


def _config_dir() -> str:
    """``hmm2torch/conf`` inside an installed wheel, else the source tree's top-level ``conf/``."""
    shipped = _PACKAGE / "conf"
    return str(shipped if (shipped / "recognize.yaml").is_file() else _PACKAGE.parent / "conf")


CONFIG_DIR = _config_dir()

__all__ = ["CONFIG_DIR"]
