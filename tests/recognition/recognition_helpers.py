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


def random_member(n: int, mean: float, seed: int, skip: bool = False, spread: float = 0.5):
    """An ``n``-state left-right HMM2 (``end="exit"``, one Gaussian per state, float64) with
    means around ``mean`` and transitions, exits and first steps perturbed by ``spread`` random
    noise, so that an oracle comparison is not trivial."""
    import torch

    from hmm2torch.training.build import build_emission, build_model

    em = build_emission(n, 1, seed=seed)
    m = build_model(em, n, end="exit", skip=skip)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        em.means.copy_(mean + spread * torch.randn(em.means.shape, generator=g, dtype=torch.float64))
        for logits in (m.trans2_logits, m.exit2_logits, m.trans1_logits):
            logits.add_(torch.randn(logits.shape, generator=g, dtype=torch.float64) * spread)
    return m
