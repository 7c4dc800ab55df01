"""Safe checkpoints: tensors plus plain data, read back with ``torch.load(weights_only=True)``.

Every checkpoint the project writes is a dict of tensors and plain config data (``dict``,
``list``, ``tuple``, ``str``, ``int``, ``float``, ``bool``, ``None``); objects are stored as a
plain description and rebuilt from it, so reading a file never runs code from it:

* an ``HMM2``: :func:`model_spec` -> ``{"kind": "hmm2", "n_states", "end", "sparse",
  "triples" (K, 3), "start_mask" (N,), "trans1_mask" (N, N), "final_mask" (N,), "emission",
  "state_dict"}``; :func:`model_from_spec` calls the constructor and loads the state dict
  (parameters bit for bit);
* an emission: :func:`emission_spec` -> ``{"kind": "gaussian_mixture", "n_states",
  "n_components", "n_features", "covariance_type", "dtype": "float32"}`` (its tensors are in
  the model's state dict); :func:`emission_from_spec` builds it through ``EMISSION_KINDS``,
  one entry per emission family (:func:`register_emission` adds one).

:func:`save_checkpoint` checks that the object is plain (naming the first key that is not) and
writes atomically; :func:`load_checkpoint` reads with ``weights_only=True`` and turns every
failure into a ``ValueError`` naming the file: a missing, truncated or foreign file, or an old
checkpoint that pickles Python objects (refused, with the way to convert it).
"""

from __future__ import annotations

import os
import pickle
import re
from dataclasses import dataclass
from typing import Any, Callable, Mapping

import torch
from torch import Tensor

from .emissions import Emission, GaussianMixture
from .io_utils import atomic_write
from .model import HMM2
from .topology import Topology

__all__ = [
    "CheckpointError",
    "LegacyCheckpointError",
    "EMISSION_KINDS",
    "check_plain",
    "check_state_dict",
    "check_training_checkpoint",
    "checkpoint_source",
    "emission_from_spec",
    "emission_spec",
    "load_checkpoint",
    "model_from_spec",
    "model_spec",
    "register_emission",
    "save_checkpoint",
    "CONVERT_HINT",
]

PLAIN_SCALARS = (str, int, float, bool, type(None))
CONVERT_HINT = "python scripts/convert_checkpoint.py"


class CheckpointError(ValueError):
    """A checkpoint file cannot be read or does not describe what it should (names the file)."""


class LegacyCheckpointError(CheckpointError):
    """An old checkpoint that pickles Python objects: refused (reading it could run its code)."""


# ----------------------------------------------------------------------------------------
# plain data


def check_plain(obj: Any, where: str = "checkpoint") -> None:
    """Raise ``ValueError`` naming the key path (``where['models']['left']``) of the first value
    that is not a tensor or plain data (dict with str/int keys, list, tuple, str, int, float,
    bool, None)."""
    if isinstance(obj, Tensor):
        if type(obj) is not Tensor and not isinstance(obj, torch.nn.Parameter):
            raise ValueError(f"{where}: a tensor subclass {type(obj).__name__} is not plain checkpoint data")
        return
    if isinstance(obj, PLAIN_SCALARS):
        if type(obj) not in PLAIN_SCALARS:
            raise ValueError(
                f"{where}: {type(obj).__name__} (a subclass of {type(obj).__mro__[1].__name__}) is not "
                "plain checkpoint data"
            )
        return
    if isinstance(obj, dict):
        for k, v in obj.items():
            if type(k) not in (str, int):
                raise ValueError(f"{where}: key {k!r} ({type(k).__name__}) is not a str or int")
            check_plain(v, f"{where}[{k!r}]")
        return
    if type(obj) in (list, tuple):
        for i, v in enumerate(obj):
            check_plain(v, f"{where}[{i}]")
        return
    raise ValueError(
        f"{where}: {type(obj).__module__}.{type(obj).__name__} is not plain checkpoint data "
        "(tensors, dict, list, tuple, str, int, float, bool, None)"
    )


def save_checkpoint(obj: Mapping[str, Any], path: str | os.PathLike) -> str:
    """Check that ``obj`` is plain (:func:`check_plain`) and write it with ``torch.save``
    atomically (:func:`hmm2torch.io_utils.atomic_write`, mode 0644)."""
    path = str(path)
    check_plain(obj, os.path.basename(path) or "checkpoint")
    return atomic_write(path, lambda tmp: torch.save(obj, tmp))


_GLOBAL = re.compile(r"GLOBAL ([\w.]+)")


def load_checkpoint(path: str | os.PathLike, what: str = "checkpoint") -> Any:
    """``torch.load(path, weights_only=True)`` on the CPU, every failure a :class:`CheckpointError`
    naming the file: missing, truncated / corrupt / not a torch file, or an old checkpoint that
    pickles Python objects (:class:`LegacyCheckpointError`, with how to convert it)."""
    path = str(path)
    if not os.path.isfile(path):
        raise CheckpointError(f"{path}: no such {what} file")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        found = _GLOBAL.search(str(e))
        if found is not None:
            obj = found.group(1)
            raise LegacyCheckpointError(
                f"{path}: refused: the {what} pickles Python objects ({obj}), and unpickling them could run code "
                f"from the file. If you trust the file, convert it once to the safe format with "
                f"`{CONVERT_HINT} {path}` (hmm2torch.recognition.convert_checkpoint)"
            ) from None
        detail = re.search(r"WeightsUnpickler error:\s*(.+?)\n", str(e))
        raise CheckpointError(
            f"{path}: cannot read the {what} (corrupt or not a torch file: "
            f"{detail.group(1) if detail else _first_line(e)})"
        ) from None
    except Exception as e:  # noqa: BLE001 - torch raises RuntimeError / EOFError / zip errors for bad files
        raise CheckpointError(
            f"{path}: cannot read the {what} (truncated, corrupt or not a torch file: "
            f"{type(e).__name__}: {_first_sentence(e)})"
        ) from e


def _first_sentence(e: BaseException) -> str:
    line = _first_line(e)
    return line.split(". ")[0]


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


def check_state_dict(
    state: Mapping[str, Any], expected: Mapping[str, Tensor], source: str, strict: bool = True
) -> None:
    """Compare a loaded state dict with the one a model expects; ``ValueError`` naming ``source``
    and the first missing / unexpected / mismatching entry (instead of torch's RuntimeError)."""
    if not isinstance(state, Mapping):
        raise CheckpointError(f"{source}: the state dict is a {type(state).__name__}, not a dict")
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    if strict and missing:
        raise CheckpointError(
            f"{source}: parameter {missing[0]!r} is missing ({len(missing)} missing; a checkpoint of another model?)"
        )
    if strict and unexpected:
        raise CheckpointError(
            f"{source}: unexpected parameter {unexpected[0]!r} "
            f"({len(unexpected)} unexpected; a checkpoint of another model?)"
        )
    for k, ref in expected.items():
        v = state.get(k)
        if isinstance(ref, Tensor) and isinstance(v, Tensor) and tuple(v.shape) != tuple(ref.shape):
            raise CheckpointError(
                f"{source}: size mismatch for {k}: the checkpoint has shape {tuple(v.shape)}, "
                f"the model {tuple(ref.shape)} (a checkpoint of another model shape)"
            )


# ----------------------------------------------------------------------------------------
# emissions: one factory entry per family


@dataclass(frozen=True)
class EmissionKind:
    """How one emission family is described: ``cls``, ``spec(emission) -> dict`` (plain, without
    the ``kind`` key and without tensors) and ``build(spec) -> Emission`` (fresh parameters)."""

    cls: type
    spec: Callable[[Any], dict]
    build: Callable[[dict], Emission]


def _dtype_name(dtype: torch.dtype) -> str:
    return str(dtype).replace("torch.", "")


def _dtype(name: Any) -> torch.dtype:
    dt = getattr(torch, str(name), None) if isinstance(name, str) else None
    if not isinstance(dt, torch.dtype):
        raise ValueError(f"unknown dtype {name!r}")
    return dt


def _gm_spec(em: GaussianMixture) -> dict:
    return {
        "n_states": em.n_states,
        "n_components": em.n_components,
        "n_features": em.n_features,
        "covariance_type": em.covariance_type,
        "dtype": _dtype_name(em.dtype),
    }


def _gm_build(spec: dict) -> GaussianMixture:
    return GaussianMixture(
        int(spec["n_states"]),
        int(spec["n_components"]),
        int(spec["n_features"]),
        str(spec["covariance_type"]),
        dtype=_dtype(spec["dtype"]),
    )


EMISSION_KINDS: dict[str, EmissionKind] = {"gaussian_mixture": EmissionKind(GaussianMixture, _gm_spec, _gm_build)}


def register_emission(kind: str, cls: type, spec: Callable[[Any], dict], build: Callable[[dict], Emission]) -> None:
    """Add an emission family to the checkpoint factory (``kind``: the name stored in files)."""
    if not isinstance(kind, str) or not kind:
        raise ValueError(f"kind: expected a non-empty string, got {kind!r}")
    EMISSION_KINDS[kind] = EmissionKind(cls, spec, build)


def emission_spec(emission: Emission) -> dict[str, Any]:
    """Plain description ``{"kind": ..., ...}`` of an emission (its tensors are not included)."""
    for kind, entry in EMISSION_KINDS.items():
        if type(emission) is entry.cls:
            return {"kind": kind, **entry.spec(emission)}
    raise ValueError(
        f"emission: {type(emission).__name__} has no checkpoint description (known kinds: "
        f"{sorted(EMISSION_KINDS)}; add one with hmm2torch.checkpoint.register_emission)"
    )


def emission_from_spec(spec: Mapping[str, Any], where: str = "emission") -> Emission:
    """A fresh emission from :func:`emission_spec`'s description (load its state dict after)."""
    if not isinstance(spec, Mapping) or "kind" not in spec:
        raise ValueError(f"{where}: expected a dict with a 'kind' key, got {type(spec).__name__}")
    entry = EMISSION_KINDS.get(spec["kind"])
    if entry is None:
        raise ValueError(f"{where}: unknown emission kind {spec['kind']!r} (known: {sorted(EMISSION_KINDS)})")
    try:
        return entry.build(dict(spec))
    except KeyError as e:
        raise ValueError(f"{where}: the {spec['kind']} description lacks {e.args[0]!r}") from None
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: {e}") from None


# ----------------------------------------------------------------------------------------
# HMM2


def model_spec(model: HMM2) -> dict[str, Any]:
    """Plain description of an HMM2: constructor arguments (masks, allowed triples, end,
    sparsity, emission description) and its state dict (CPU tensors)."""
    if not isinstance(model, HMM2):
        raise ValueError(f"model: expected an HMM2, got {type(model).__name__}")
    s = model.structure
    if s.dense:
        N = model.n_states
        idx = model.trans2_mask.nonzero().reshape(-1)
        triples = torch.stack([idx // (N * N), (idx // N) % N, idx % N], 1)
    else:
        triples = s.triples.clone()
    return {
        "kind": "hmm2",
        "n_states": int(model.n_states),
        "end": model.end,
        "sparse": not s.dense,
        "triples": triples.cpu(),
        "start_mask": model.start_mask.cpu(),
        "trans1_mask": model.trans1_mask.cpu(),
        "final_mask": model.final_mask.cpu(),
        "emission": emission_spec(model.emission),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
    }


def model_from_spec(spec: Mapping[str, Any], where: str = "model") -> HMM2:
    """Rebuild the HMM2 of :func:`model_spec` (parameters bit for bit); a ``ValueError`` naming
    ``where`` and the parameter when the description is incomplete or its tensors do not fit."""
    if not isinstance(spec, Mapping):
        raise ValueError(f"{where}: expected a model description (dict), got {type(spec).__name__}")
    try:
        N = int(spec["n_states"])
        em_spec = dict(spec["emission"])
        em_spec.setdefault("kind", "gaussian_mixture")  # the recogniser format of version 1
        em_spec.setdefault("n_states", N)
        em = emission_from_spec(em_spec, f"{where}: emission")
        topo = Topology.from_masks(spec["start_mask"], spec["trans1_mask"], None, spec["final_mask"])
        model = HMM2(N, em, topology=topo, end=spec["end"], sparse=bool(spec["sparse"]), triples=spec["triples"])
        state = spec["state_dict"]
    except KeyError as e:
        raise ValueError(f"{where}: the model description lacks {e.args[0]!r}") from None
    except (TypeError, RuntimeError) as e:
        raise ValueError(f"{where}: malformed model description ({type(e).__name__}: {_first_line(e)})") from None
    check_state_dict(state, model.state_dict(), where)
    model.load_state_dict(state)
    return model


# ----------------------------------------------------------------------------------------
# Lightning training checkpoints


def check_training_checkpoint(path: str | os.PathLike, module: torch.nn.Module) -> dict[str, Any]:
    """Read a Lightning ``.ckpt`` safely (``weights_only=True``) and check that its
    ``state_dict`` fits ``module`` (same parameter names and shapes); returns the checkpoint.
    Every failure is a ``ValueError`` naming the file (and the parameter)."""
    path = str(path)
    ck = load_checkpoint(path, "training checkpoint")
    if not isinstance(ck, dict) or not isinstance(ck.get("state_dict"), Mapping):
        raise CheckpointError(f"{path}: not a Lightning training checkpoint (no 'state_dict')")
    check_state_dict(ck["state_dict"], module.state_dict(), path)
    return ck


def checkpoint_source(module: Any) -> str:
    """The checkpoint path a Lightning module is being restored from (for error messages)."""
    trainer = getattr(module, "_trainer", None)
    path = getattr(trainer, "ckpt_path", None) if trainer is not None else None
    return str(path) if path else "training checkpoint"
