"""Lightning callbacks: the EM progress bar and the checkpoint / early-stopping callbacks of the
``callbacks`` config group."""

from __future__ import annotations

import sys

from lightning.pytorch.callbacks import EarlyStopping, ModelCheckpoint, TQDMProgressBar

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
