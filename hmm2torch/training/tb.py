"""TensorBoard: loggers for the configs, learned duration pmfs as figures, hparams with the
final metrics (for the HParams tab of sweeps)."""
from __future__ import annotations

import logging

import lightning as L

log = logging.getLogger("hmm2torch.training")


def build_tensorboard_logger(save_dir: str, name: str = "tensorboard", version: str | int = ""):
    from lightning.pytorch.loggers import TensorBoardLogger
    return TensorBoardLogger(save_dir=save_dir, name=name, version=version,
                             default_hp_metric=False)


def build_csv_logger(save_dir: str, name: str = "csv"):
    from lightning.pytorch.loggers import CSVLogger
    return CSVLogger(save_dir=save_dir, name=name)


def build_no_logger():
    return None


def duration_figure(model, name: str = "model", max_len: int = 30):
    """One panel per state: its duration pmf d_j(n) for every way of entering it."""
    import matplotlib
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    N = model.n_states
    fig, axes = plt.subplots(1, N, figsize=(3 * N, 2.6), squeeze=False)
    t1, t2, start = model.trans1.double(), model.trans2.double(), model.start_probs.double()
    for j in range(N):
        ax = axes[0, j]
        ways = (["start"] if start[j] > 0 else []) + \
            [i for i in range(N) if i != j and bool((t2[:, i, j] > 0).any() or t1[i, j] > 0)]
        for w in ways:
            pmf = model.duration_pmf(j, max_len, prev_state=w).double().cpu().numpy()
            ax.plot(range(max_len + 1), pmf, marker=".", label=f"from {w}")
        ax.set_title(f"{name} state {j}")
        ax.set_xlabel("duration (frames)")
        if ways:
            ax.legend(fontsize=6)
    fig.tight_layout()
    return fig


def _tb_experiments(trainer):
    from lightning.pytorch.loggers import TensorBoardLogger
    out = []
    for lg in trainer.loggers:
        if isinstance(lg, TensorBoardLogger):
            out.append(lg.experiment)
    return out


def log_duration_figures(trainer, models, names, step: int) -> int:
    exps = _tb_experiments(trainer)
    if not exps or trainer.global_rank != 0:
        return 0
    import matplotlib.pyplot as plt
    n = 0
    for model, name in zip(models, names):
        try:
            fig = duration_figure(model, name)
        except Exception as exc:  # a figure must never break training
            log.warning("duration figure of %s failed: %s", name, exc)
            continue
        for e in exps:
            e.add_figure(f"durations/{name}", fig, global_step=step)
        plt.close(fig)
        n += 1
    return n


def log_hparams(trainer, hparams: dict, metrics: dict, step: int | None = None) -> None:
    """Hyperparameters with the run's final metrics (TensorBoard HParams tab; the metrics are
    also written as scalars at ``step``, e.g. the last EM iteration)."""
    if trainer.global_rank != 0:
        return
    clean = {}
    for k, v in hparams.items():
        clean[k] = v if isinstance(v, (int, float, str, bool)) else str(v)
    mets = {k: float(v) for k, v in metrics.items() if isinstance(v, (int, float))}
    for lg in trainer.loggers:
        lg.log_hyperparams(clean, metrics=mets, step=step) if _accepts_metrics(lg) else \
            lg.log_hyperparams(clean)


def _accepts_metrics(lg) -> bool:
    from lightning.pytorch.loggers import TensorBoardLogger
    return isinstance(lg, TensorBoardLogger)


class DurationFigures(L.Callback):
    """Adds the models' duration pmfs to TensorBoard (``durations/<class>``) at the start of
    every ``every_n_epochs``-th epoch (0: never) and at the end, at step = the EM iterations
    done so far (``trainer.global_step``)."""

    def __init__(self, every_n_epochs: int = 0):
        if not isinstance(every_n_epochs, int) or every_n_epochs < 0:
            raise ValueError(f"every_n_epochs: expected a non-negative integer, got "
                             f"{every_n_epochs!r}")
        self.every = every_n_epochs

    def on_train_epoch_start(self, trainer, pl_module):
        if self.every and trainer.current_epoch % self.every == 0:
            log_duration_figures(trainer, pl_module.models, pl_module.names, trainer.global_step)

    def on_train_end(self, trainer, pl_module):
        log_duration_figures(trainer, pl_module.models, pl_module.names, trainer.global_step)
