"""The console scripts (``[project.scripts]`` in pyproject.toml): thin ``@hydra.main`` functions
over each job's ``run(cfg)``, reading the one config root (``CONFIG_DIR``: the top-level ``conf/``, shipped in the wheel).

    hmm2-recognize experiment=indoor        # = scripts/recognize.py
    hmm2-train model.n_states=4             # = scripts/train.py
    hmm2-simulate corpus=rover out_dir=DIR  # = scripts/simulate.py
    hmm2-export checkpoint=...              # = scripts/export.py
    hmm2-detect artefact=...                # = scripts/detect.py
    hmm2-report RUN...                      # = scripts/report.py (docs tables from run folders)

Every command writes below ``paths.output_root`` (``outputs/`` under the current directory).
"""

from __future__ import annotations

import contextlib
import os
import sys

import hydra
from omegaconf import DictConfig

from . import CONFIG_DIR

_CONF = CONFIG_DIR  # absolute: the source tree's conf/ or the wheel's hmm2torch/conf
_INFO_FLAGS = ("--help", "-h", "--hydra-help", "--cfg", "-c", "--info", "--resolve", "--shell-completion", "-sc")


@contextlib.contextmanager
def failure_marked():
    """Inside a Hydra job: an exception (Ctrl-C included) leaves ``FAILED`` in the run folder with
    its message and traceback, then propagates (Hydra prints it)."""
    try:
        yield
    except BaseException as exc:
        if not (isinstance(exc, SystemExit) and exc.code in (None, 0)):
            from hydra.core.hydra_config import HydraConfig

            from .preflight import mark_failed

            if HydraConfig.initialized():
                mark_failed(HydraConfig.get().runtime.output_dir, exc)
        raise


# the config groups each command composes (conf/<group>/), in the order its --help lists them
JOB_GROUPS = {
    "recognize": ("experiment", "corpus", "features", "recognition", "callbacks", "logger"),
    "simulate": ("corpus",),
    "export": (),
    "detect": (),
}


def _job_groups(job: str) -> str:
    """``group: option, option`` lines of a command's config groups (its --help)."""
    from hydra.core.global_hydra import GlobalHydra

    from .train import TRAIN_GROUPS

    groups = TRAIN_GROUPS if job == "train" else JOB_GROUPS.get(job, ())
    if not groups:
        return "(no config groups: every key is below)"
    loader = GlobalHydra.instance().config_loader()
    return "\n".join(f"{g}: {', '.join(loader.get_group_options(g))}" for g in groups)


def _job_keys(job: str) -> str:
    """The main keys of a command with their defaults (its --help): the typed roots' fields, or the
    root file's top-level keys."""
    import dataclasses

    from omegaconf import OmegaConf

    if job == "train":
        from .train import HPARAM_KEYS

        return "\n".join(("seed, ckpt_path, save_models, paths.output_root", *HPARAM_KEYS))
    if job == "recognize":
        from .config import RecognizeConfig

        root = RecognizeConfig()
        lines = []
        for f in dataclasses.fields(root):
            value = getattr(root, f.name)
            if f.name in ("hmm", "em", "validation", "decode"):
                lines += [f"{f.name}.{g.name}: {getattr(value, g.name)}" for g in dataclasses.fields(value)]
            elif f.name == "recognition":
                lines += [f"recognition.{k}" for k in ("grammar", "entry_penalty", "grammar_scale", "operating_point")]
            elif isinstance(value, (int, float, str, bool, type(None))) and f.name not in ("output_dir",):
                lines.append(f"{f.name}: {value}")
        return "\n".join(lines).replace("$", "$$")  # the help page is a string.Template
    node = OmegaConf.to_container(OmegaConf.load(os.path.join(CONFIG_DIR, f"{job}.yaml")), resolve=False)
    lines = [f"{k}: {v}" for k, v in node.items() if k not in ("defaults", "hydra", "paths")]
    return "\n".join(lines).replace("$", "$$")  # the help page is a string.Template


SWEEP_NAME_BYTES = 200  # a sweep job's folder name at most (file systems allow 255 bytes)


def sweep_job_dirname(job_num: object, override_dirname: str) -> str:
    """``<job number>_<its overrides>``, the folder of one sweep job (``hydra.sweep.subdir``); a
    name longer than ``SWEEP_NAME_BYTES`` bytes keeps its start and ends in ``~`` and 8 hex digits
    of the SHA-1 of the whole name, so long override lists neither fail on the file system's name
    limit nor collide."""
    import hashlib

    name = f"{job_num}_{override_dirname}"
    raw = name.encode()
    if len(raw) <= SWEEP_NAME_BYTES:
        return name
    digest = hashlib.sha1(raw).hexdigest()[:8]
    head = raw[: SWEEP_NAME_BYTES - 9].decode(errors="ignore")
    return f"{head}~{digest}"


def register_help() -> None:
    """The resolvers of the commands' configs: their --help pages (conf/hydra/help/<command>.yaml)
    and the sweep jobs' folder names (``hmm2_sweep_dirname``; also registered when this module is
    imported, as in a launcher's worker process that runs one job of a sweep)."""
    from omegaconf import OmegaConf

    for name, fn in (
        ("job_groups", _job_groups),
        ("job_keys", _job_keys),
        ("hmm2_config_dir", lambda: CONFIG_DIR),
        ("hmm2_sweep_dirname", sweep_job_dirname),
    ):
        if not OmegaConf.has_resolver(name):
            OmegaConf.register_new_resolver(name, fn)


def _groups() -> set[str]:
    return {d for d in os.listdir(CONFIG_DIR) if os.path.isdir(os.path.join(CONFIG_DIR, d))}


def check_command_line(config_name: str, argv: list[str], command: str) -> None:
    """``SystemExit`` for an override whose key the composed config does not have, naming the
    nearest valid key (composed with the command line's group choices, the first of a sweep), and
    for a sweep its launcher cannot run (:func:`_refuse_sweep_early`)."""
    if any(a in _INFO_FLAGS or a.startswith("--config") for a in argv):
        return
    from hydra import compose, initialize_config_dir
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    from .preflight import check_override_keys, config_keys, open_mapping_keys

    groups = _groups()
    choices, launcher = [], []
    for arg in argv:
        key, sep, value = arg.partition("=")
        if sep and not arg.startswith("-") and key.lstrip("+~") in groups | {g for g in groups if "/" in g}:
            choices.append(f"{key}={value.split(',')[0]}")
        elif sep and not arg.startswith("-") and key == "hydra/launcher" and "," not in value:
            launcher.append(arg)
    cfg, with_launcher = None, True
    for overrides in [choices + launcher] + ([choices] if launcher else []):
        try:
            with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
                cfg = compose(config_name, overrides=overrides, return_hydra_config=True)
            break
        except (HydraException, OmegaConfBaseException):
            with_launcher = False  # the launcher choice cannot compose here: Hydra's run reports it
    if cfg is None:
        return  # a bad group choice: Hydra's own run reports it with the options
    try:
        keys = [k for k in config_keys(cfg) if k != "hydra" and not k.startswith("hydra.")]
        parents = {a.partition("=")[0].lstrip("+~").rpartition(".")[0] for a in argv if not a.startswith("-")}
        check_override_keys(argv, keys, groups, command, open_mapping_keys(cfg, sorted(parents)))
    except ValueError as exc:
        sys.exit(str(exc))
    if with_launcher:
        _refuse_sweep_early(cfg, argv, groups)


# the keys the launcher check reads: overrides below them leave the check to the sweep itself
_LAUNCHER_KEYS = ("trainer.", "cluster.", "hydra.launcher.", "hydra.job.")


def _refuse_sweep_early(cfg: DictConfig, argv: list[str], groups: set[str]) -> None:
    """``SystemExit`` for a sweep (``-m``) whose jobs its launcher cannot start, with the message
    of :class:`~hmm2torch.experiments.distributed.LauncherCheck`, before the heavy part of Hydra's
    start (that callback still checks every sweep; this one only where the group choices alone
    decide: no group swept, no key of the trainer, cluster, launcher or job name overridden).
    ``cfg``: the command's config composed with the command line's group choices and Hydra's node."""
    if not any(a in ("-m", "--multirun") for a in argv):
        return
    for arg in argv:
        key, sep, value = arg.partition("=")
        key = key.lstrip("+~")
        if not sep or arg.startswith("-"):
            continue
        if key.startswith(_LAUNCHER_KEYS) or ((key in groups or "/" in key) and any(c in value for c in ",()")):
            return
    checks = cfg.hydra.get("callbacks") or {}
    if not any(str(c.get("_target_", "")).endswith(".LauncherCheck") for c in checks.values()):
        return
    from .distributed import launcher_refusal

    msg = launcher_refusal(cfg.get("trainer"), cfg.hydra.launcher, cfg.get("cluster"), multirun=True)
    if msg:
        sys.exit(f"{cfg.hydra.job.name}: {msg}")


def _key(arg: str) -> str:
    return arg.split("=", 1)[0].lstrip("+~")


def _run_folder(path: str) -> str | None:
    """The run folder (holding ``.hydra/overrides.yaml``) of a run folder or of a file inside one."""
    p = os.path.abspath(path)
    for _ in range(4):  # <run>/checkpoints/<track>/[embedded/]file at most
        if os.path.isfile(os.path.join(p, ".hydra", "overrides.yaml")):
            return p
        p = os.path.dirname(p)
    return None


def resume_command_line(argv: list[str], command: str) -> list[str]:
    """With ``ckpt_path=<run folder or a checkpoint in one>``: the resumed run's own overrides
    (its ``.hydra/overrides.yaml``) first, then the command line's, which win key by key; a
    training run folder as its ``checkpoints/last.ckpt``. Unchanged without ``ckpt_path``, or when
    the file has no run folder (the command line alone then)."""
    given = [a for a in argv if "=" in a and not a.startswith("-") and _key(a) == "ckpt_path"]
    if not given:
        return list(argv)
    value = given[-1].split("=", 1)[1]
    if not value or value in ("null", "last", "best", "hpc", "registry") or value.startswith("{"):
        return list(argv)
    path = os.path.abspath(value)
    run = _run_folder(path)
    out = list(argv)
    if command == "hmm2-train" and os.path.isdir(path):
        last = os.path.join(path, "checkpoints", "last.ckpt")
        if not os.path.isfile(last):
            sys.exit(f"{command}: ckpt_path={value}: a run folder without checkpoints/last.ckpt")
        out = [f"ckpt_path={last}" if a is given[-1] else a for a in out]
    if run is None:
        return out
    import yaml

    with open(os.path.join(run, ".hydra", "overrides.yaml"), encoding="utf-8") as f:
        saved = yaml.safe_load(f) or []
    if not isinstance(saved, list):
        sys.exit(f"{command}: {run}/.hydra/overrides.yaml: expected a list of overrides")
    new = {_key(a) for a in argv if "=" in a and not a.startswith("-")}
    kept = [
        str(o)
        for o in saved
        if _key(str(o)) not in new and _key(str(o)) != "ckpt_path" and not _key(str(o)).startswith("hydra")
    ]
    print(f"{command}: resuming {run} with its own overrides {kept} (the command line's on top)")
    return kept + out


@hydra.main(version_base="1.3", config_path=_CONF, config_name="recognize")
def _recognize(cfg: DictConfig) -> float:
    """The job's objective for Hydra sweepers: the test recognition rate of a run (the hybrid's
    for the hybrid job), the validation score of a selection job, the mean over seeds."""
    import numpy as np

    from .hybrid import HybridResult
    from .preflight import check_recognize_config
    from .recognize import RunResult, SelectionResult, run

    with failure_marked():
        check_recognize_config(cfg)
        res = run(cfg)
    if isinstance(res, (RunResult, HybridResult)):
        return float(res.table.rates()["recognized"])
    if isinstance(res, SelectionResult):
        return float(res.summary["validation_best"]["score"])
    return float(np.mean([r["recognized"] for r in res.rows]))


def recognize() -> None:
    """``hmm2-recognize``: a connected-recognition experiment (config root ``recognize``, typed by
    ``config.RecognizeConfig``; its ``callbacks`` / ``logger`` groups by the training schemas)."""
    from .train import register_configs

    register_configs()
    sys.argv[1:] = resume_command_line(sys.argv[1:], "hmm2-recognize")
    register_help()
    check_command_line("recognize", sys.argv[1:], "hmm2-recognize")
    _recognize()


@hydra.main(version_base="1.3", config_path=_CONF, config_name="train")
def _train(cfg: DictConfig) -> float:
    from .train import train as train_job

    with failure_marked():
        metrics = train_job(cfg)
    return metrics.get("final/train/loglik_per_frame", float("nan"))


def train() -> None:
    """``hmm2-train``: Baum-Welch / gradient training under Lightning (config root ``train``);
    a recognition-only override (``experiment=indoor``) is refused by name before Hydra runs."""
    from .train import foreign_override_message, register_configs

    refused = foreign_override_message(sys.argv[1:], CONFIG_DIR)
    if refused:
        sys.exit(refused)
    register_configs()
    sys.argv[1:] = resume_command_line(sys.argv[1:], "hmm2-train")
    register_help()
    check_command_line("train", sys.argv[1:], "hmm2-train")
    _train()


@hydra.main(version_base="1.3", config_path=_CONF, config_name="simulate")
def _simulate(cfg: DictConfig) -> None:
    from .simulate import run

    with failure_marked():
        run(cfg)


def simulate() -> None:
    """``hmm2-simulate``: write a simulated corpus (config root ``simulate``)."""
    register_help()
    check_command_line("simulate", sys.argv[1:], "hmm2-simulate")
    _simulate()


@hydra.main(version_base="1.3", config_path=_CONF, config_name="export")
def _export(cfg: DictConfig) -> None:
    from .export import run

    with failure_marked():
        run(cfg)


def export() -> None:
    """``hmm2-export``: a recogniser checkpoint -> TorchScript / ONNX / metadata (config root ``export``)."""
    register_help()
    check_command_line("export", sys.argv[1:], "hmm2-export")
    _export()


@hydra.main(version_base="1.3", config_path=_CONF, config_name="detect")
def _detect(cfg: DictConfig) -> None:
    from .detect import run

    with failure_marked():
        run(cfg)


def detect() -> None:
    """``hmm2-detect``: replay frames through an exported detector online (config root ``detect``)."""
    register_help()
    check_command_line("detect", sys.argv[1:], "hmm2-detect")
    _detect()


def report() -> None:
    """``hmm2-report RUN...``: the generated docs sections of run folders (``report.json``)."""
    from .report import main

    sys.exit(main(sys.argv[1:]))


register_help()
