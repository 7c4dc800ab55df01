"""TensorBoard: loggers for the configs, learned duration pmfs as figures, and the run's one
HParams session (:func:`log_session`: its hparams and its primary metric ``hp_metric`` beside the
scalars of the run; :func:`log_hparams` for a Trainer's loggers). No experiment summary is
written: TensorBoard builds the column summary from every session of the log folder, marks a key
whose value differs between sessions as varying and shows it first, so the sessions of a sweep
compare out of the box and two jobs' logs in one folder keep each other's columns.
:func:`log_hparam_sessions` (one session per point of a grid, each a run of its own) stays for
callers that want runs per point."""

from __future__ import annotations

import logging

import lightning as L

log = logging.getLogger("hmm2torch.training")


def build_tensorboard_logger(save_dir: str, name: str = "tensorboard", version: str | int = ""):
    from lightning.pytorch.loggers import TensorBoardLogger

    return TensorBoardLogger(save_dir=save_dir, name=name, version=version, default_hp_metric=False)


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
        ways = (["start"] if start[j] > 0 else []) + [
            i for i in range(N) if i != j and bool((t2[:, i, j] > 0).any() or t1[i, j] > 0)
        ]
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


def log_duration_figures(trainer, models, names, step: int, scope: str | None = None) -> int:
    """``durations/[<scope>/]<name>`` figures of ``models`` in every TensorBoard logger."""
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
        tag = "/".join(p for p in ("durations", scope, name) if p)
        for e in exps:
            e.add_figure(tag, fig, global_step=step)
        plt.close(fig)
        n += 1
    return n


PRIMARY_METRIC = "hp_metric"  # the session's primary metric: its scalar tag sorts before the run's other tags


def session_hparams(hparams: dict) -> dict:
    """``hparams`` as values a session holds (bool, int, float, str; anything else as its text;
    None as ``"null"``)."""
    out = {}
    for k, v in hparams.items():
        out[str(k)] = v if isinstance(v, (bool, int, float, str)) else ("null" if v is None else str(v))
    return out


def log_session(writer, hparams: dict, primary: float, step: int = 0, group_name: str = "", metrics=None) -> None:
    """The run's HParams session in ``writer`` (a ``SummaryWriter``): its ``hparams``, the primary
    metric written as the scalar ``hp_metric`` at ``step`` (the session's first metric column:
    TensorBoard lists a session's metrics by tag, and the run's tags sort after it), ``metrics``
    ({tag: value}) as further scalars at ``step`` when the run does not hold them already, and the
    session's end. ``group_name`` names the session in the HParams table (e.g. its overrides)."""
    import math

    writer.add_scalar(PRIMARY_METRIC, float(primary) if math.isfinite(float(primary)) else float("nan"), step)
    writer.file_writer.add_summary(_session_summary("start", session_hparams(hparams), group_name))  # open now
    for k, v in (metrics or {}).items():
        writer.add_scalar(k, float(v), step)
    writer.file_writer.add_summary(_session_summary("end"))
    writer.flush()


def _session_summary(kind: str, hparams: dict | None = None, group_name: str = ""):
    """The hparams plugin's ``session_start_info`` (``kind="start"``: ``hparams``, ``group_name``)
    or ``session_end_info`` (success) as a ``Summary`` proto (built from the plugin's protos,
    which need no TensorFlow)."""
    import time

    from tensorboard.compat.proto.summary_pb2 import Summary, SummaryMetadata
    from tensorboard.plugins.hparams import api_pb2, plugin_data_pb2

    if kind == "start":
        info = plugin_data_pb2.SessionStartInfo(group_name=group_name, start_time_secs=time.time())
        for k, v in (hparams or {}).items():
            if isinstance(v, bool):
                info.hparams[k].bool_value = v
            elif isinstance(v, (int, float)):
                info.hparams[k].number_value = float(v)
            else:
                info.hparams[k].string_value = str(v)
        data = plugin_data_pb2.HParamsPluginData(session_start_info=info, version=0)
    else:
        end = plugin_data_pb2.SessionEndInfo(status=api_pb2.STATUS_SUCCESS, end_time_secs=time.time())
        data = plugin_data_pb2.HParamsPluginData(session_end_info=end, version=0)
    meta = SummaryMetadata(
        plugin_data=SummaryMetadata.PluginData(plugin_name="hparams", content=data.SerializeToString())
    )
    return Summary(value=[Summary.Value(tag=f"_hparams_/session_{kind}_info", metadata=meta)])


def log_hparams(
    trainer, hparams: dict, metrics: dict, step: int | None = None, primary: str | None = None, group_name: str = ""
) -> None:
    """The run's hparams in every logger of ``trainer``: one HParams session (:func:`log_session`)
    in each TensorBoard logger, with ``metrics[primary]`` as ``hp_metric`` (the run's other
    scalars hold the rest); other loggers get the hparams and the final ``metrics``."""
    if trainer.global_rank != 0:
        return
    from lightning.pytorch.loggers import TensorBoardLogger

    clean = session_hparams(hparams)
    mets = {k: float(v) for k, v in metrics.items() if isinstance(v, (int, float))}
    value = mets.get(primary, float("nan")) if primary else next(iter(mets.values()), float("nan"))
    for lg in trainer.loggers:
        if isinstance(lg, TensorBoardLogger):
            lg.log_hyperparams(clean)  # hparams.yaml only (no metrics: Lightning writes no session)
            log_session(lg.experiment, clean, value, step=int(step or 0), group_name=group_name)
        else:
            lg.log_hyperparams(clean)
            lg.log_metrics(mets, step=step)


class DurationFigures(L.Callback):
    """Adds the models' duration pmfs to TensorBoard (``durations/[<scope>/]<class>``, the
    module's ``scope``) at the start of every ``every_n_epochs``-th epoch (0: never) and at the
    end, at step = the EM iterations done so far (``trainer.global_step``)."""

    def __init__(self, every_n_epochs: int = 0):
        if not isinstance(every_n_epochs, int) or every_n_epochs < 0:
            raise ValueError(f"every_n_epochs: expected a non-negative integer, got {every_n_epochs!r}")
        self.every = every_n_epochs

    def on_train_epoch_start(self, trainer, pl_module):
        if self.every and trainer.current_epoch % self.every == 0:
            log_duration_figures(
                trainer, pl_module.models, pl_module.names, trainer.global_step, getattr(pl_module, "scope", None)
            )

    def on_train_end(self, trainer, pl_module):
        log_duration_figures(
            trainer, pl_module.models, pl_module.names, trainer.global_step, getattr(pl_module, "scope", None)
        )


def _hparam_value(v):
    return v if isinstance(v, (int, float, str, bool)) and v is not None else str(v)


def log_hparam_sessions(writer, sessions, prefix: str = "hparams") -> list[str]:
    """HParams sessions beside the run of ``writer`` (a ``SummaryWriter``): one run
    ``<log_dir>/<prefix>/<name>`` per ``(name, hparams, metrics)`` of ``sessions``, holding its
    hparams and its metrics (scalars at step 0), and one experiment summary in ``writer``'s own
    run listing every hparam (a string one with its values) and every metric, so the HParams tab
    shows all sessions as rows with the same columns. Returns the session run folders."""
    import os

    from torch.utils.tensorboard import SummaryWriter
    from torch.utils.tensorboard.summary import hparams

    sessions = [
        (str(n), {k: _hparam_value(v) for k, v in hp.items()}, {k: float(v) for k, v in mets.items()})
        for n, hp, mets in sessions
    ]
    if not sessions:
        return []
    example: dict = {}
    discrete: dict[str, set] = {}
    for _, hp, _ in sessions:
        for k, v in hp.items():
            example.setdefault(k, v)
            if isinstance(v, str):
                discrete.setdefault(k, set()).add(v)
    metric_names = {k: 0.0 for _, _, mets in sessions for k in mets}
    # a key with values of several types is shown as text
    for k in example:
        types = {type(hp[k]) for _, hp, _ in sessions if k in hp}
        if len(types) > 1:
            example[k] = str(example[k])
            discrete[k] = {str(hp[k]) for _, hp, _ in sessions if k in hp}
    exp, _, _ = hparams(example, metric_names, hparam_domain_discrete={k: sorted(v) for k, v in discrete.items()})
    writer.file_writer.add_summary(exp)
    writer.flush()
    dirs = []
    for name, hp, mets in sessions:
        hp = {k: (str(v) if isinstance(example[k], str) else v) for k, v in hp.items()}
        _, ssi, sei = hparams(hp, mets)
        d = os.path.join(writer.log_dir, prefix, name)
        with SummaryWriter(d) as w:
            w.file_writer.add_summary(ssi)
            for k, v in mets.items():
                w.add_scalar(k, v, 0)
            w.file_writer.add_summary(sei)
        dirs.append(d)
    return dirs
