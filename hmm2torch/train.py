"""``train(cfg)``: the whole training job behind ``scripts/train.py`` (Hydra config in ``conf/``).

Builds the data module, one HMM2 per class, the training module (EM or gradient), the
logger and the Trainer from the config nodes (each a ``_target_`` into ``hmm2torch.*``), fits,
writes TensorBoard logs, checkpoints and ``models.pt`` under ``paths.output_dir`` and returns the
final metrics.
"""
from __future__ import annotations

import logging
import os
from typing import Any

import torch

log = logging.getLogger("hmm2torch.train")

HPARAM_KEYS = ("model.n_states", "model.topology", "model.end", "emission.n_components",
               "emission.covariance_type", "training.algorithm", "training.normalization",
               "training.variance_floor", "training.objective", "trainer.max_epochs",
               "data.n_train", "seed")


def _select(cfg, key: str):
    from omegaconf import OmegaConf
    return OmegaConf.select(cfg, key, default=None)


def train(cfg) -> dict[str, Any]:
    """Run one training job described by ``cfg``; returns the final metrics."""
    import lightning as L
    from hydra.utils import instantiate

    from .training.build import build_class_models
    from .training.tb import DurationFigures, log_hparams

    L.seed_everything(int(cfg.get("seed", 0)), workers=True, verbose=False)
    out_dir = str(cfg.paths.output_dir)
    os.makedirs(out_dir, exist_ok=True)
    dm = instantiate(cfg.data)
    model_fn = instantiate(cfg.model)
    emission_fn = instantiate(cfg.emission)
    models = build_class_models(model_fn, emission_fn, dm.n_classes, dm.dim,
                                n_states=int(cfg.model.n_states))
    names = list(getattr(dm, "class_names", None) or [f"class{c}" for c in range(dm.n_classes)])
    module = instantiate(cfg.training)(models=models, names=names)
    logger = instantiate(cfg.logger) if cfg.get("logger") is not None else None
    trainer = instantiate(cfg.trainer, logger=logger, callbacks=[DurationFigures()])
    ckpt_path = cfg.get("ckpt_path")
    if ckpt_path and ckpt_path not in ("last", "best", "hpc", "registry"):
        from .checkpoint import check_training_checkpoint
        check_training_checkpoint(ckpt_path, module)    # a ValueError naming the file, before fitting
    trainer.fit(module, datamodule=dm, ckpt_path=ckpt_path)
    metrics: dict[str, Any] = {k: float(v) for k, v in trainer.callback_metrics.items()
                               if torch.is_tensor(v) and v.numel() == 1}
    metrics.update(module.final_metrics())
    hparams = {k: _select(cfg, k) for k in HPARAM_KEYS if _select(cfg, k) is not None}
    log_hparams(trainer, hparams, {k: v for k, v in metrics.items() if k.startswith("final/")})
    if trainer.global_rank == 0 and cfg.get("save_models", True):
        from omegaconf import OmegaConf
        torch.save({"names": names,
                    "state_dicts": [m.state_dict() for m in module.models],
                    "history": getattr(module, "history", None),
                    "config": OmegaConf.to_container(cfg, resolve=True)},
                   os.path.join(out_dir, "models.pt"))
    if logger is not None:
        logger.finalize("success")
    log.info("final metrics: %s", {k: round(v, 4) for k, v in metrics.items()
                                   if isinstance(v, float)})
    return metrics
