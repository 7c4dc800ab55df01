"""Lightning modules: EM with manual optimisation (:class:`EMModule`, one epoch = one EM
iteration) and gradient training (:class:`GradientModule`), with the helpers that log their
metrics at step = EM iteration."""

from __future__ import annotations

import dataclasses
import logging
import math
from typing import Any, Optional, Sequence

import lightning as L
import torch
from torch import nn

from ...checkpoint import check_state_dict, checkpoint_source
from ..em import (
    EMConfig,
    FitResult,
    _initialise_with_restarts,
    accumulate,
    accumulate_many,
    compute_floor,
    m_step_many,
    new_stats,
)
from ..reduced import initialise_from_shards, shard_validation
from ..robust import NonFiniteError, log_safeguard_summary

log = logging.getLogger("hmm2torch.training")


def _model_dtype(model):
    return next(model.parameters()).dtype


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


def drop_padding(
    x: torch.Tensor, lengths: torch.Tensor, labels: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The sequences of a batch ``x (B, T, D)``, ``lengths (B,)``, ``labels (B,)`` that carry
    weight: a sequence of length 0 (or a batch of none, B = 0) pads a shard (every rank gets as
    many batches under DDP) and adds nothing to any statistic or objective."""
    keep = torch.as_tensor(lengths) > 0
    if bool(keep.all()):
        return x, lengths, labels
    x, lengths, labels = x[keep], lengths[keep], labels[keep]
    return x[:, : int(lengths.max()) if len(lengths) else 0], lengths, labels


def world_sum(module: L.LightningModule, values: torch.Tensor) -> torch.Tensor:
    """``values`` (float64, on the host) summed over the processes of the module's trainer
    (itself on one process)."""
    trainer = module._trainer
    if trainer is None or trainer.world_size <= 1:
        return values
    return trainer.strategy.reduce(values.to(module.device), reduce_op="sum").to("cpu", torch.float64)


def _sharded(dm) -> bool:
    """Whether a data module reads each rank's shard batch by batch (``iter_batches``), so that
    whole-set quantities are summed over the ranks' shards."""
    return dm is not None and callable(getattr(dm, "iter_batches", None))


def _tag(metric: str, scope: str | None, name: str | None) -> str:
    """``metric[/scope][/name]``: a logged tag."""
    return "/".join(p for p in (metric, scope, name) if p)


@torch.no_grad()
def data_log_likelihood(
    model, x: torch.Tensor, lengths: torch.Tensor, missing: str = "error"
) -> tuple[float, int, int]:
    """Total log-likelihood, frames and number of the sequences ``x (B, T, D)`` that ``model``
    can generate (finite log-likelihood); ``missing``: the missing-reading policy."""
    ll = model.log_likelihood(x.to(_model_dtype(model)), lengths, missing=missing).double().cpu()
    ok = torch.isfinite(ll)
    return float(ll[ok].sum()), int(torch.as_tensor(lengths).cpu()[ok].sum()), int(ok.sum())


# the EMConfig fields EM through Lightning runs: the trainer's max_epochs counts the iterations,
# the data module makes the batches, and the module grows no mixture
LIGHTNING_EM_OPTIONS = tuple(
    f.name
    for f in dataclasses.fields(EMConfig)
    if f.name not in ("n_iter", "batch_size", "mixture_schedule", "split_every")
)


class EMModule(L.LightningModule):
    """EM on one model per class; the models live in ``self.models`` (an ``nn.ModuleList``).
    ``em_style``: one epoch is one EM iteration (the progress bar counts iterations).

    ``config``: the EM options, an :class:`~hmm2torch.training.em.EMConfig` (default its
    defaults) of which the module runs the :data:`LIGHTNING_EM_OPTIONS`; or ``options``: those
    fields by name (the flat ``training`` config node), any other name a ``ValueError`` naming
    it. ``scope`` (e.g. a track name) goes into every logged tag after the
    metric name, so several modules can share one logger (``train/loglik/<scope>/<class>``).
    """

    def __init__(
        self,
        models: Sequence[nn.Module],
        names: Sequence[str] | None = None,
        config: EMConfig | None = None,
        scope: Optional[str] = None,
        **options: Any,
    ):
        super().__init__()
        self.em_style = True
        if scope is not None and (not isinstance(scope, str) or not scope.strip("/")):
            raise ValueError(f"scope: expected a non-empty tag prefix or None, got {scope!r}")
        self.scope = scope.strip("/") if scope is not None else None
        if config is not None and not isinstance(config, EMConfig):
            raise ValueError(f"config: expected an EMConfig or None, got {type(config).__name__}")
        unknown = sorted(set(options) - set(LIGHTNING_EM_OPTIONS))
        if unknown:
            raise ValueError(
                f"{unknown[0]}: not an option of EM training through Lightning "
                f"(options: {', '.join(sorted(LIGHTNING_EM_OPTIONS))})"
            )
        if config is not None and options:
            raise ValueError(f"config: give the EM options either as config or by name, not both ({sorted(options)})")
        if config is not None and config.mixture_schedule is not None:
            raise ValueError("config: mixture_schedule is not run by EM through Lightning (use training.em.fit)")
        self.config = config if config is not None else EMConfig(**options)
        self.models = nn.ModuleList(models)
        self.names = list(names) if names is not None else [f"class{c}" for c in range(len(models))]
        self.automatic_optimization = False
        # the job logs its own hparams with the final metrics (one HParams session per run)
        run = {name: getattr(self.config, name) for name in LIGHTNING_EM_OPTIONS}
        self.save_hyperparameters({**run, "scope": self.scope}, logger=False)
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
        if getattr(dm, "reduced_setup", False):  # sharded data: statistics of every rank's shard, summed
            self.floors, self.n_frames = initialise_from_shards(self.models, dm, self.config, self._sum, self.names)
            return
        for c, model in enumerate(self.models):
            x, ln = dm.class_data(c)
            if x.shape[0] == 0:
                raise ValueError(f"datamodule: no training sequence of class {c}")
            self.floors[c] = compute_floor(x, ln, self.config)
            self.n_frames[c] = int(ln.sum())
            gen = torch.Generator().manual_seed(self.config.seed + 7919 * c)
            _initialise_with_restarts(
                model, x.to(_model_dtype(model)), ln, self.config, self.floors[c], gen, name=self.names[c]
            )
            del x, ln  # one class in memory at a time

    def configure_optimizers(self):
        return None

    def _sum(self, t: torch.Tensor) -> torch.Tensor:
        """``t`` summed over the ranks (the identity on one process)."""
        if self.trainer.world_size == 1:
            return t
        strategy = self.trainer.strategy  # its root device: also after fit, when the models are back on the host
        return strategy.reduce(t.to(strategy.root_device), reduce_op="sum").cpu()

    def on_train_epoch_start(self) -> None:
        self._stats = [new_stats(m) for m in self.models]

    def training_step(self, batch, batch_idx):
        x, lengths, labels = drop_padding(*batch)
        if len(lengths) == 0:  # an empty batch, or shard padding only: it evens out the batch counts
            return None
        first = int(labels[0])
        if bool((labels == first).all()):  # a batch of one class (ClassBatchDataModule)
            model = self.models[first]
            accumulate(
                model,
                self._stats[first],
                x.to(_model_dtype(model)),
                lengths.cpu(),
                self.config.algorithm,
                missing=self.config.missing,
            )
            return None
        members, xs, lns = [], [], []
        for c, model in enumerate(self.models):
            sel = labels == c
            if bool(sel.any()):
                ln = lengths[sel]
                members.append(c)
                xs.append(x[sel][:, : int(ln.max())].to(_model_dtype(model)))
                lns.append(ln.cpu())
        # the classes of the batch together: densities, recursions and moments batched over models
        accumulate_many(
            [self.models[c] for c in members],
            [self._stats[c] for c in members],
            xs,
            lns,
            self.config.algorithm,
            missing=self.config.missing,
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
        for c in range(len(self.models)):
            ll = float(stats[c].log_lik)
            if not math.isfinite(ll):
                raise NonFiniteError(
                    f"{self.names[c]}: total log-likelihood is non-finite ({ll}) at EM iteration {it}; stopping"
                )
        # the M-step of every model at once (batched over models)
        reports = m_step_many(self.models, stats, self.config, self.floors, it, self.names)
        for c, rep in enumerate(reports):
            ll = float(stats[c].log_lik)
            nf = max(float(stats[c].n_frames), 1.0)
            prev = self.history[c][-1]["log_likelihood"] if self.history[c] else -math.inf
            rec = {"iteration": it, "log_likelihood": ll, "per_frame": ll / nf, **rep.as_dict()}
            self.history[c].append(rec)
            if not (abs(ll - prev) < self.config.tol):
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
            if n is None:  # the totals (Lightning's log costs milliseconds a call); equal on
                # every rank (reduced statistics), so every rank's callbacks monitor them
                self.log(m, v, logger=False)
        # ... and the loggers at step = EM iteration; then the step counter the checkpoint
        # callback (which runs after this hook) sees
        log_to_loggers(self, {_tag(m, self.scope, n): v for (m, n), v in metrics.items()}, it)
        advance_step_counter(self.trainer)
        if converged and it > 1:
            log.info("EM converged at iteration %d (tol %.3g)", it, self.config.tol)
            self.trainer.should_stop = True

    def _validation_metrics(self) -> dict[tuple[str, str | None], float]:
        """``val/loglik_per_frame`` per class and in total over the validation sequences the
        models can generate (the others, e.g. shorter than a left-right model, are left out)."""
        dm = self.trainer.datamodule
        if getattr(dm, "val", None) is None:
            return {}
        if _sharded(dm):
            return shard_validation(self.models, dm, self.names, self._sum, self.config.missing)
        out, tot, frames = {}, 0.0, 0
        for c, model in enumerate(self.models):
            x, ln = dm.class_data(c, "val")
            if x.shape[0] == 0:
                continue
            ll, nf, _ = data_log_likelihood(model, x, ln, self.config.missing)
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

    @torch.no_grad()
    def _shard_log_likelihoods(self) -> torch.Tensor:
        """(C, 4) float64 per class: the log-likelihood of the training sequences the model can
        generate, their frames, their number and the number of sequences, from every rank's
        shard batch by batch, summed over the ranks."""
        acc = torch.zeros(len(self.models), 4, dtype=torch.float64)
        for x, lengths, labels in self.trainer.datamodule.iter_batches("train"):
            for c, model in enumerate(self.models):
                sel = labels == c
                if bool(sel.any()):
                    ln = lengths[sel]
                    ll, nf, n_used = data_log_likelihood(model, x[sel][:, : int(ln.max())], ln, self.config.missing)
                    acc[c] += torch.tensor([ll, nf, n_used, int(sel.sum())], dtype=torch.float64)
        return self._sum(acc)

    def fit_results(self) -> list[FitResult]:
        """One :class:`~hmm2torch.training.em.FitResult` per class, as ``fit_many`` returns
        them: ``log_likelihoods[k]`` under the parameters after EM iteration k + 1 (an epoch
        records the log-likelihood before its M-step, so the last one is computed here: from
        each rank's shard, summed over the ranks, for sharded data (a collective under DDP:
        every process calls it, as :func:`fit_em` and the recognition job do), else from each
        class read whole)."""
        dm = self.trainer.datamodule
        final = self._shard_log_likelihoods() if _sharded(dm) else None
        out = []
        for c, (model, hist) in enumerate(zip(self.models, self.history)):
            if final is not None:
                last, nf, n_used, n_seqs = float(final[c, 0]), int(final[c, 1]), int(final[c, 2]), int(final[c, 3])
            else:
                x, ln = dm.class_data(c)
                (last, nf, n_used), n_seqs = data_log_likelihood(model, x, ln, self.config.missing), int(x.shape[0])
            lls = [h["log_likelihood"] for h in hist[1:]] + ([last] if hist else [])
            history = [{**h, "log_likelihood": ll, "per_frame": ll / max(nf, 1)} for h, ll in zip(hist, lls)]
            out.append(
                FitResult(
                    log_likelihoods=lls,
                    initial_log_likelihood=hist[0]["log_likelihood"] if hist else last,
                    n_frames=nf,
                    n_iter=len(hist),
                    algorithm=self.config.algorithm,
                    converged=len(hist) > 1 and abs(lls[-1] - lls[-2]) < self.config.tol,
                    normalization=self.config.normalization,
                    history=history,
                    n_sequences=n_seqs,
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

_EM_DEFAULTS = EMConfig()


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
        from ..gradient import OBJECTIVES, check_optimizer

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
        self.init_config = EMConfig(init=init, variance_floor=variance_floor, min_variance=min_variance, seed=seed)
        self.save_hyperparameters(ignore=["models", "names"], logger=False)
        self.history: list[dict] = []

    def setup(self, stage: str) -> None:
        if stage != "fit" or self.init_config.init == "none":
            return
        dm = self.trainer.datamodule
        for c, model in enumerate(self.models):
            x, ln = dm.class_data(c)
            floor = compute_floor(x, ln, self.init_config)
            gen = torch.Generator().manual_seed(self.init_config.seed + 7919 * c)
            _initialise_with_restarts(model, x.to(_model_dtype(model)), ln, self.init_config, floor, gen)

    def configure_optimizers(self):
        from ..gradient import make_optimizer

        return make_optimizer(self.optimizer_name, self.parameters(), lr=self.lr, weight_decay=self.weight_decay)

    def training_step(self, batch, batch_idx):
        """The objective of the global batch (this step's batches of every process) normalised
        by its frames (ML term) and sequences (MMI term); this process's share of it, times the
        number of processes, is what it differentiates: DDP averages the gradients over the
        processes, so they add up to the gradient of the global objective. Every parameter of
        every class model is in each process's loss (a zero term for a model without sequences
        here), so DDP never waits for a gradient that one process does not produce."""
        from ..gradient import objective_terms
        from ..robust import NonFiniteError

        x, lengths, labels = drop_padding(*batch)
        zero = sum(p.sum() for p in self.parameters() if p.requires_grad) * 0.0
        mmi = self.objective == "mmi"
        if len(lengths):
            terms = objective_terms(list(self.models), x, lengths, labels, need_all=mmi)
            ml = terms["ml"].double()
            post = terms["mmi"].double() if mmi else ml.new_zeros(())
            correct = float(terms["accuracy"]) * len(lengths) if mmi else 0.0
        else:
            ml = post = zero.double()
            correct = 0.0
        local = torch.tensor(
            [float(lengths.sum()), float(len(lengths)), float(ml.detach()), float(post.detach()), correct],
            dtype=torch.float64,
        )
        frames, n_seqs, ml_sum, mmi_sum, n_correct = world_sum(self, local).tolist()
        if n_seqs == 0:
            raise ValueError("datamodule: a training step without any sequence on any process")
        world = self.trainer.world_size if self._trainer is not None else 1
        loss = -self.ml_weight * ml / frames
        total = -self.ml_weight * ml_sum / frames
        if mmi:
            loss = loss - self.mmi_weight * post / n_seqs
            total -= self.mmi_weight * mmi_sum / n_seqs
            self.log("train/class_posterior", mmi_sum / n_seqs, prog_bar=True)
            self.log("train/accuracy", n_correct / n_seqs, prog_bar=True)
        if not math.isfinite(total):
            raise NonFiniteError(f"gradient training: objective became non-finite at step {int(self.global_step)}")
        self.log("train/loss", total, prog_bar=True)
        self.log("train/loglik_per_frame", ml_sum / frames, prog_bar=True)
        return loss * world + zero

    def on_train_epoch_end(self) -> None:
        m = self.trainer.callback_metrics
        self.history.append({k: float(v) for k, v in m.items()})

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        check_state_dict(checkpoint.get("state_dict", {}), self.state_dict(), checkpoint_source(self))

    def final_metrics(self) -> dict[str, float]:
        return {f"final/{k}": v for k, v in (self.history[-1] if self.history else {}).items()}
