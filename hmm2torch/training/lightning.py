"""Lightning integration.

* :class:`PaddedSequenceDataModule` - padded batches ``(x (B, T, D), lengths (B,), labels (B,))``
  of one or several classes; under DDP every process reads its own shard (no sequence is
  repeated, unlike Lightning's DistributedSampler, so EM statistics stay exact).
* :class:`ClassBatchDataModule` - one training set per class, each padded to its own longest
  sequence (classes may differ in length and feature dimension), served one class per batch.
* :class:`EMModule` - EM with manual optimisation: ``training_step`` accumulates sufficient
  statistics, ``on_train_epoch_end`` all-reduces them across processes and runs the M-step of
  every class model; one epoch = one EM iteration. Each M-step advances the trainer's step
  counter (``trainer.global_step`` = EM iterations done), so ``ModelCheckpoint`` saves after
  every iteration and the metrics reach the loggers at step = iteration. Checkpoints hold the
  parameters after the M-step of their epoch, so a resumed run continues exactly.
* :class:`GradientModule` - maximum-likelihood or MMI training of the unconstrained parameters
  with any torch optimizer (automatic optimisation).
* :func:`build_trainer` - a ``lightning.Trainer`` with a checkpoint callback and a progress bar
  that shows the EM iteration and log-likelihood; :func:`build_checkpoint` and
  :func:`build_early_stopping` - the callbacks of the ``callbacks`` config group.
* :func:`fit_em` - EM of several class models through a Trainer (the recognition job's place
  models), returning the :class:`~hmm2torch.training.em.FitResult` list ``fit_many`` returns.

Metric names (TensorBoard tags, step = EM iteration): ``train/loglik_per_frame``,
``train/loglik`` (totals), ``train/loglik_per_frame/<class>``, ``train/loglik/<class>``,
``val/loglik_per_frame[/<class>]``, ``train/safeguards/<safeguard>/<class>`` (see
:data:`EM_COUNTERS`); with ``EMModule(scope=...)`` every tag gets the scope after its metric
name (``train/loglik/<scope>/<class>``, totals ``train/loglik/<scope>``). Gradient training logs
``train/loss``, ``train/loglik_per_frame`` and, for MMI, ``train/class_posterior``,
``train/accuracy``.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import sys
import warnings
from typing import Mapping, Optional, Sequence

import lightning as L
import torch
from lightning.pytorch.callbacks import EarlyStopping, ModelCheckpoint, TQDMProgressBar
from torch import nn
from torch.utils.data import DataLoader, Sampler, TensorDataset

from ..checkpoint import check_state_dict, checkpoint_source
from .em import EMConfig, FitResult, _initialise_with_restarts, accumulate, compute_floor, m_step, new_stats
from .robust import NonFiniteError, log_safeguard_summary

log = logging.getLogger("hmm2torch.training")


# ------------------------------------------------------------------------------ data


class ShardSampler(Sampler[int]):
    """Indices ``rank::world_size`` of ``range(n)`` (optionally shuffled per epoch with a fixed
    seed). ``pad=True`` repeats a few indices so every shard has the same length (gradient
    training under DDP needs equal batch counts; EM does not)."""

    def __init__(
        self, n: int, rank: int = 0, world_size: int = 1, shuffle: bool = False, seed: int = 0, pad: bool = False
    ):
        self.n, self.rank, self.world, self.shuffle, self.seed, self.pad = n, rank, world_size, shuffle, seed, pad
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def _indices(self) -> list[int]:
        if self.shuffle:
            g = torch.Generator().manual_seed(self.seed + self.epoch)
            idx = torch.randperm(self.n, generator=g).tolist()
        else:
            idx = list(range(self.n))
        if self.pad and self.n % self.world:
            idx += idx[: self.world - self.n % self.world]
        return idx[self.rank :: self.world]

    def __iter__(self):
        return iter(self._indices())

    def __len__(self) -> int:
        return len(self._indices())


def collate_padded(items):
    x = torch.stack([it[0] for it in items])
    lengths = torch.stack([it[1] for it in items])
    labels = torch.stack([it[2] for it in items])
    T = int(lengths.max())
    return x[:, :T], lengths, labels


class PaddedSequenceDataModule(L.LightningDataModule):
    """Padded sequences ``x (B, T, D)`` with ``lengths (B,)`` and class ``labels (B,)``."""

    def __init__(
        self,
        x: torch.Tensor,
        lengths: torch.Tensor,
        labels: torch.Tensor | None = None,
        batch_size: int = 32,
        val: tuple | None = None,
        n_classes: int | None = None,
        shuffle: bool = False,
        seed: int = 0,
        pad_shards: bool = False,
    ):
        super().__init__()
        if not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size: expected a positive integer, got {batch_size!r}")
        lengths = torch.as_tensor(lengths).long()
        if x.dim() != 3 or lengths.shape != (x.shape[0],):
            raise ValueError(
                f"x: expected (B, T, D) with lengths (B,), got {tuple(x.shape)} and {tuple(lengths.shape)}"
            )
        labels = torch.zeros(len(lengths), dtype=torch.long) if labels is None else torch.as_tensor(labels).long()
        self.x, self.lengths, self.labels = x, lengths, labels
        self.val = val
        self.n_classes = int(n_classes if n_classes is not None else int(labels.max()) + 1)
        self.batch_size, self.shuffle, self.seed, self.pad_shards = batch_size, shuffle, seed, pad_shards

    @property
    def dim(self) -> int:
        return int(self.x.shape[-1])

    def train_tensors(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return self.x, self.lengths, self.labels

    def class_data(self, c: int, split: str = "train"):
        x, ln, lab = self.train_tensors() if split == "train" else self.val
        sel = lab == c
        xs, ls = x[sel], ln[sel]
        if xs.shape[0]:
            xs = xs[:, : int(ls.max())]
        return xs, ls

    def _loader(self, x, lengths, labels, shuffle: bool):
        trainer = getattr(self, "trainer", None)
        rank = trainer.global_rank if trainer is not None else 0
        world = trainer.world_size if trainer is not None else 1
        sampler = ShardSampler(len(lengths), rank, world, shuffle, self.seed, self.pad_shards)
        return DataLoader(
            TensorDataset(x, lengths, labels), batch_size=self.batch_size, sampler=sampler, collate_fn=collate_padded
        )

    def train_dataloader(self):
        return self._loader(self.x, self.lengths, self.labels, self.shuffle)

    def val_dataloader(self):
        if self.val is None:
            return []
        return self._loader(*self.val, shuffle=False)


class ClassBatchDataModule(L.LightningDataModule):
    """One training set per class: ``xs[c] (B_c, T_c, D_c)`` with ``lengths[c] (B_c,)``, each
    padded to its own longest sequence. Every batch holds sequences of one class only (at most
    ``batch_size`` of them, all of the class by default), so EM runs one E-step per class and
    batch without padding to another class's length; classes may differ in feature dimension.
    ``val``: per class ``(x, lengths)`` or None (the validation log-likelihood of EMModule).
    Under DDP every process reads its own share of the batches."""

    def __init__(
        self,
        xs: Sequence[torch.Tensor],
        lengths: Sequence[torch.Tensor],
        val: Sequence[tuple | None] | None = None,
        batch_size: int | None = None,
    ):
        super().__init__()
        if len(xs) == 0 or len(xs) != len(lengths):
            raise ValueError(
                f"xs: expected one (B, T, D) tensor per class and as many lengths, got {len(xs)} and {len(lengths)}"
            )
        if batch_size is not None and (not isinstance(batch_size, int) or batch_size < 1):
            raise ValueError(f"batch_size: expected a positive integer or None, got {batch_size!r}")
        if val is not None and len(val) != len(xs):
            raise ValueError(f"val: expected one (x, lengths) or None per class ({len(xs)}), got {len(val)}")
        self.xs, self.lengths = [], []
        for c, (x, ln) in enumerate(zip(xs, lengths)):
            ln = torch.as_tensor(ln).long()
            if x.dim() != 3 or ln.shape != (x.shape[0],):
                raise ValueError(
                    f"xs[{c}]: expected (B, T, D) with lengths (B,), got {tuple(x.shape)} and {tuple(ln.shape)}"
                )
            self.xs.append(x)
            self.lengths.append(ln)
        self.val = None if val is None else [None if v is None else (v[0], torch.as_tensor(v[1]).long()) for v in val]
        self.n_classes = len(self.xs)
        self.batch_size = batch_size

    @property
    def dim(self) -> int:
        return int(self.xs[0].shape[-1])

    def class_data(self, c: int, split: str = "train"):
        if split == "train":
            return self.xs[c], self.lengths[c]
        v = self.val[c] if self.val is not None else None
        if v is None:
            return self.xs[c][:0], self.lengths[c][:0]
        return v

    def _chunks(self) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        out = []
        for c, (x, ln) in enumerate(zip(self.xs, self.lengths)):
            bs = len(ln) if self.batch_size is None else self.batch_size
            for s0 in range(0, len(ln), max(bs, 1)):
                lb = ln[s0 : s0 + bs]
                out.append((x[s0 : s0 + bs, : int(lb.max())], lb, torch.full((len(lb),), c, dtype=torch.long)))
        return out

    def train_dataloader(self):
        chunks = self._chunks()
        trainer = getattr(self, "trainer", None)
        rank = trainer.global_rank if trainer is not None else 0
        world = trainer.world_size if trainer is not None else 1
        return DataLoader(chunks, batch_size=None, sampler=ShardSampler(len(chunks), rank, world))


# ------------------------------------------------------------------------------ EM


def _model_dtype(model):
    return next(model.parameters()).dtype


_EM_DEFAULTS = EMConfig()

# per-class safeguard counters logged as train/safeguards/<name>/<class> (keys of
# StepReport.as_dict())
EM_COUNTERS = {
    "floored_variances": "floored_variances",
    "non_updated_states": "non_updated_states",
    "non_updated_rows": "non_updated_transition_rows",
    "reseeded_components": "reseeded_components",
}


def advance_step_counter(trainer) -> None:
    """Count one optimisation step under manual optimisation (``trainer.global_step`` + 1).

    EM updates the parameters in ``on_train_epoch_end`` without a torch optimizer, so Lightning
    would never advance its step; ``ModelCheckpoint`` skips every save at an unchanged step."""
    progress = trainer.fit_loop.epoch_loop.manual_optimization.optim_step_progress
    progress.increment_ready()
    progress.increment_completed()


def log_to_loggers(module: L.LightningModule, metrics: dict[str, float], step: int) -> None:
    """Write ``metrics`` to every logger of the module's trainer at ``step`` (rank zero)."""
    if module.trainer.global_rank != 0:
        return
    for lg in module.loggers:
        lg.log_metrics(metrics, step=step)


def _tag(metric: str, scope: str | None, name: str | None) -> str:
    """``metric[/scope][/name]``: a logged tag."""
    return "/".join(p for p in (metric, scope, name) if p)


@torch.no_grad()
def data_log_likelihood(model, x: torch.Tensor, lengths: torch.Tensor) -> tuple[float, int, int]:
    """Total log-likelihood, frames and number of the sequences ``x (B, T, D)`` that ``model``
    can generate (finite log-likelihood)."""
    ll = model.log_likelihood(x.to(_model_dtype(model)), lengths).double().cpu()
    ok = torch.isfinite(ll)
    return float(ll[ok].sum()), int(torch.as_tensor(lengths).cpu()[ok].sum()), int(ok.sum())


class EMModule(L.LightningModule):
    """EM on one model per class; the models live in ``self.models`` (an ``nn.ModuleList``).
    ``em_style``: one epoch is one EM iteration (the progress bar counts iterations).

    The EM options and their defaults are those of :class:`~hmm2torch.training.em.EMConfig`;
    ``scope`` (e.g. a track name) goes into every logged tag after the metric name, so several
    modules can share one logger (``train/loglik/<scope>/<class>``).
    """

    def __init__(
        self,
        models: Sequence[nn.Module],
        names: Sequence[str] | None = None,
        algorithm: str = _EM_DEFAULTS.algorithm,
        normalization: str = _EM_DEFAULTS.normalization,
        tol: float = _EM_DEFAULTS.tol,
        init: str = _EM_DEFAULTS.init,
        n_init: int = _EM_DEFAULTS.n_init,
        init_iter: int = _EM_DEFAULTS.init_iter,
        variance_floor: float = _EM_DEFAULTS.variance_floor,
        min_variance: float = _EM_DEFAULTS.min_variance,
        min_occupancy: float = _EM_DEFAULTS.min_occupancy,
        min_component_occupancy: float = _EM_DEFAULTS.min_component_occupancy,
        dead_components: str = _EM_DEFAULTS.dead_components,
        seed: int = _EM_DEFAULTS.seed,
        scope: Optional[str] = None,
    ):
        super().__init__()
        self.em_style = True
        if scope is not None and (not isinstance(scope, str) or not scope.strip("/")):
            raise ValueError(f"scope: expected a non-empty tag prefix or None, got {scope!r}")
        self.scope = scope.strip("/") if scope is not None else None
        self.cfg = EMConfig(
            algorithm=algorithm,
            normalization=normalization,
            n_iter=1,
            tol=tol,
            init=init,
            n_init=n_init,
            init_iter=init_iter,
            variance_floor=variance_floor,
            min_variance=min_variance,
            min_occupancy=min_occupancy,
            min_component_occupancy=min_component_occupancy,
            dead_components=dead_components,
            seed=seed,
        )
        self.models = nn.ModuleList(models)
        self.names = list(names) if names is not None else [f"class{c}" for c in range(len(models))]
        self.automatic_optimization = False
        # the job logs its own hparams with the final metrics (one HParams session per run)
        self.save_hyperparameters(ignore=["models", "names"], logger=False)
        self.history: list[list[dict]] = [[] for _ in self.models]
        self.floors: list = [None] * len(self.models)
        self.n_frames = [0] * len(self.models)
        self.last_metrics: dict[str, float] = {}
        self._stats = None

    # -- setup: floors and initialisation from the whole training set (same on every rank)
    def setup(self, stage: str) -> None:
        if stage != "fit":
            return
        dm = self.trainer.datamodule
        if dm is None or not hasattr(dm, "class_data"):
            raise ValueError("datamodule: EMModule needs a PaddedSequenceDataModule")
        for c, model in enumerate(self.models):
            x, ln = dm.class_data(c)
            if x.shape[0] == 0:
                raise ValueError(f"datamodule: no training sequence of class {c}")
            self.floors[c] = compute_floor(x, ln, self.cfg)
            self.n_frames[c] = int(ln.sum())
            gen = torch.Generator().manual_seed(self.cfg.seed + 7919 * c)
            _initialise_with_restarts(model, x.to(_model_dtype(model)), ln, self.cfg, self.floors[c], gen)

    def configure_optimizers(self):
        return None

    def on_train_epoch_start(self) -> None:
        self._stats = [new_stats(m) for m in self.models]

    def training_step(self, batch, batch_idx):
        x, lengths, labels = batch
        first = int(labels[0]) if len(labels) else 0
        if bool((labels == first).all()):  # a batch of one class (ClassBatchDataModule)
            model = self.models[first]
            accumulate(model, self._stats[first], x.to(_model_dtype(model)), lengths.cpu(), self.cfg.algorithm)
            return None
        for c, model in enumerate(self.models):
            sel = labels == c
            if bool(sel.any()):
                ln = lengths[sel]
                accumulate(
                    model,
                    self._stats[c],
                    x[sel][:, : int(ln.max())].to(_model_dtype(model)),
                    ln.cpu(),
                    self.cfg.algorithm,
                )
        return None

    def on_train_epoch_end(self) -> None:
        stats = self._stats
        flat = torch.cat([s.flatten() for s in stats])
        if self.trainer.world_size > 1:
            flat = self.trainer.strategy.reduce(flat.to(self.device), reduce_op="sum").cpu()
        off = 0
        for s in stats:
            n = s.flatten().numel()
            s.load_flat(flat[off : off + n])
            off += n
        it = self.current_epoch + 1
        converged = True
        metrics = {}
        for c, model in enumerate(self.models):
            ll = float(stats[c].log_lik)
            if not math.isfinite(ll):
                raise NonFiniteError(
                    f"{self.names[c]}: total log-likelihood is non-finite ({ll}) at EM iteration {it}; stopping"
                )
            rep = m_step(model, stats[c], self.cfg, self.floors[c], it, self.names[c])
            nf = max(float(stats[c].n_frames), 1.0)
            prev = self.history[c][-1]["log_likelihood"] if self.history[c] else -math.inf
            rec = {"iteration": it, "log_likelihood": ll, "per_frame": ll / nf, **rep.as_dict()}
            self.history[c].append(rec)
            if not (abs(ll - prev) < self.cfg.tol):
                converged = False
            name = self.names[c]
            metrics[("train/loglik", name)] = ll
            metrics[("train/loglik_per_frame", name)] = ll / nf
            report = rep.as_dict()
            for tag, key in EM_COUNTERS.items():
                metrics[(f"train/safeguards/{tag}", name)] = float(report[key])
        total = sum(float(s.log_lik) for s in stats)
        frames = sum(float(s.n_frames) for s in stats)
        metrics[("train/loglik", None)] = total
        metrics[("train/loglik_per_frame", None)] = total / max(frames, 1.0)
        metrics.update(self._validation_metrics())
        self._stats = None
        # callback_metrics (ModelCheckpoint / EarlyStopping monitors, progress bar: the totals,
        # names without the scope) ...
        plain = {_tag(m, None, n): v for (m, n), v in metrics.items()}
        self.last_metrics = plain
        for (m, n), v in metrics.items():
            if n is None:  # the totals (Lightning's log costs milliseconds a call)
                self.log(m, v, logger=False, rank_zero_only=True)
        # ... and the loggers at step = EM iteration; then the step counter the checkpoint
        # callback (which runs after this hook) sees
        log_to_loggers(self, {_tag(m, self.scope, n): v for (m, n), v in metrics.items()}, it)
        advance_step_counter(self.trainer)
        if converged and it > 1:
            log.info("EM converged at iteration %d (tol %.3g)", it, self.cfg.tol)
            self.trainer.should_stop = True

    def _validation_metrics(self) -> dict[tuple[str, str | None], float]:
        """``val/loglik_per_frame`` per class and in total over the validation sequences the
        models can generate (the others, e.g. shorter than a left-right model, are left out)."""
        dm = self.trainer.datamodule
        if getattr(dm, "val", None) is None:
            return {}
        out, tot, frames = {}, 0.0, 0
        for c, model in enumerate(self.models):
            x, ln = dm.class_data(c, "val")
            if x.shape[0] == 0:
                continue
            ll, nf, _ = data_log_likelihood(model, x, ln)
            if nf == 0:
                continue
            tot += ll
            frames += nf
            out[("val/loglik_per_frame", self.names[c])] = ll / nf
        if frames:
            out[("val/loglik_per_frame", None)] = tot / frames
        return out

    def on_train_end(self) -> None:
        if self.trainer.global_rank == 0:
            for name, hist in zip(self.names, self.history):
                log_safeguard_summary(name, hist)

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["em_history"] = self.history

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        check_state_dict(checkpoint.get("state_dict", {}), self.state_dict(), checkpoint_source(self))
        self.history = checkpoint.get("em_history", self.history)

    def fit_results(self) -> list[FitResult]:
        """One :class:`~hmm2torch.training.em.FitResult` per class, as ``fit_many`` returns
        them: ``log_likelihoods[k]`` under the parameters after EM iteration k + 1 (an epoch
        records the log-likelihood before its M-step, so the last one is computed here)."""
        dm = self.trainer.datamodule
        out = []
        for c, (model, hist) in enumerate(zip(self.models, self.history)):
            x, ln = dm.class_data(c)
            last, nf, n_used = data_log_likelihood(model, x, ln)
            lls = [h["log_likelihood"] for h in hist[1:]] + ([last] if hist else [])
            history = [{**h, "log_likelihood": ll, "per_frame": ll / max(nf, 1)} for h, ll in zip(hist, lls)]
            out.append(
                FitResult(
                    log_likelihoods=lls,
                    initial_log_likelihood=hist[0]["log_likelihood"] if hist else last,
                    n_frames=nf,
                    n_iter=len(hist),
                    algorithm=self.cfg.algorithm,
                    converged=len(hist) > 1 and abs(lls[-1] - lls[-2]) < self.cfg.tol,
                    normalization=self.cfg.normalization,
                    history=history,
                    n_sequences=int(x.shape[0]),
                    n_sequences_used=n_used,
                )
            )
        return out

    def final_metrics(self) -> dict[str, float]:
        """``final/<metric>`` of the last EM iteration, and ``final/iterations``."""
        out = {f"final/{k}": v for k, v in self.last_metrics.items() if k.startswith(("train/", "val/"))}
        if self.history and self.history[0]:
            out["final/iterations"] = float(len(self.history[0]))
        return out


# ------------------------------------------------------------------------------ gradient


class GradientModule(L.LightningModule):
    """Gradient training (automatic optimisation) of the class models' unconstrained
    parameters: ``objective="ml"`` maximises each class model's likelihood of its own data,
    ``"mmi"`` the posterior of the right class (conditional maximum likelihood)."""

    def __init__(
        self,
        models: Sequence[nn.Module],
        names: Sequence[str] | None = None,
        objective: str = "ml",
        optimizer: str = "adam",
        lr: float = 0.05,
        weight_decay: float = 0.0,
        mmi_weight: float = 1.0,
        ml_weight: float | None = None,
        init: str = _EM_DEFAULTS.init,
        variance_floor: float = _EM_DEFAULTS.variance_floor,
        min_variance: float = _EM_DEFAULTS.min_variance,
        seed: int = _EM_DEFAULTS.seed,
    ):
        super().__init__()
        from .gradient import OBJECTIVES, check_optimizer

        if objective not in OBJECTIVES:
            raise ValueError(f"objective: expected one of {OBJECTIVES}, got {objective!r}")
        check_optimizer(optimizer)
        if not (lr > 0):
            raise ValueError(f"lr: must be > 0, got {lr!r}")
        self.models = nn.ModuleList(models)
        self.names = list(names) if names is not None else [f"class{c}" for c in range(len(models))]
        self.objective, self.optimizer_name, self.lr, self.weight_decay = objective, optimizer, lr, weight_decay
        self.mmi_weight = mmi_weight
        self.ml_weight = (1.0 if objective == "ml" else 0.1) if ml_weight is None else ml_weight
        self.init_cfg = EMConfig(init=init, variance_floor=variance_floor, min_variance=min_variance, seed=seed)
        self.save_hyperparameters(ignore=["models", "names"], logger=False)
        self.history: list[dict] = []

    def setup(self, stage: str) -> None:
        if stage != "fit" or self.init_cfg.init == "none":
            return
        dm = self.trainer.datamodule
        for c, model in enumerate(self.models):
            x, ln = dm.class_data(c)
            floor = compute_floor(x, ln, self.init_cfg)
            gen = torch.Generator().manual_seed(self.init_cfg.seed + 7919 * c)
            _initialise_with_restarts(model, x.to(_model_dtype(model)), ln, self.init_cfg, floor, gen)

    def configure_optimizers(self):
        from .gradient import make_optimizer

        return make_optimizer(self.optimizer_name, self.parameters(), lr=self.lr, weight_decay=self.weight_decay)

    def training_step(self, batch, batch_idx):
        from .gradient import objective_terms

        x, lengths, labels = batch
        terms = objective_terms(list(self.models), x, lengths, labels, need_all=self.objective == "mmi")
        frames = float(lengths.sum())
        loss = -self.ml_weight * terms["ml"] / frames
        if self.objective == "mmi":
            loss = loss - self.mmi_weight * terms["mmi"] / x.shape[0]
            self.log("train/class_posterior", terms["mmi"] / x.shape[0], prog_bar=True)
            self.log("train/accuracy", terms["accuracy"], prog_bar=True)
        self.log("train/loss", loss, prog_bar=True)
        self.log("train/loglik_per_frame", terms["ml"] / frames, prog_bar=True)
        return loss

    def on_train_epoch_end(self) -> None:
        m = self.trainer.callback_metrics
        self.history.append({k: float(v) for k, v in m.items()})

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        check_state_dict(checkpoint.get("state_dict", {}), self.state_dict(), checkpoint_source(self))

    def final_metrics(self) -> dict[str, float]:
        return {f"final/{k}": v for k, v in (self.history[-1] if self.history else {}).items()}


# ------------------------------------------------------------------------------ trainer

# progress-bar names of the logged metrics (TensorBoard keeps the full names)
PROGRESS_NAMES = {
    "train/loglik_per_frame": "ll",
    "val/loglik_per_frame": "val_ll",
    "train/loss": "loss",
    "train/class_posterior": "post",
    "train/accuracy": "acc",
}


class EMProgressBar(TQDMProgressBar):
    """TQDM bar for EM: one tick per EM iteration (``<description> EM 3/8``), its postfix the
    per-frame log-likelihoods; for gradient training Lightning's bar of batches per epoch."""

    def __init__(self, description: str = "", **kw):
        super().__init__(**kw)
        self.description = description

    def get_metrics(self, trainer, pl_module):
        items = super().get_metrics(trainer, pl_module)
        items.pop("v_num", None)
        out = {}
        for long, short in PROGRESS_NAMES.items():
            if long in trainer.callback_metrics:
                out[short] = f"{float(trainer.callback_metrics[long]):.4f}"
        return out

    def _em_bar(self, trainer, pl_module) -> None:
        # callbacks run before the module's epoch-end hook (the M-step): the bar shows the
        # iterations done when the next one starts, and at the end
        bar = self.train_progress_bar
        bar.total = trainer.max_epochs
        bar.n = int(trainer.global_step)
        bar.set_description(f"{self.description} EM".strip())
        bar.set_postfix(self.get_metrics(trainer, pl_module), refresh=False)
        bar.refresh()

    def on_train_start(self, trainer, pl_module):
        if not getattr(pl_module, "em_style", False):
            return super().on_train_start(trainer, pl_module)
        from lightning.pytorch.callbacks.progress.tqdm_progress import Tqdm

        self.train_progress_bar = Tqdm(
            desc=f"{self.description} EM".strip(),
            total=trainer.max_epochs,
            initial=int(trainer.global_step),
            position=2 * self.process_position,
            disable=self.is_disabled,
            leave=True,
            dynamic_ncols=True,
            file=sys.stdout,
            smoothing=0,
            bar_format=self.BAR_FORMAT,
        )

    def on_train_epoch_start(self, trainer, pl_module):
        if not getattr(pl_module, "em_style", False):
            super().on_train_epoch_start(trainer, pl_module)
            if self.description:
                self.train_progress_bar.set_description(f"{self.description} epoch {trainer.current_epoch}")
        elif not self.is_disabled:
            self._em_bar(trainer, pl_module)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        if not getattr(pl_module, "em_style", False):
            super().on_train_batch_end(trainer, pl_module, outputs, batch, batch_idx)

    def on_train_epoch_end(self, trainer, pl_module):
        if not getattr(pl_module, "em_style", False):
            super().on_train_epoch_end(trainer, pl_module)

    def on_train_end(self, trainer, pl_module):
        if not self.is_disabled and self._train_progress_bar is not None:
            if getattr(pl_module, "em_style", False):
                self._em_bar(trainer, pl_module)
            else:
                self.train_progress_bar.set_postfix(self.get_metrics(trainer, pl_module))
        super().on_train_end(trainer, pl_module)


def build_checkpoint(
    dirpath: str | None = None,
    save_top_k: int = -1,
    every_n_epochs: int = 1,
    save_last: bool = True,
    monitor: str = "train/loglik_per_frame",
    mode: str = "max",
    filename: str = "iter{step:03d}",
) -> ModelCheckpoint:
    """Checkpoints after every ``every_n_epochs``-th EM iteration (``iter001.ckpt``, ... by
    ``trainer.global_step`` = iterations done) plus ``last.ckpt``; ``save_top_k=-1`` keeps all,
    ``k > 0`` the k best by ``monitor`` (``mode``), 0 only ``last.ckpt``."""
    if not isinstance(save_top_k, int) or save_top_k < -1:
        raise ValueError(f"save_top_k: expected -1 (all), 0 or a positive integer, got {save_top_k!r}")
    if not isinstance(every_n_epochs, int) or every_n_epochs < 1:
        raise ValueError(f"every_n_epochs: expected a positive integer, got {every_n_epochs!r}")
    return ModelCheckpoint(
        dirpath=dirpath,
        filename=filename,
        monitor=monitor,
        mode=mode,
        save_last=save_last,
        save_top_k=save_top_k,
        every_n_epochs=every_n_epochs,
        save_on_train_epoch_end=True,
        auto_insert_metric_name=False,
    )


def build_early_stopping(
    min_delta: float = 1e-4, patience: int = 1, monitor: str = "train/loglik_per_frame", mode: str = "max"
) -> EarlyStopping:
    """Stop once ``monitor`` (by default the per-frame training log-likelihood) has gained less
    than ``min_delta`` over ``patience`` consecutive EM iterations."""
    if not (isinstance(min_delta, (int, float)) and min_delta >= 0):
        raise ValueError(f"min_delta: expected a non-negative number, got {min_delta!r}")
    if not isinstance(patience, int) or patience < 1:
        raise ValueError(f"patience: expected a positive integer, got {patience!r}")
    return EarlyStopping(
        monitor=monitor,
        min_delta=float(min_delta),
        patience=patience,
        mode=mode,
        check_on_train_epoch_end=True,
        strict=True,
    )


def build_trainer(
    max_epochs: int = 20,
    accelerator: str = "cpu",
    devices="auto",
    strategy: str = "auto",
    num_nodes: int = 1,
    default_root_dir: str | None = None,
    enable_progress_bar: bool = True,
    log_every_n_steps: int = 1,
    deterministic: bool = False,
    checkpoint_dir: str | None = None,
    every_n_epochs: int = 1,
    logger=None,
    callbacks: list | None = None,
    enable_checkpointing: bool = True,
    progress_description: str = "",
    **kw,
) -> L.Trainer:
    """A Trainer for hmm2torch modules (its own shard sampler, no Lightning sanity check).

    A ``ModelCheckpoint`` among ``callbacks`` replaces the default one
    (``build_checkpoint(checkpoint_dir, every_n_epochs=every_n_epochs)``);
    ``progress_description`` names the progress bar."""
    if not isinstance(max_epochs, int) or max_epochs < 1:
        raise ValueError(f"max_epochs: expected a positive integer, got {max_epochs!r}")
    cbs = list(callbacks or [])
    if enable_checkpointing and not any(isinstance(cb, ModelCheckpoint) for cb in cbs):
        cbs.append(build_checkpoint(dirpath=checkpoint_dir, every_n_epochs=every_n_epochs))
    if enable_progress_bar:
        cbs.append(EMProgressBar(progress_description))
    if strategy == "ddp" and accelerator == "cpu":
        from lightning.pytorch.strategies import DDPStrategy

        strategy = DDPStrategy(process_group_backend="gloo")
    return L.Trainer(
        max_epochs=max_epochs,
        accelerator=accelerator,
        devices=devices,
        strategy=strategy,
        num_nodes=num_nodes,
        default_root_dir=default_root_dir,
        enable_progress_bar=enable_progress_bar,
        log_every_n_steps=log_every_n_steps,
        deterministic=deterministic,
        logger=logger if logger is not None else False,
        callbacks=cbs,
        use_distributed_sampler=False,
        num_sanity_val_steps=0,
        enable_checkpointing=enable_checkpointing,
        enable_model_summary=False,
        **kw,
    )


# ------------------------------------------------------------------------------ jobs


def use_one_log_handler() -> None:
    """Let Lightning's records reach the console once: the ``lightning`` package adds its own
    console handler at import although its records also propagate to the root logger's
    handler (Hydra's job logging); drop its handlers when the root logger has one."""
    if logging.getLogger().handlers:
        for name in ("lightning", "lightning.pytorch", "lightning.fabric"):
            lg = logging.getLogger(name)
            for h in list(lg.handlers):
                lg.removeHandler(h)
            lg.propagate = True


# Lightning's advice that does not apply to EM (no optimizer, in-memory tensors, no workers; a
# resumed job writes its checkpoints into its own new folder)
_EM_ADVICE = (
    ".*does not have many workers.*",
    ".*configure_optimizers. returned .None.*",
    ".*isinstance.treespec, LeafSpec.*",
    ".*The dirpath has changed from.*",
)


@contextlib.contextmanager
def quiet_lightning():
    """Lightning's per-Trainer INFO lines (accelerators found, why ``fit`` stopped) and its
    advice that does not apply to EM off for the block: jobs that fit several small Trainers."""
    lg = logging.getLogger("lightning.pytorch")
    level = lg.level
    lg.setLevel(logging.WARNING)
    try:
        with warnings.catch_warnings():
            for pattern in _EM_ADVICE:
                warnings.filterwarnings("ignore", message=pattern)
            yield
    finally:
        lg.setLevel(level)


def fit_em(
    models: Sequence[nn.Module],
    xs: Sequence[torch.Tensor],
    lengths: Sequence[torch.Tensor],
    names: Sequence[str] | None = None,
    *,
    max_epochs: int,
    em: Mapping | None = None,
    val: Sequence[tuple | None] | None = None,
    scope: str | None = None,
    callbacks: Sequence[L.Callback] = (),
    logger=None,
    ckpt_path: str | None = None,
    progress_bar: bool = True,
    default_root_dir: str | None = None,
    quiet: bool = True,
    batch_size: int | None = None,
) -> tuple[EMModule, list[FitResult]]:
    """Train ``models`` (one per class, each on its own ``xs[c] (B_c, T_c, D_c)``) by EM
    through a Lightning Trainer: one epoch per EM iteration (at most ``max_epochs``), the
    ``callbacks`` (a ``ModelCheckpoint`` saves after every iteration; none: no checkpoints)
    and ``logger`` (step = EM iteration, tags scoped by ``scope``), resumed from ``ckpt_path``
    when given (checked against the models first: a ``ValueError`` naming the file). ``em``:
    :class:`EMModule` options (those of ``EMConfig``; a key it does not take is a
    ``ValueError`` naming it). Returns the module and one ``FitResult`` per model."""
    import inspect

    em = dict(em or {})
    known = set(inspect.signature(EMModule).parameters) - {"models", "names", "scope"}
    unknown = sorted(set(em) - known)
    if unknown:
        raise ValueError(
            f"em.{unknown[0]}: not an option of EM training through Lightning (options: {', '.join(sorted(known))})"
        )
    dm = ClassBatchDataModule(xs, lengths, val=val, batch_size=batch_size)
    module = EMModule(models, names=names, scope=scope, **em)
    fit_module(
        module,
        max_epochs=max_epochs,
        datamodule=dm,
        scope=scope,
        callbacks=callbacks,
        logger=logger,
        ckpt_path=ckpt_path,
        progress_bar=progress_bar,
        default_root_dir=default_root_dir,
        quiet=quiet,
    )
    return module, module.fit_results()


def fit_module(
    module: L.LightningModule,
    *,
    max_epochs: int,
    datamodule=None,
    scope: str | None = None,
    callbacks: Sequence[L.Callback] = (),
    logger=None,
    ckpt_path: str | None = None,
    progress_bar: bool = True,
    default_root_dir: str | None = None,
    quiet: bool = True,
    what: str = "EM",
) -> L.Trainer:
    """Fit an EM-style module (parameters updated in its epoch-end hook, one epoch per
    iteration) through a Trainer: ``callbacks`` (a ``ModelCheckpoint`` saves after every
    iteration), ``logger``, resume from ``ckpt_path`` (checked against the module first). A
    Ctrl-C says how far ``what`` got and where its checkpoints are, then propagates."""
    cbs = list(callbacks)
    if ckpt_path:
        from ..checkpoint import check_training_checkpoint

        check_training_checkpoint(ckpt_path, module)
    with quiet_lightning() if quiet else contextlib.nullcontext():
        trainer = build_trainer(
            max_epochs=max_epochs,
            enable_progress_bar=progress_bar,
            default_root_dir=default_root_dir,
            logger=logger,
            callbacks=cbs,
            enable_checkpointing=any(isinstance(cb, ModelCheckpoint) for cb in cbs),
            progress_description=" ".join(p for p in (scope, "" if what == "EM" else what) if p),
        )
        try:
            trainer.fit(module, datamodule=datamodule, ckpt_path=ckpt_path)
        except (KeyboardInterrupt, SystemExit):  # Lightning turns Ctrl-C into SystemExit(1)
            saved = [cb.dirpath for cb in cbs if isinstance(cb, ModelCheckpoint)]
            log.warning(
                "%s%s interrupted after %d iteration(s)%s",
                f"{scope}: " if scope else "",
                what,
                int(trainer.global_step),
                f"; checkpoints in {', '.join(map(str, saved))}" if saved else "",
            )
            raise
        for cb in cbs:  # a resumed fit with no iteration left still leaves its last.ckpt
            if (
                isinstance(cb, ModelCheckpoint)
                and cb.save_last
                and cb.dirpath
                and not os.path.exists(os.path.join(cb.dirpath, "last.ckpt"))
            ):
                trainer.save_checkpoint(os.path.join(cb.dirpath, "last.ckpt"))
    return trainer
