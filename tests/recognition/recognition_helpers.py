"""Shared helpers for the recognition job tests."""

from __future__ import annotations

import os
from collections.abc import Sequence

from hydra import compose, initialize_config_dir
from omegaconf import DictConfig, OmegaConf, open_dict

from hmm2torch.experiments import CONFIG_DIR


def recognize_cfg(output_dir: str | os.PathLike, overrides: Sequence[str]) -> DictConfig:
    """conf/recognize.yaml composed with ``overrides``, writing into ``output_dir``
    (resolved: no Hydra runtime is needed to run it)."""
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        cfg = compose("recognize", overrides=list(overrides))
    with open_dict(cfg):
        cfg.output_dir = str(output_dir)
    OmegaConf.resolve(cfg)
    return cfg
