"""``train(cfg)``: the whole training job behind ``scripts/train.py`` (Hydra config ``conf/train.yaml``).

Builds the data module, one HMM2 per class, the training module (EM or gradient), the
logger, the callbacks and the Trainer from the config nodes (each a ``_target_`` into
``hmm2torch.*``), fits, writes TensorBoard logs (step = EM iteration), checkpoints and
``models.pt`` under ``paths.output_dir`` and returns the final metrics.

The config is typed: :func:`register_configs` stores a schema for the root and for every
config group option in Hydra's ConfigStore, generated from the signature of the callable it
builds (so each default lives in that signature, or in ``EMConfig`` for EM), and an unknown or
misplaced key fails at composition, naming the key.
"""

from __future__ import annotations

import dataclasses
import inspect
import logging
import os
import types
import typing
import warnings
from collections.abc import Callable, Sequence
from typing import Any, Optional

log = logging.getLogger("hmm2torch.experiments.train")

# the config groups of the train root (conf/<group>/), in the order --help lists them
TRAIN_GROUPS = (
    "data",
    "model",
    "emission",
    "training",
    "trainer",
    "logger",
    "callbacks",
    "cluster",
    "train_experiment",
    "hydra/launcher",
)

HPARAM_KEYS = (
    "model.n_states",
    "model.topology",
    "model.end",
    "emission.n_components",
    "emission.covariance_type",
    "training.algorithm",
    "training.normalization",
    "training.variance_floor",
    "training.objective",
    "trainer.max_epochs",
    "data.n_train",
    "seed",
)

PRIMARY_METRIC = "final/train/loglik_per_frame"  # the job's objective for Hydra sweepers; hp_metric in TensorBoard

_SIMPLE = (int, float, str, bool)


# ------------------------------------------------------------------------------ schemas


def _field_type(hint) -> Any:
    """The annotation OmegaConf can check (int, float, str, bool, Optional of one), else Any."""
    if hint in _SIMPLE:
        return hint
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(hint)) == 2 and args[0] in _SIMPLE:
            return Optional[args[0]]
    return Any


def target_schema(
    target: Callable, provided: Sequence[str] = (), partial: bool = False, defaults: dict[str, Any] | None = None
) -> type:
    """A dataclass for the config node that builds ``target``: ``_target_`` (``_partial_``) and
    one field per keyword argument of ``target`` with its default (``MISSING`` without one);
    arguments in ``provided`` are passed by the job, ``defaults`` overrides a few defaults."""
    from omegaconf import MISSING

    fn = target.__init__ if inspect.isclass(target) else target
    hints = typing.get_type_hints(fn)
    fields: list = [("_target_", str, dataclasses.field(default=f"{target.__module__}.{target.__qualname__}"))]
    if partial:
        fields.append(("_partial_", bool, dataclasses.field(default=True)))
    for p in inspect.signature(target).parameters.values():
        if p.name in provided or p.name == "self" or p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD):
            continue
        default = (defaults or {}).get(p.name, MISSING if p.default is p.empty else p.default)
        typ = _field_type(hints.get(p.name, Any))
        if default is not MISSING and default is not None and not isinstance(default, _SIMPLE):
            typ, default = Any, str(default)  # e.g. a torch.dtype: its name
        fields.append((p.name, typ, dataclasses.field(default=default)))
    return dataclasses.make_dataclass(f"{target.__qualname__}Conf", fields)


@dataclasses.dataclass
class PathsConf:
    output_root: str = "${oc.env:HMM2_OUTPUT_ROOT,outputs}"  # every command's outputs go below it
    output_dir: str = "${hydra:runtime.output_dir}"


@dataclasses.dataclass
class TrainConf:
    """The root of ``conf/train.yaml``: the job's own keys and one node per config group."""

    task_name: str = "train"
    seed: int = 0
    ckpt_path: Optional[str] = None  # resume from this Lightning checkpoint
    save_models: bool = True  # torch.save the trained models as models.pt
    # a missing reading (NaN) in the data: error (refused naming the source, sequence, frame and feature,
    # before any training) or marginalise (integrated out by EM: training=em follows this key;
    # gradient training refuses data with missing readings)
    missing: str = "error"
    paths: PathsConf = dataclasses.field(default_factory=PathsConf)
    data: Any = None
    model: Any = None
    emission: Any = None
    training: Any = None
    trainer: Any = None
    logger: Any = None
    callbacks: Any = None
    cluster: Any = None  # conf/cluster/: Slurm nodes and tasks, read by trainer=slurm and hydra/launcher=slurm


def _em_module_schema() -> type:
    """The schema of ``training=em``: EMModule's own arguments and, flat, the EMConfig fields it
    runs (``LIGHTNING_EM_OPTIONS``, with EMConfig's defaults)."""
    from ..training import lightning
    from ..training.em import EMConfig

    module = target_schema(lightning.EMModule, provided=("models", "names", "config"), partial=True)
    hints = typing.get_type_hints(EMConfig)
    options = [
        (f.name, _field_type(hints[f.name]), dataclasses.field(default=f.default))
        for f in dataclasses.fields(EMConfig)
        if f.name in lightning.LIGHTNING_EM_OPTIONS
    ]
    return dataclasses.make_dataclass("EMModuleConf", options, bases=(module,))


def _group_schemas() -> dict[str, dict[str, type]]:
    """``{group: {name: schema}}`` of the options in conf/<group>/ (stored as schema/<group>/<name>)."""
    from ..training import data, lightning, tb
    from ..training.build import build_emission, build_model
    from .distributed import ClusterConf

    checkpoint = target_schema(lightning.build_checkpoint)
    early = target_schema(lightning.build_early_stopping)
    durations = target_schema(tb.DurationFigures)
    callbacks = dataclasses.make_dataclass(
        "CallbacksConf",
        [
            ("checkpoint", Optional[checkpoint], dataclasses.field(default_factory=checkpoint)),
            ("early_stopping", Optional[early], dataclasses.field(default=None)),
            ("durations", Optional[durations], dataclasses.field(default_factory=durations)),
        ],
    )
    return {
        "data": {
            "simulated": target_schema(data.SimulatedDataModule),
            "arrays": target_schema(data.NpzDataModule),
            "shards": target_schema(lightning.ShardedSequenceDataModule),
        },
        "model": {"hmm2": target_schema(build_model, provided=("emission",), partial=True)},
        "emission": {"gmm": target_schema(build_emission, provided=("n_states", "dim", "seed"), partial=True)},
        "training": {
            "em": _em_module_schema(),
            "gradient": target_schema(lightning.GradientModule, provided=("models", "names"), partial=True),
        },
        "trainer": {
            "lightning": target_schema(
                lightning.build_trainer, provided=("logger", "callbacks", "checkpoint_dir", "every_n_epochs")
            )
        },
        "logger": {
            "tensorboard": target_schema(tb.build_tensorboard_logger),
            "csv": target_schema(tb.build_csv_logger),
            "none": target_schema(tb.build_no_logger),
        },
        "callbacks": {"callbacks": callbacks},
        "cluster": {"cluster": ClusterConf},
    }


def register_configs() -> None:
    """Store the train root's schema (``train_schema``), the recognize root's
    (``recognize_schema``) and the group schemas (``schema/<group>/<name>``) in Hydra's ConfigStore, and the ``train_groups`` resolver of
    the train root's ``--help``."""
    from hydra.core.config_store import ConfigStore
    from omegaconf import OmegaConf

    from .config import register_recognize_schema

    cs = ConfigStore.instance()
    cs.store(name="train_schema", node=TrainConf)
    register_recognize_schema()
    for group, options in _group_schemas().items():
        for name, node in options.items():
            cs.store(group=f"schema/{group}", name=name, node=node)
    if not OmegaConf.has_resolver("train_groups"):
        OmegaConf.register_new_resolver("train_groups", _format_train_groups)


def _format_train_groups() -> str:
    """``group: option, option`` lines for the train root's config groups (its --help)."""
    from hydra.core.global_hydra import GlobalHydra

    loader = GlobalHydra.instance().config_loader()
    return "\n".join(f"{g}: {', '.join(loader.get_group_options(g))}" for g in TRAIN_GROUPS)


def _yaml_options(conf_dir: str, group: str) -> list[str]:
    path = os.path.join(conf_dir, group)
    return sorted(f[:-5] for f in os.listdir(path) if f.endswith(".yaml")) if os.path.isdir(path) else []


def foreign_override_message(overrides: Sequence[str], conf_dir: str) -> str | None:
    """A message refusing the first command-line override that selects a config group of
    another entry point (``experiment=indoor``, ``corpus=rover``, ...), or None."""
    own = {g.split("/")[0] for g in TRAIN_GROUPS}
    foreign = {d for d in os.listdir(conf_dir) if os.path.isdir(os.path.join(conf_dir, d)) and d not in own}
    for arg in overrides:
        if arg.startswith("-") or "=" not in arg:
            continue
        key = arg.split("=", 1)[0].lstrip("+~").split("@")[0]
        group = key.split("/")[0].split(".")[0]
        if group not in foreign:
            continue
        if group == "experiment":
            return (
                f"scripts/train.py: '{arg}' selects a recognition experiment: "
                f"conf/experiment/ belongs to scripts/recognize.py. Training experiments "
                f"are train_experiment=NAME with NAME one of "
                f"{', '.join(_yaml_options(conf_dir, 'train_experiment'))}."
            )
        return (
            f"scripts/train.py: '{arg}' sets '{group}', a config group of another entry "
            f"point (conf/{group}/), not a training option; the training groups are "
            f"{', '.join(TRAIN_GROUPS)} (scripts/train.py --help)."
        )
    return None


# ------------------------------------------------------------------------------ the job


def _select(cfg, key: str):
    from omegaconf import OmegaConf

    return OmegaConf.select(cfg, key, default=None)


_NOT_HPARAMS = ("hydra", "ckpt_path", "paths.", "output_dir", "cache_dir", "corpus_path", "docs.")


def job_hparams(cfg, keys: Sequence[str] = ()) -> tuple[dict[str, Any], str]:
    """The run's hparams and its session name. Hparams: ``keys`` (the job's main ones) and every
    key that Hydra's overrides or its sweeper set (so every key a sweep varies), with the values of
    the composed config; a config-group override (``model=ergodic``) as its chosen option. The
    session name: the overrides (``model.n_states=3,emission.n_components=2``), '' without any or
    outside Hydra. Paths, resume files and Hydra's own keys are not hparams."""
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import OmegaConf

    if not OmegaConf.is_config(cfg):
        cfg = OmegaConf.create(cfg)
    out = {k: _select(cfg, k) for k in keys if _select(cfg, k) is not None}

    if not HydraConfig.initialized():
        return out, ""
    hc = HydraConfig.get()
    overrides = [str(o) for o in hc.overrides.task]
    swept = [f"{k}=" for k in (OmegaConf.select(hc, "sweeper.params", default=None) or {})]
    choices = dict(hc.runtime.choices)
    shown = []
    for o in overrides + swept:
        key = o.split("=", 1)[0].lstrip("+~")
        if key.startswith(_NOT_HPARAMS) or "/" in key:
            continue
        if o in overrides:
            shown.append(o)
        value = _select(cfg, key)
        if OmegaConf.is_config(value) or value is None:
            value = choices.get(key) or ("null" if value is None else str(OmegaConf.to_container(value, resolve=True)))
        out[key] = value
    return out, ",".join(shown)


def check_root_keys(cfg) -> None:
    """``ValueError`` naming a top-level key the train root does not know (``+key=...`` on the
    command line, or a config of another entry point, adds keys the schema cannot refuse)."""
    from .preflight import nearest_key

    known = {f.name for f in dataclasses.fields(TrainConf)}
    unknown = sorted(set(cfg.keys()) - known - {"hydra"})
    if unknown:
        near = nearest_key(unknown[0], sorted(known))
        raise ValueError(
            f"{unknown[0]}: not an option of scripts/train.py ({f'did you mean {near}? ' if near else ''}its "
            f"top-level keys: {', '.join(sorted(known))}; see scripts/train.py --help)"
        )


def warm_up_kernels(module, dm) -> float:
    """The train job's kernels (:func:`.warmup.prepare_kernels`) before the first epoch: its
    class models with the module's EM options (no EM step for a gradient module) and the data's
    missing-reading policy. Returns the seconds it took."""
    from .warmup import prepare_kernels

    models = list(getattr(module, "models", None) or [])
    if not models or not hasattr(dm, "class_data"):
        return 0.0
    config = getattr(module, "config", None)
    em = config if dataclasses.is_dataclass(config) and hasattr(config, "algorithm") else None
    missing = str(getattr(config, "missing", "error"))
    return prepare_kernels(
        models, names=getattr(module, "names", None), em=em, missing=missing, largest_frames=_train_frames(dm)
    )


def _train_frames(dm: Any) -> int | None:
    """The training frames of an in-memory data module (``lengths``: one tensor, or one per
    class), the most one E-step call can hold; None for a lazy reader (sizes not known here)."""
    import torch

    lengths = getattr(dm, "lengths", None)
    if isinstance(lengths, torch.Tensor):
        return int(lengths.sum())
    if isinstance(lengths, (list, tuple)) and all(isinstance(ln, torch.Tensor) for ln in lengths):
        return int(sum(int(ln.sum()) for ln in lengths))
    return None


def check_training_readings(dm: Any, source: str, missing: str, module: str = "em") -> int:
    """Every reading of a padded data module (``x (B, T, D)``, ``lengths (B,)``, optional ``val``)
    under the policy ``missing``: a ``ValueError`` naming ``source``, the sequence, the frame and
    the feature of the first NaN (under ``"error"``) or inf (always), before any training; the
    number of missing readings otherwise. ``module``: the ``training`` group's name of the module
    (``"em"``, ``"gradient"``, ...); only EM marginalises, so under ``"marginalise"`` missing
    readings are refused by count for a gradient module."""
    import torch

    from ..corpora.io import check_missing_policy

    check_missing_policy(missing)
    n_missing = 0
    parts = [("", getattr(dm, "x", None), getattr(dm, "lengths", None))]
    val = getattr(dm, "val", None)
    if isinstance(val, (tuple, list)):  # padded arrays; a lazy reader checks its frames as it reads them
        parts.append(("validation ", val[0], val[1]))
    for part, x, lengths in parts:
        if x is None or lengths is None:
            continue
        x = torch.as_tensor(x)
        valid = torch.arange(x.shape[1])[None, :] < torch.as_tensor(lengths)[:, None]
        bad = ~torch.isfinite(x) & valid[..., None]
        nan = torch.isnan(x) & valid[..., None]
        if missing == "marginalise":
            n_missing += int(nan.sum())
            bad &= ~nan
        if bool(bad.any()):
            b, t, d = (int(v) for v in bad.nonzero()[0])
            v = float(x[b, t, d])
            what = "NaN (a missing reading)" if v != v else f"{v!r} is not a finite number"
            raise ValueError(f"{source}: {part}sequence {b}, frame {t}, feature {d}: {what}")
    if n_missing and module != "em":
        raise ValueError(
            f"missing: 'marginalise': {source} holds {n_missing} missing readings, but the {module!r} training "
            "module (gradient training) does not marginalise them; use training=em or complete data"
        )
    return n_missing


def training_missing(cfg: Any) -> tuple[str, str]:
    """The job's ``missing`` policy and its training module's kind (``"em"`` for EMModule, the
    ``_target_``'s class name otherwise). ``training.missing`` follows the top-level key
    (``${missing}`` in conf/training/em.yaml); a ``ValueError`` when the two disagree."""
    missing = str(cfg.get("missing", "error"))
    training = cfg.get("training") or {}
    target = str(training.get("_target_", ""))
    module = "em" if target.endswith("EMModule") else (target.rsplit(".", 1)[-1] or "unknown")
    inner = training.get("missing") if module == "em" else None
    if inner is not None and str(inner) != missing:
        raise ValueError(
            f"training.missing: {str(inner)!r} disagrees with the job's missing: {missing!r}; set the top-level "
            "missing only (training.missing follows it)"
        )
    return missing, module


def train(cfg) -> dict[str, Any]:
    """Run one training job described by ``cfg``; returns the final metrics."""
    import lightning as L
    import torch
    from hydra.utils import instantiate

    from ..training.build import build_class_models
    from ..training.tb import log_hparams
    from ..training.lightning import quiet_lightning, use_one_log_handler

    from .preflight import check_train_config

    from .distributed import check_launcher

    check_root_keys(cfg)
    check_train_config(cfg)  # device, output folder, data file: before any work
    check_launcher(cfg)  # a multi-process Trainer under a launcher that cannot start it: refused now
    use_one_log_handler()
    L.seed_everything(int(cfg.get("seed", 0)), workers=True, verbose=False)
    out_dir = str(cfg.paths.output_dir)
    os.makedirs(out_dir, exist_ok=True)
    dm = instantiate(cfg.data)
    missing, module_kind = training_missing(cfg)
    check_training_readings(dm, str(_select(cfg, "data.path") or "data"), missing, module_kind)
    model_fn = instantiate(cfg.model)
    emission_fn = instantiate(cfg.emission)
    models = build_class_models(model_fn, emission_fn, dm.n_classes, dm.dim, n_states=int(cfg.model.n_states))
    names = list(getattr(dm, "class_names", None) or [f"class{c}" for c in range(dm.n_classes)])
    module = instantiate(cfg.training)(models=models, names=names)
    logger = instantiate(cfg.logger) if cfg.get("logger") is not None else None
    callbacks = [instantiate(node) for node in (cfg.get("callbacks") or {}).values() if node is not None]
    ckpt_path = cfg.get("ckpt_path")
    if ckpt_path and ckpt_path not in ("last", "best", "hpc", "registry"):
        from ..checkpoint import check_training_checkpoint

        check_training_checkpoint(ckpt_path, module)  # a ValueError naming the file, before fitting
    warm_up_kernels(module, dm)  # its own step, so that the progress bar times EM iterations only
    with quiet_lightning(), warnings.catch_warnings():
        # EM validates in its epoch hook, not in a validation_step: Lightning's advice does not apply
        warnings.filterwarnings("ignore", message=".*Skipping val loop.*")
        trainer = instantiate(cfg.trainer, logger=logger, callbacks=callbacks)
        if getattr(trainer, "equal_batches", False):
            from ..training.lightning import equalise_batches

            equalise_batches(dm)  # as many batches on every process (empty ones end the shorter shards)
        trainer.fit(module, datamodule=dm, ckpt_path=ckpt_path)
    metrics = module.final_metrics()
    hparams, session = job_hparams(cfg, HPARAM_KEYS)
    log_hparams(trainer, hparams, metrics, step=int(trainer.global_step), primary=PRIMARY_METRIC, group_name=session)
    if trainer.global_rank == 0 and cfg.get("save_models", True):
        from omegaconf import OmegaConf

        torch.save(
            {
                "names": names,
                "state_dicts": [m.state_dict() for m in module.models],
                "history": getattr(module, "history", None),
                "config": OmegaConf.to_container(cfg, resolve=True),
            },
            os.path.join(out_dir, "models.pt"),
        )
    if logger is not None:
        logger.finalize("success")
    if trainer.global_rank == 0:
        log.info("final metrics: %s", {k: round(v, 4) for k, v in metrics.items()})
        log.info(
            "outputs in %s (checkpoints/, models.pt; tensorboard --logdir %s)",
            os.path.abspath(out_dir),
            os.path.abspath(out_dir),
        )
    return metrics
