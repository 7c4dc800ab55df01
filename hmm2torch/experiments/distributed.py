"""Multi-process jobs and Hydra launchers: which launcher can run a job whose Trainer has several
processes, and the ``cluster`` config group that sets both the Slurm launcher and the Trainer.

Lightning starts the other processes of a ``trainer=ddp`` job on one machine by re-running the
command line; under a Hydra sweep that command line is the sweep, so each relaunched process
would run the whole sweep again. Under Slurm (``hydra/launcher=slurm``, submitit) every process is
a Slurm task that runs one job of the sweep, and Lightning reads its rank from the ``SLURM_*``
environment (``trainer=slurm``, whose ``devices`` and ``num_nodes`` come from the ``cluster``
group, as do the launcher's ``tasks_per_node`` and ``nodes``). :func:`launcher_refusal` says
which combination cannot run, :class:`LauncherCheck` refuses it before a sweep launches a job.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from typing import Any, Mapping, Optional

from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

__all__ = [
    "ClusterConf",
    "LauncherCheck",
    "check_launcher",
    "launcher_refusal",
    "process_rank",
    "processes_per_job",
    "trainer_placement",
]

_SLURM_LAUNCHER = "SlurmLauncher"


@dataclass
class ClusterConf:
    """The ``cluster`` group (conf/cluster/): where the processes of one job run under Slurm;
    ``hydra/launcher=slurm`` and ``trainer=slurm`` both read it."""

    nodes: int = 1  # Slurm nodes per job (the Trainer's num_nodes)
    tasks_per_node: int = 1  # Slurm tasks per node, one Trainer process each (the Trainer's devices)
    gpus_per_task: Optional[int] = None  # GPUs per task (null: none requested)
    cpus_per_task: int = 8
    mem_gb: int = 32  # memory per node
    partition: Optional[str] = None
    time_min: int = 240  # wall-clock limit of a job in minutes


def _get(node: Any, key: str, default: Any = None) -> Any:
    if node is None:
        return default
    if isinstance(node, DictConfig):
        return OmegaConf.select(node, key, default=default)
    return node.get(key, default) if isinstance(node, Mapping) else getattr(node, key, default)


def processes_per_job(trainer: Any) -> int | None:
    """How many processes a ``trainer`` config node runs: ``devices`` x ``num_nodes`` under a
    DDP strategy (None: ``devices`` is ``auto`` / -1, as many as the machine has), else 1."""
    if trainer is None:
        return 1
    strategy = str(_get(trainer, "strategy", "auto") or "auto")
    devices = _get(trainer, "devices", 1)
    nodes = int(_get(trainer, "num_nodes", 1) or 1)
    if "ddp" not in strategy and nodes == 1 and devices in (1, "1", None):
        return 1
    if isinstance(devices, int) and devices > 0:
        return devices * nodes
    if isinstance(devices, str) and devices.isdigit():
        return int(devices) * nodes
    if isinstance(devices, (list, tuple)):
        return len(devices) * nodes
    return None


def trainer_placement(trainer: Any) -> dict[str, Any]:
    """``accelerator``, ``devices``, ``strategy``, ``num_nodes`` of a ``trainer`` config node
    (those it sets), for :func:`hmm2torch.training.lightning.trainer_defaults`."""
    out = {}
    for key in ("accelerator", "devices", "strategy", "num_nodes"):
        value = _get(trainer, key)
        if value is not None:
            out[key] = OmegaConf.to_container(value) if isinstance(value, DictConfig) else value
    return out


def launcher_refusal(trainer: Any, launcher: Any, cluster: Any = None, multirun: bool = True) -> str | None:
    """Why a job whose Trainer is ``trainer`` cannot run under the Hydra ``launcher`` node (its
    ``_target_``), or None when it can. ``cluster``: the ``cluster`` group's node."""
    target = str(_get(launcher, "_target_", "") or "")
    slurm = _SLURM_LAUNCHER in target
    n = processes_per_job(trainer)
    if slurm:
        tasks, nodes = _get(launcher, "tasks_per_node", 1), _get(launcher, "nodes", 1)
        devices, num_nodes = _get(trainer, "devices", 1), int(_get(trainer, "num_nodes", 1) or 1)
        if n != 1 or tasks != 1 or nodes != 1:
            if (devices, num_nodes) != (tasks, nodes):
                return (
                    f"hydra/launcher=slurm starts {tasks} task(s) per node on {nodes} node(s) per job, but the "
                    f"Trainer asks for devices={devices!r}, num_nodes={num_nodes}: use trainer=slurm, whose "
                    f"devices and num_nodes come from the cluster group (cluster.tasks_per_node, cluster.nodes) "
                    f"like the launcher's"
                )
        return None
    if multirun and n != 1:
        name = target.rsplit(".", 1)[-1] or "basic"
        return (
            f"trainer.strategy={_get(trainer, 'strategy')!r} with devices={_get(trainer, 'devices')!r} runs "
            f"{n or 'several'} processes per job, which the {name} sweep launcher cannot start: Lightning would "
            f"start them by re-running the command line, i.e. the whole sweep. Sweep multi-process jobs with "
            f"hydra/launcher=slurm trainer=slurm (submitit; each job runs cluster.tasks_per_node x cluster.nodes "
            f"Slurm tasks), or sweep one-process jobs (trainer=cpu) with hydra/launcher=local"
        )
    return None


def process_rank() -> int:
    """Which process of a multi-process job this is, from the environment its launcher set:
    ``RANK``, else Slurm's ``SLURM_PROCID`` when Slurm counts more than one task, else from the
    ``NODE_RANK`` / ``LOCAL_RANK`` Lightning gives the processes it starts (their global rank on
    the first node). 0 only for the first process (and for a job of one process)."""
    if os.environ.get("RANK", "").isdigit():
        return int(os.environ["RANK"])
    if int(os.environ.get("SLURM_NTASKS", "1") or 1) > 1 and os.environ.get("SLURM_PROCID", "").isdigit():
        return int(os.environ["SLURM_PROCID"])
    local, node = os.environ.get("LOCAL_RANK", "0"), os.environ.get("NODE_RANK", "0")
    return int(node) * 1000 + int(local) if local.isdigit() and node.isdigit() else 0


def _hydra_node():
    from hydra.core.hydra_config import HydraConfig

    return HydraConfig.get() if HydraConfig.initialized() else None


def check_launcher(cfg: Any) -> None:
    """``ValueError`` from :func:`launcher_refusal` for the running Hydra job of ``cfg`` (its
    ``trainer`` and ``cluster`` nodes); nothing outside Hydra."""
    hydra = _hydra_node()
    if hydra is None:
        return
    from hydra.types import RunMode

    msg = launcher_refusal(
        _get(cfg, "trainer"), hydra.launcher, _get(cfg, "cluster"), multirun=hydra.mode == RunMode.MULTIRUN
    )
    if msg:
        raise ValueError(msg)


class LauncherCheck(Callback):
    """Hydra callback (``hydra.callbacks``): stops a sweep whose jobs the launcher cannot run
    (:func:`launcher_refusal`) with that message before it launches the first job (exit status
    1: Hydra turns a callback's exception into a warning). A job of a sweep that chooses the
    trainer per job is refused by :func:`check_launcher` in the job itself."""

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        msg = launcher_refusal(
            _get(config, "trainer"), _get(config, "hydra.launcher"), _get(config, "cluster"), multirun=True
        )
        if msg:
            sys.exit(f"{_get(config, 'hydra.job.name', 'job')}: {msg}")
