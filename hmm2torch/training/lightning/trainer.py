"""Trainers for hmm2torch modules: :func:`build_trainer`, and the fits through one
(:func:`fit_em`, :func:`fit_module`) with Lightning's console output kept quiet."""

from __future__ import annotations

import contextlib
import logging
import os
import warnings
from typing import Mapping, Sequence

import lightning as L
import torch
from lightning.pytorch.callbacks import ModelCheckpoint
from torch import nn

from ..em import EMConfig, FitResult
from .callbacks import EMProgressBar, build_checkpoint
from .data import ClassBatchDataModule, ShardSampler
from .modules import LIGHTNING_EM_OPTIONS, EMModule

log = logging.getLogger("hmm2torch.training")


class CheckedTrainer(L.Trainer):
    """A Lightning Trainer whose ``fit`` checks a given checkpoint file before Lightning reads it
    (a truncated or foreign file: a ``ValueError`` naming it, not a raw ``RuntimeError``)."""

    def fit(self, model, *args, ckpt_path=None, **kwargs):
        if ckpt_path is not None and str(ckpt_path) not in ("last", "best", "hpc", "registry"):
            from ...checkpoint import check_training_checkpoint

            check_training_checkpoint(ckpt_path, model)
        return super().fit(model, *args, ckpt_path=ckpt_path, **kwargs)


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
    equal_batches: bool = False,
    **kw,
) -> L.Trainer:
    """A Trainer for hmm2torch modules (its own shard sampler, no Lightning sanity check).

    A ``ModelCheckpoint`` among ``callbacks`` replaces the default one
    (``build_checkpoint(checkpoint_dir, every_n_epochs=every_n_epochs)``);
    ``progress_description`` names the progress bar. ``equal_batches`` (kept as
    ``trainer.equal_batches`` for the job, which applies :func:`equalise_batches` to its data
    module): every process gets as many batches, the shorter shards ending with empty batches
    (weight 0), which every module needs under DDP (Lightning synchronises the processes once
    per batch, a gradient step all-reduces): a process with fewer batches would wait for ever.
    ``strategy="ddp"`` on the CPU communicates through gloo. Inside :func:`trainer_defaults`
    the ``accelerator``, ``devices``, ``strategy`` and ``num_nodes`` left at their defaults
    come from there."""
    if not isinstance(max_epochs, int) or max_epochs < 1:
        raise ValueError(f"max_epochs: expected a positive integer, got {max_epochs!r}")
    if not isinstance(equal_batches, bool):
        raise ValueError(f"equal_batches: expected true or false, got {equal_batches!r}")
    given = {"accelerator": accelerator, "devices": devices, "strategy": strategy, "num_nodes": num_nodes}
    for key, value in _JOB_TRAINER.items():
        if given[key] == _PLACEMENT_DEFAULTS[key]:
            given[key] = value
    accelerator, devices, strategy, num_nodes = (given[k] for k in ("accelerator", "devices", "strategy", "num_nodes"))
    cbs = list(callbacks or [])
    if enable_checkpointing and not any(isinstance(cb, ModelCheckpoint) for cb in cbs):
        cbs.append(build_checkpoint(dirpath=checkpoint_dir, every_n_epochs=every_n_epochs))
    if enable_progress_bar:
        cbs.append(EMProgressBar(progress_description))
    if strategy == "ddp":
        from lightning.pytorch.strategies import DDPStrategy

        # no buffer broadcast before each forward: the models' buffers (masks, structure) are
        # constants that every process builds alike
        strategy = DDPStrategy(process_group_backend="gloo" if accelerator == "cpu" else None, broadcast_buffers=False)
    trainer = CheckedTrainer(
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
    trainer.equal_batches = equal_batches
    return trainer


class EqualBatchCounts:
    """A training loader that yields ``n_batches`` batches: its own, then empty ones (every
    tensor of its last batch cut to 0 rows: no sequence, weight 0)."""

    def __init__(self, loader, n_batches: int):
        self.loader, self.n_batches = loader, int(n_batches)

    def __len__(self) -> int:
        return self.n_batches

    def __iter__(self):
        last, done = None, 0
        for batch in self.loader:
            last, done = batch, done + 1
            yield batch
        if last is None and done < self.n_batches:
            raise ValueError("datamodule: a process has no training batch (fewer sequences than processes)")
        while done < self.n_batches:
            done += 1
            yield type(last)(t[:0] for t in last) if isinstance(last, (tuple, list)) else last[:0]


def equalise_batches(datamodule) -> None:
    """Under DDP give every process of a fit as many training batches: the datamodule's
    ``train_dataloader`` is wrapped so that a shorter shard ends with empty batches
    (:class:`EqualBatchCounts`, the count the most any process has, all-reduced when the loader
    is made). The modules skip empty batches, so EM statistics and gradient objectives stay
    those of the real sequences."""
    make = datamodule.train_dataloader

    def train_dataloader():
        loader = make()
        trainer = getattr(datamodule, "trainer", None)
        if trainer is None or trainer.world_size <= 1:
            return loader
        count = torch.tensor([float(len(loader))], dtype=torch.float64, device=trainer.strategy.root_device)
        most = int(trainer.strategy.reduce(count, reduce_op="max").item())
        return EqualBatchCounts(loader, most)

    datamodule.train_dataloader = train_dataloader


# where the Trainers of a job run (accelerator, devices, strategy, num_nodes), see trainer_defaults
_PLACEMENT_DEFAULTS = {"accelerator": "cpu", "devices": "auto", "strategy": "auto", "num_nodes": 1}
_JOB_TRAINER: dict = {}


@contextlib.contextmanager
def trainer_defaults(**placement):
    """Every :func:`build_trainer` inside the block (a job that fits many Trainers, e.g. one per
    track and stage) runs where ``placement`` says: ``accelerator``, ``devices``, ``strategy``,
    ``num_nodes`` (others: a ``ValueError`` naming them). A Trainer's own non-default value wins."""
    unknown = sorted(set(placement) - set(_PLACEMENT_DEFAULTS))
    if unknown:
        raise ValueError(f"{unknown[0]}: not a placement option of a Trainer ({', '.join(_PLACEMENT_DEFAULTS)})")
    saved = dict(_JOB_TRAINER)
    _JOB_TRAINER.update({k: v for k, v in placement.items() if v is not None})
    try:
        yield
    finally:
        _JOB_TRAINER.clear()
        _JOB_TRAINER.update(saved)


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


class _EqualShardClassBatches(ClassBatchDataModule):
    """:class:`ClassBatchDataModule` whose processes get as many batches each: the list of
    one-class batches padded with batches of one zero-length sequence (weight 0)."""

    def train_dataloader(self):
        trainer = getattr(self, "trainer", None)
        world = trainer.world_size if trainer is not None else 1
        if world <= 1:
            return super().train_dataloader()
        chunks = self._chunks()
        x, _, label = chunks[0]
        empty = (x[:1, :1] * 0, torch.zeros(1, dtype=torch.long), label[:1])
        chunks += [empty] * (-len(chunks) % world)
        sampler = ShardSampler(len(chunks), trainer.global_rank, world)
        return torch.utils.data.DataLoader(chunks, batch_size=None, sampler=sampler)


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
    em = dict(em or {})
    unknown = sorted(set(em) - set(LIGHTNING_EM_OPTIONS))
    if unknown:
        raise ValueError(
            f"em.{unknown[0]}: not an option of EM training through Lightning "
            f"(options: {', '.join(sorted(LIGHTNING_EM_OPTIONS))})"
        )
    dm = _EqualShardClassBatches(xs, lengths, val=val, batch_size=batch_size)
    module = EMModule(models, names=names, config=EMConfig(**em), scope=scope)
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
        from ...checkpoint import check_training_checkpoint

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
