"""Discriminative fine-tuning of place models under Lightning (lattice-free MMI / boosted MMI,
:mod:`~hmm2torch.recognition.discriminative`).

One epoch is one pass over the training runs in mini-batches of runs (one optimizer step per
mini-batch); after every epoch the objective is measured on the validation runs, the best
epoch (the EM-trained models count as epoch 0) is kept, and the fit stops after ``patience``
epochs without improvement. The members are restored to the best epoch at the end.

The fit's Trainer runs where the job places its Trainers (``build_trainer``: under
``trainer=ddp`` / ``slurm`` on every process of the job). On P processes every process holds
the same runs and the same mini-batches of run indices (one seeded order); each takes its share
of each mini-batch (``batch[rank::P]``, maybe none), so every process runs as many steps. The
loss is the process's share of the objective of the whole mini-batch divided by the
mini-batch's frames (known from the run lengths on every process), times P: DDP averages the
gradients over the processes, which makes them the gradient of the mini-batch's objective per
frame, as on one process. Every member parameter is in every process's loss (a zero term), so
DDP never waits for a gradient. The variance floors, the logged training terms and the
validation objective come from sums over the processes' shards (all-reduced), so every process
logs, keeps the best epoch and stops early alike.
"""

from __future__ import annotations

import copy
import logging
import time
import warnings
from dataclasses import asdict, dataclass, fields
from typing import Any, Mapping, NamedTuple, Sequence

import lightning as L
import torch
from torch import Tensor

from ..model import HMM2
from ..training.gradient import make_optimizer
from ..training.reduced import ProcessShare, reduced_mean_var, trainer_share
from .discriminative import OBJECTIVES, DiscriminativeRun, NetworkObjective, ObjectiveTerms, frame_reference
from .grammar import Grammar

__all__ = [
    "DiscriminativeConfig",
    "DiscriminativeModule",
    "DiscriminativeResult",
    "PARAM_SETS",
    "discriminative_fit",
    "make_runs",
]

log = logging.getLogger("hmm2torch.recognition")
PARAM_SETS = ("all", "transitions", "emissions")


@dataclass
class DiscriminativeConfig:
    """Options of the discriminative fine-tuning (the ``recognition.discriminative`` node).

    objective: ``mmi`` or ``bmmi`` (boosted: ``boost`` > 0 raises the denominator's frames whose
    label differs from the reference); ml_weight: weight of the numerator log-likelihood added to
    the MMI term; params: which member parameters train (``all``, ``transitions``: the start /
    transition / exit logits, ``emissions``); lr, optimizer, weight_decay: the optimizer;
    epochs: at most this many passes over the training runs; batch_runs: runs per optimizer
    step; patience: stop after this many epochs without a better validation objective (0: never);
    variance_floor: diagonal variances are kept above this share of the global variance of the
    training frames (as EM's floor; 0: off); seed: order of the mini-batches.
    """

    enabled: bool = False
    objective: str = "mmi"
    boost: float = 0.0
    ml_weight: float = 0.0
    params: str = "all"
    lr: float = 0.01
    optimizer: str = "adam"
    weight_decay: float = 0.0
    epochs: int = 5
    batch_runs: int = 8
    patience: int = 2
    variance_floor: float = 0.01
    seed: int = 0

    @staticmethod
    def from_mapping(node: Mapping[str, Any] | None) -> "DiscriminativeConfig":
        node = dict(node or {})
        known = {f.name for f in fields(DiscriminativeConfig)}
        unknown = sorted(set(node) - known)
        if unknown:
            raise ValueError(f"discriminative: unknown key(s) {unknown} (known {sorted(known)})")
        cfg = DiscriminativeConfig(**node)
        cfg.check()
        return cfg

    def check(self) -> None:
        if self.objective not in OBJECTIVES:
            raise ValueError(f"discriminative.objective: unknown {self.objective!r} (use one of {OBJECTIVES})")
        if self.params not in PARAM_SETS:
            raise ValueError(f"discriminative.params: unknown {self.params!r} (use one of {PARAM_SETS})")
        if not self.boost >= 0:
            raise ValueError(f"discriminative.boost: must be >= 0, got {self.boost}")
        if self.objective == "mmi" and self.boost != 0:
            raise ValueError("discriminative.boost: plain mmi has no boost (use objective=bmmi)")
        for name in ("epochs", "batch_runs"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"discriminative.{name}: expected a positive integer, got {v!r}")
        if not isinstance(self.patience, int) or self.patience < 0:
            raise ValueError(f"discriminative.patience: expected an integer >= 0, got {self.patience!r}")
        if not self.lr > 0:
            raise ValueError(f"discriminative.lr: must be > 0, got {self.lr}")
        if not self.ml_weight >= 0:
            raise ValueError(f"discriminative.ml_weight: must be >= 0, got {self.ml_weight}")


class DiscriminativeResult(NamedTuple):
    """Per epoch (index 0: the starting models): training terms per frame (mmi, numerator,
    denominator; NaN at epoch 0), validation objective per frame; the chosen epoch; seconds per
    epoch (training pass only); the processes the fit ran on."""

    train_mmi: list[float]
    train_numerator: list[float]
    train_denominator: list[float]
    val_objective: list[float]
    best_epoch: int
    seconds_per_epoch: float
    processes: int = 1


def make_runs(items: Sequence[tuple[Tensor, Sequence[str], Sequence]], names: Sequence[str]) -> list[DiscriminativeRun]:
    """``[(x (T, D), label sequence, reference segments), ...]`` -> runs (frame references
    as model numbers in ``names``)."""
    return [
        DiscriminativeRun(x, tuple(str(lab) for lab in labels), frame_reference(segs, int(x.shape[0]), names))
        for x, labels, segs in items
    ]


def _trainable(models: Mapping[str, HMM2], which: str) -> list[torch.nn.Parameter]:
    out = []
    for m in models.values():
        for name, p in m.named_parameters():
            is_emission = name.startswith("emission.")
            if which == "all" or (which == "emissions") == is_emission:
                out.append(p)
    if not out:
        raise ValueError(f"discriminative.params: {which!r} selects no parameter")
    return out


class DiscriminativeModule(L.LightningModule):
    """MMI / bMMI fine-tuning of ``models`` on whole runs under Lightning (manual
    optimisation). Logs ``train/mmi/{objective,mmi,numerator,denominator}[/<scope>]`` (per frame)
    and ``val/mmi/objective[/<scope>]`` at step ``step_offset`` + epoch; the monitor of a
    checkpoint / early-stopping callback is ``val/mmi/objective``."""

    def __init__(
        self,
        models: Mapping[str, HMM2],
        grammar: Grammar,
        train_runs: Sequence[DiscriminativeRun],
        val_runs: Sequence[DiscriminativeRun],
        config: DiscriminativeConfig,
        scope: str | None = None,
        step_offset: int = 0,
    ) -> None:
        super().__init__()
        config.check()
        if not train_runs:
            raise ValueError("train_runs: no training runs")
        self.automatic_optimization = False
        self.names = list(models)
        self.members = torch.nn.ModuleList([models[n] for n in self.names])
        self.cfg, self.scope, self.step_offset = config, scope, int(step_offset)
        self.train_runs, self.val_runs = list(train_runs), list(val_runs)
        self.objective = NetworkObjective(models, grammar, self.train_runs + self.val_runs)
        self.boost = float(config.boost) if config.objective == "bmmi" else 0.0
        self.params_trained = _trainable(models, config.params)
        self._floors: dict[int, Tensor] | None = None  # at setup (or the first step), from every process's frames
        self.history: dict[str, list[float]] = {
            "train_mmi": [float("nan")],
            "train_numerator": [float("nan")],
            "train_denominator": [float("nan")],
            "val_objective": [],
        }
        self.best_epoch, self._best_state, self._best_value = 0, None, float("-inf")
        self._epoch_sums = torch.zeros(5, dtype=torch.float64)
        self.train_seconds: list[float] = []

    # ---------------------------------------------------------------- helpers
    def models_by_name(self) -> dict[str, HMM2]:
        return dict(zip(self.names, self.members))

    def share(self) -> ProcessShare:
        """The processes of the fit (one process outside a Trainer)."""
        return trainer_share(self._trainer)

    def _variance_floors(self) -> dict[int, Tensor]:
        share = self.share()
        if share.world_size == 1:
            frames = torch.cat([r.x for r in self.train_runs]).double()
            var = frames.var(0, unbiased=False)
        else:
            dim = int(self.train_runs[0].x.shape[-1])
            _, var = reduced_mean_var([r.x for r in share.take(self.train_runs)], dim, share.reduce_sum)
        floor = (self.cfg.variance_floor * var).clamp_min(1e-6)
        out = {}
        for k, m in enumerate(self.members):
            lv = getattr(m.emission, "log_var", None)
            if isinstance(lv, torch.nn.Parameter) and lv.dim() == 3 and lv.shape[-1] == floor.shape[0]:
                out[k] = torch.log(floor).to(lv)
        return out

    def _objective(self, terms: ObjectiveTerms) -> Tensor:
        """Summed objective of a batch of runs (to maximise)."""
        return terms.mmi.sum() + self.cfg.ml_weight * terms.numerator.sum()

    def evaluate(self, runs: Sequence[DiscriminativeRun]) -> float:
        """The objective per frame on ``runs`` (no gradient); inside a fit on several processes
        (every one calling it with the same runs) each evaluates its shard and the sums are
        reduced."""
        if not runs:
            return float("nan")
        share = self.share()
        mine = share.take(runs)
        tot, frames = 0.0, 0.0
        with torch.no_grad():
            for start in range(0, len(mine), self.cfg.batch_runs):
                t = self.objective.terms(self.models_by_name(), mine[start : start + self.cfg.batch_runs], self.boost)
                tot += float(self._objective(t))
                frames += float(t.n_frames.sum())
        if share.world_size > 1:
            tot, frames = share.reduce_sum(torch.tensor([tot, frames], dtype=torch.float64)).tolist()
        return tot / max(frames, 1.0)

    def _keep_if_best(self, value: float, epoch: int) -> None:
        if value > self._best_value or self._best_state is None:
            self._best_value, self.best_epoch = value, epoch
            self._best_state = copy.deepcopy(self.members.state_dict())

    def restore_best(self) -> None:
        """Load the best epoch's member parameters (by the validation objective)."""
        if self._best_state is not None:
            self.members.load_state_dict(self._best_state)

    # ---------------------------------------------------------------- Lightning
    def configure_optimizers(self):
        return make_optimizer(
            self.cfg.optimizer, self.params_trained, lr=self.cfg.lr, weight_decay=self.cfg.weight_decay
        )

    def train_dataloader(self):
        g = torch.Generator().manual_seed(self.cfg.seed + self.current_epoch)
        order = torch.randperm(len(self.train_runs), generator=g).tolist()
        batches = [order[i : i + self.cfg.batch_runs] for i in range(0, len(order), self.cfg.batch_runs)]
        return torch.utils.data.DataLoader(batches, batch_size=None, shuffle=False, collate_fn=lambda b: b)

    def val_dataloader(self):
        return torch.utils.data.DataLoader([0], batch_size=None)  # one step: the whole validation set

    def setup(self, stage: str) -> None:
        if stage == "fit":
            self._floors = self._variance_floors() if self.cfg.variance_floor > 0 else {}

    def on_fit_start(self) -> None:
        if self.trainer.world_size > 1:
            from torch.nn.parallel import DistributedDataParallel

            if not isinstance(self.trainer.strategy.model, DistributedDataParallel):
                raise ValueError(
                    f"trainer.strategy: the discriminative step on {self.trainer.world_size} processes needs "
                    f"DDP (strategy=ddp), which averages the gradients; got {type(self.trainer.strategy).__name__}"
                )
        if not self.history["val_objective"]:  # epoch 0: the starting (EM-trained) models
            v = self.evaluate(self.val_runs if self.val_runs else self.train_runs)
            self.history["val_objective"].append(v)
            self._keep_if_best(v, 0)
            self._log({"val/mmi/objective": v}, 0)

    def on_train_epoch_start(self) -> None:
        self._epoch_sums.zero_()
        self._t0 = time.perf_counter()

    def _zero_term(self) -> Tensor:
        """0, depending on every trainable member parameter (so each receives a gradient)."""
        terms = [
            torch.where(torch.isfinite(p), p, torch.zeros_like(p)).sum() for p in self.parameters() if p.requires_grad
        ]
        return torch.stack(terms).sum() * 0.0

    def training_step(self, batch, batch_idx):
        opt = self.optimizers()
        share = self.share()
        frames = float(sum(int(self.train_runs[i].x.shape[0]) for i in batch))  # of the whole mini-batch
        runs = [self.train_runs[i] for i in share.take(list(batch))]
        opt.zero_grad()
        if runs:
            terms = self.objective.terms(self.models_by_name(), runs, self.boost)
            objective = self._objective(terms)
            sums = [objective, terms.mmi.sum(), terms.numerator.sum(), terms.denominator.sum(), terms.n_frames.sum()]
        else:  # this process's share of a short mini-batch is empty
            objective = self._zero_term()
            sums = [objective] * 4 + [objective.new_zeros(())]
        loss = -objective / frames
        if share.world_size > 1:  # DDP averages the processes' gradients: their sum is the mini-batch's
            loss = loss * share.world_size + self._zero_term()
        self.manual_backward(loss)
        opt.step()
        self._project()
        with torch.no_grad():
            self._epoch_sums += torch.stack([t.detach().double().cpu() for t in sums])
        return None

    @torch.no_grad()
    def _project(self) -> None:
        if self._floors is None:  # stepped outside a Trainer: the floors of this process's runs
            self._floors = self._variance_floors() if self.cfg.variance_floor > 0 else {}
        for k, floor in self._floors.items():
            lv = self.members[k].emission.log_var
            lv.copy_(torch.maximum(lv, floor))

    def _close_train_epoch(self) -> None:
        """Record the finished pass's training terms (once per epoch; validation runs first)."""
        if len(self.history["train_mmi"]) > self.current_epoch + 1:
            return
        self.train_seconds.append(time.perf_counter() - self._t0)
        sums = self._epoch_sums
        share = self.share()
        if share.world_size > 1:
            sums = share.reduce_sum(sums)
        obj, mmi, num, den, frames = sums.tolist()
        f = max(frames, 1.0)
        self.history["train_mmi"].append(mmi / f)
        self.history["train_numerator"].append(num / f)
        self.history["train_denominator"].append(den / f)
        self._log(
            {
                "train/mmi/objective": obj / f,
                "train/mmi/mmi": mmi / f,
                "train/mmi/numerator": num / f,
                "train/mmi/denominator": den / f,
            },
            self.current_epoch + 1,
        )

    def on_train_epoch_end(self) -> None:
        self._close_train_epoch()

    def validation_step(self, batch, batch_idx):
        self._close_train_epoch()
        v = self.evaluate(self.val_runs if self.val_runs else self.train_runs)
        epoch = self.current_epoch + 1
        self.history["val_objective"].append(v)
        self._keep_if_best(v, epoch)
        self._log({"val/mmi/objective": v}, epoch)
        self.log("val/mmi/objective", v, logger=False, prog_bar=False, batch_size=1)
        log.info(
            "%sMMI epoch %d: train mmi %.5f / frame, validation objective %.5f / frame (best epoch %d)",
            f"{self.scope}: " if self.scope else "",
            epoch,
            self.history["train_mmi"][-1] if len(self.history["train_mmi"]) > epoch else float("nan"),
            v,
            self.best_epoch,
        )
        return None

    def _log(self, metrics: dict[str, float], epoch: int) -> None:
        if self._trainer is None or self.trainer.global_rank != 0:
            return
        tagged = {"/".join(p for p in (k, self.scope) if p): float(v) for k, v in metrics.items()}
        for lg in self.loggers:
            lg.log_metrics(tagged, step=self.step_offset + epoch)

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["discriminative"] = {
            "history": copy.deepcopy(self.history),
            "best_epoch": self.best_epoch,
            "best_value": self._best_value,
            "best_state": self._best_state,
            "config": asdict(self.cfg),
        }

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        st = checkpoint.get("discriminative") or {}
        if st:
            self.history = st["history"]
            self.best_epoch, self._best_value, self._best_state = st["best_epoch"], st["best_value"], st["best_state"]


def discriminative_fit(
    models: Mapping[str, HMM2],
    grammar: Grammar,
    train_runs: Sequence[DiscriminativeRun],
    val_runs: Sequence[DiscriminativeRun],
    config: DiscriminativeConfig,
    *,
    scope: str | None = None,
    step_offset: int = 0,
    checkpoint_dir: str | None = None,
    logger=None,
    ckpt_path: str | None = None,
) -> DiscriminativeResult:
    """Fine-tune ``models`` in place (the best epoch by the validation objective; the
    training runs stand in when there are no validation runs). ``checkpoint_dir``: a
    checkpoint after every epoch there (``epoch000.ckpt``, ..., ``last.ckpt``; Lightning counts epochs from 0); ``ckpt_path``
    resumes one."""
    from lightning.pytorch.callbacks import EarlyStopping, ModelCheckpoint

    from ..training.lightning import build_trainer, quiet_lightning

    module = DiscriminativeModule(models, grammar, train_runs, val_runs, config, scope=scope, step_offset=step_offset)
    callbacks: list = []
    if checkpoint_dir:
        callbacks.append(
            ModelCheckpoint(
                dirpath=checkpoint_dir,
                filename="epoch{epoch:03d}",
                save_top_k=-1,
                save_last=True,
                auto_insert_metric_name=False,
            )
        )
    if config.patience > 0:
        callbacks.append(EarlyStopping(monitor="val/mmi/objective", mode="max", patience=config.patience))
    with quiet_lightning(), warnings.catch_warnings():
        # the logged validation objective is reduced over the processes already
        warnings.filterwarnings("ignore", message=".*sync_dist=True.*")
        trainer = build_trainer(
            max_epochs=config.epochs,
            logger=logger,
            callbacks=callbacks,
            enable_checkpointing=bool(checkpoint_dir),
            enable_progress_bar=False,
            log_every_n_steps=1,
        )
        trainer.fit(module, ckpt_path=ckpt_path)
    module.restore_best()
    h = module.history
    secs = module.train_seconds
    return DiscriminativeResult(
        h["train_mmi"],
        h["train_numerator"],
        h["train_denominator"],
        h["val_objective"],
        module.best_epoch,
        sum(secs) / max(len(secs), 1),
        int(trainer.world_size),
    )


def fine_tune_place_models(
    models: Mapping[str, HMM2],
    grammar: Grammar,
    train: Sequence[tuple[Tensor, Sequence]],
    validation: Sequence[tuple[Tensor, Sequence]],
    node: Mapping[str, Any] | None,
    *,
    out_dir: str | None = None,
    scope: str | None = None,
    logger=None,
) -> DiscriminativeResult | None:
    """The recognition job's discriminative stage: when ``node`` (``recognition.discriminative``)
    is enabled, fine-tune one track's EM-trained place models in place on whole runs
    ``[(x (T, D), reference segments), ...]`` against the free ``grammar``; checkpoints under
    ``<out_dir>/checkpoints/<scope>/mmi``, the history in ``<out_dir>/discriminative_<scope>.json``.
    Returns None (models untouched) when the node is missing or ``enabled`` is false."""
    import json
    import os

    from .embedded import label_sequence

    cfg = DiscriminativeConfig.from_mapping(node)
    if not cfg.enabled:
        return None
    names = list(models)

    def runs_of(items):
        return make_runs([(x, label_sequence(segs), segs) for x, segs in items], names)

    t0 = time.perf_counter()
    ckdir = os.path.join(out_dir, "checkpoints", scope or "models", "mmi") if out_dir else None
    res = discriminative_fit(
        models, grammar, runs_of(train), runs_of(validation), cfg, scope=scope, checkpoint_dir=ckdir, logger=logger
    )
    total = time.perf_counter() - t0
    log.info(
        "%sdiscriminative %s: best epoch %d of %d, validation objective %.5f -> %.5f / frame, %.1f s per epoch",
        f"{scope}: " if scope else "",
        cfg.objective,
        res.best_epoch,
        len(res.val_objective) - 1,
        res.val_objective[0],
        res.val_objective[res.best_epoch],
        res.seconds_per_epoch,
    )
    if out_dir:
        with open(os.path.join(out_dir, f"discriminative_{scope or 'models'}.json"), "w") as f:
            json.dump({"config": asdict(cfg), **res._asdict(), "total_s": total}, f, indent=1)
    return res
