"""Checks of a composed job config before any work, and what the jobs write when they fail.

* :func:`resolve_device`: ``auto`` -> ``cuda`` when a CUDA device is visible, else ``cpu``; a CUDA
  device asked for where there is none is a ``ValueError`` naming the key.
* :func:`check_train_config` / :func:`check_recognize_config`: the device, the output folder
  (created and writable), the grammars (parsed) and the optional packages the config needs, each a
  ``ValueError`` naming the key, raised before the corpus is built or a model trained.
* :func:`check_override_keys`: every ``key=value`` of a command line names a key of the composed
  config (list items by index), or the ``ValueError`` names the nearest valid key (difflib over the
  config's keys) and, inside a mapping that takes new keys, the ``+key=value`` that adds one.
* :func:`mark_failed`: a ``FAILED`` file in the run folder with the exception and its traceback.
"""

from __future__ import annotations

import os
import tempfile
import traceback
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from ..io_utils import missing_packages

FAILED_FILE = "FAILED"  # written into the run folder of a job that raised

# optional packages by what needs them (import name: the extra that installs it)
_EXTRAS = {"pyarrow": "corpora", "rosbags": "corpora", "onnx": "deploy", "onnxruntime": "deploy"}


def resolve_device(device: str, key: str = "device") -> str:
    """``auto``: ``cuda`` if ``torch.cuda.is_available()`` else ``cpu``; ``cuda`` / ``cuda:N`` /
    ``gpu`` only where a CUDA device is visible (else a ``ValueError`` naming ``key``)."""
    import torch

    name = str(device).strip().lower()
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "gpu" or name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ValueError(
                f"{key}={device}: no CUDA device is visible here (torch.cuda.is_available() is False); "
                f"{key}=cpu or {key}=auto"
            )
        if ":" in name:
            index = name.split(":", 1)[1]
            if not index.isdigit() or int(index) >= torch.cuda.device_count():
                raise ValueError(f"{key}={device}: this machine has {torch.cuda.device_count()} CUDA device(s)")
        return "cuda" if name == "gpu" else name
    if name == "cpu":
        return "cpu"
    raise ValueError(f"{key}={device}: expected auto, cpu, cuda or cuda:N")


def resolve_accelerator(accelerator: str, key: str = "trainer.accelerator") -> str:
    """A Lightning accelerator with ``auto`` resolved by :func:`resolve_device` (``gpu`` / ``cpu``)."""
    name = str(accelerator).strip().lower()
    if name in ("auto", "gpu", "cuda"):
        return "gpu" if resolve_device("cuda" if name == "cuda" else name, key) != "cpu" else "cpu"
    return name


def check_writable(folder: str | os.PathLike, key: str) -> None:
    """``folder`` exists or can be created, and a file can be written in it (a ``ValueError`` naming ``key``)."""
    folder = os.fspath(folder)
    try:
        os.makedirs(folder, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        raise ValueError(f"{key}={folder}: the output folder cannot be written ({exc.strerror or exc})") from None


def check_packages(needed: Mapping[str, str]) -> None:
    """``needed``: {package: the config key that needs it}; a ``ValueError`` naming the key, the
    package and the extra that installs it, for the first one missing."""
    for pkg in missing_packages(needed):
        extra = _EXTRAS.get(pkg)
        hint = f" (pip install 'hmm2torch[{extra}]')" if extra else ""
        raise ValueError(f"{needed[pkg]}: needs the package {pkg}, not installed here{hint}")


def _paths_of(node: Any) -> list[str]:
    if isinstance(node, str):
        return [node]
    if isinstance(node, Sequence):
        return [p for v in node for p in _paths_of(v)]
    if isinstance(node, Mapping):
        return [p for v in node.values() for p in _paths_of(v)]
    return []


def corpus_packages(corpus: Mapping | None) -> dict[str, str]:
    """The optional packages a corpus node needs: Parquet tables need pyarrow, ROS bags rosbags."""
    if not corpus:
        return {}
    target = str(corpus.get("_target_", ""))
    needed = {}
    if target.endswith("rosbag_corpus") or "rosbag" in target:
        needed["rosbags"] = "corpus"
    files = _paths_of(corpus.get("path")) + _paths_of(corpus.get("files"))
    if any(str(f).lower().endswith((".parquet", ".pq")) for f in files):
        needed["pyarrow"] = "corpus.path"
    return needed


def check_grammars(grammar: Any, key: str = "recognition.grammar") -> None:
    """Every grammar text of ``grammar`` (one text or {track: text}) parses (a ``ValueError``
    naming the key and the parser's message)."""
    from ..recognition.grammar import parse_grammar

    items = grammar.items() if isinstance(grammar, Mapping) else [(None, grammar)]
    for track, text in items:
        if text is None or not isinstance(text, str):
            continue
        where = f"{key}.{track}" if track is not None else key
        try:
            parse_grammar(text)
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None


def check_train_config(cfg: Any) -> None:
    """The train root before any work: the trainer's accelerator (``auto`` resolved in place), the
    output folder and the data file of ``data=arrays``."""
    from omegaconf import OmegaConf, open_dict

    trainer = cfg.get("trainer")
    if trainer is not None and trainer.get("accelerator") is not None:
        accel = resolve_accelerator(trainer.accelerator)
        if accel != trainer.accelerator:
            with open_dict(trainer):
                trainer.accelerator = accel
    check_writable(OmegaConf.select(cfg, "paths.output_dir"), "paths.output_dir")
    data = cfg.get("data")
    if data is not None and data.get("path") is not None:
        from hydra.utils import to_absolute_path

        path = to_absolute_path(str(data.path))
        if not os.path.isfile(path):
            raise ValueError(f"data.path={data.path}: no such file")


def check_recognize_config(cfg: Any) -> None:
    """The recognize root before any work (a ``DictConfig``, resolved in place where a value is
    ``auto``): the decode device, the output folder, the grammars and the corpus's optional packages."""
    from omegaconf import OmegaConf

    device = OmegaConf.select(cfg, "decode.device")
    if device is not None:
        resolved = resolve_device(device, "decode.device")
        if resolved != device:
            OmegaConf.update(cfg, "decode.device", resolved, merge=False)
    out = OmegaConf.select(cfg, "output_dir")
    if out:
        check_writable(out, "output_dir")
    check_grammars(
        OmegaConf.to_container(cfg.recognition.grammar, resolve=True)
        if OmegaConf.is_config(OmegaConf.select(cfg, "recognition.grammar"))
        else OmegaConf.select(cfg, "recognition.grammar")
    )
    corpus = OmegaConf.select(cfg, "corpus")
    if corpus is not None and cfg.get("corpus_path") is None:
        check_packages(corpus_packages(OmegaConf.to_container(corpus, resolve=False)))


# ------------------------------------------------------------------------------ typos


def config_keys(node: Any, prefix: str = "") -> list[str]:
    """Every dotted key of a config, mappings and lists descended: a list item's key is its index,
    as an override writes it (``features.steps.0``, ``features.steps.0.window``)."""
    from omegaconf import OmegaConf

    if OmegaConf.is_config(node):
        node = OmegaConf.to_container(node, resolve=False)
    if isinstance(node, Mapping):
        items = list(node.items())
    elif isinstance(node, Sequence) and not isinstance(node, str):
        items = list(enumerate(node))
    else:
        return []
    out = []
    for k, v in items:
        key = f"{prefix}{k}"
        out.append(key)
        out.extend(config_keys(v, key + "."))
    return out


def open_mapping_keys(cfg: Any, keys: Iterable[str]) -> list[str]:
    """The keys of ``keys`` (dotted keys of the composed ``cfg``; ``""``: the root) whose node is a
    mapping that ``+key=value`` extends: a plain mapping (a node Hydra instantiates, a list item of
    one), not a node of a typed schema, whose unknown keys the job refuses."""
    from omegaconf import DictConfig, OmegaConf

    out = []
    for key in keys:
        node = OmegaConf.select(cfg, key, throw_on_resolution_failure=False) if key else cfg
        if isinstance(node, DictConfig) and OmegaConf.get_type(node) is dict:
            out.append(key)
    return out


def nearest_key(key: str, keys: Sequence[str]) -> str | None:
    """The key of ``keys`` closest to the unknown ``key`` (difflib over dotted keys, one under the
    same parent first), or None: for "did you mean"."""
    import difflib

    parent = key.rpartition(".")[0]
    siblings = [k for k in keys if k.rpartition(".")[0] == parent]
    for pool in (siblings, list(keys)):
        match = difflib.get_close_matches(key, pool, n=1, cutoff=0.6)
        if match:
            return match[0]
    return None


def unknown_key_message(key: str, keys: Sequence[str], command: str, extensible: Iterable[str] = ()) -> str:
    """The refusal of an override of ``key`` that the config does not have: the nearest of ``keys``,
    and where ``key``'s parent is one of the ``extensible`` mappings (not the root: its keys are
    the command's own), how ``+`` adds it."""
    near = nearest_key(key, keys)
    hint = f"did you mean {near}?" if near else f"{command} --help lists the keys"
    parent = key.rpartition(".")[0]
    if parent and parent in set(extensible):
        hint += f" (+{key}=VALUE adds a new key to {parent})"
    return f"{command}: '{key}' is not a key of this config; {hint}"


def check_override_keys(
    overrides: Sequence[str],
    keys: Sequence[str],
    groups: Iterable[str],
    command: str,
    extensible: Iterable[str] = (),
) -> None:
    """Each ``key=value`` override names a key of ``keys`` (list items by index:
    ``features.steps.0.window``) or one an earlier ``+key=value`` of the same command line added
    (a config group of ``groups``, an added ``+key``, a deleted ``~key`` and ``hydra.*`` are left to
    Hydra); else a ``ValueError`` with the nearest valid key, and the ``+`` form where the key's
    parent is one of the ``extensible`` mappings (:func:`open_mapping_keys`)."""
    groups = set(groups)
    known = set(keys)
    for arg in overrides:
        if arg.startswith("-") or "=" not in arg:
            continue
        key = arg.split("=", 1)[0]
        if key.startswith("+"):
            known.add(key.lstrip("+"))
            continue
        if key.startswith("~") or key.startswith("hydra") or "@" in key or "/" in key:
            continue
        if key in groups or key in known:
            continue
        raise ValueError(unknown_key_message(key, sorted(known | groups), command, extensible))


# ------------------------------------------------------------------------------ failures


def mark_failed(out_dir: str | os.PathLike | None, exc: BaseException) -> str | None:
    """Write ``<out_dir>/FAILED``: the exception's type and message, then its traceback. Returns
    the path (None without a folder, or where it cannot be written)."""
    if not out_dir:
        return None
    path = os.path.join(os.fspath(out_dir), FAILED_FILE)
    text = f"{type(exc).__name__}: {exc}\n\n" + "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
    try:
        os.makedirs(os.fspath(out_dir), exist_ok=True)
        with open(path, "w", encoding="utf-8") as f:
            f.write(text)
    except OSError:
        return None
    return path
