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

:func:`save_checkpoint` checks that the object is plain (naming the first key that is not),
stamps it with a checksum (key ``"checksum"``: ``{"algorithm": "sha256", "digest": hex}``, the
SHA-256 of every stored tensor's dtype, shape and bytes and of every plain value, with their key
paths; :func:`content_digest`) and writes atomically; :func:`load_checkpoint` reads with
``weights_only=True``, verifies the checksum (a changed bit anywhere in the content is a
:class:`ChecksumError`) and turns every failure into a ``ValueError`` naming the file: a missing,
truncated or foreign file, content nested deeper than :data:`MAX_DEPTH`, or an old checkpoint that
pickles Python objects (refused, with the way to convert it).

A file without a checksum (written before checksums, or by Lightning) is read as a legacy file:
the checksum guards against corruption, not against a forger (who could recompute it), so refusing
unstamped files would protect nothing and strand every checkpoint written so far; the rebuild
checks below (types, shapes, indices, finite values) run on every file, stamped or not.
:func:`model_from_spec` validates a description fully before building anything (masks, triples,
counts, dtypes, a tensor of the right shape and dtype and finite values for every parameter).
"""

from __future__ import annotations

import hashlib
import math
import os
import pickle
import re
import struct
from dataclasses import dataclass
from typing import Any, Callable, Mapping

import torch
from torch import Tensor

from .emissions import Emission, GaussianMixture, StudentTMixture
from .io_utils import atomic_write, check_regular_file
from .model import HMM2
from .topology import Topology

__all__ = [
    "CHECKSUM_KEY",
    "ChecksumError",
    "CheckpointError",
    "LegacyCheckpointError",
    "EMISSION_KINDS",
    "check_plain",
    "check_state_dict",
    "check_training_checkpoint",
    "checkpoint_source",
    "content_digest",
    "emission_from_spec",
    "emission_spec",
    "load_checkpoint",
    "model_from_spec",
    "model_spec",
    "register_emission",
    "save_checkpoint",
    "verify_checksum",
    "with_checksum",
    "CONVERT_HINT",
]

PLAIN_SCALARS = (str, int, float, bool, type(None))
CONVERT_HINT = "python scripts/convert_checkpoint.py"


class CheckpointError(ValueError):
    """A checkpoint file cannot be read or does not describe what it should (names the file)."""


class LegacyCheckpointError(CheckpointError):
    """An old checkpoint that pickles Python objects: refused (reading it could run its code)."""


class ChecksumError(CheckpointError):
    """A checkpoint's content does not match its stored checksum (corrupt or edited)."""


CHECKSUM_KEY = "checksum"
MAX_DEPTH = 32
"""Deepest nesting of dicts / lists / tuples accepted in a checkpoint (the project's own nest at
most 6 deep); walks over the content are iterative and refuse deeper content."""


# ----------------------------------------------------------------------------------------
# plain data


def check_plain(obj: Any, where: str = "checkpoint") -> None:
    """Raise ``ValueError`` naming the key path (``where['models']['left']``) of the first value
    that is not a tensor or plain data (dict with str/int keys, list, tuple, str, int, float,
    bool, None), or that is nested deeper than :data:`MAX_DEPTH`."""
    stack: list[tuple[Any, str, int]] = [(obj, where, 0)]
    while stack:
        obj, where, depth = stack.pop()
        if isinstance(obj, Tensor):
            if type(obj) is not Tensor and not isinstance(obj, torch.nn.Parameter):
                raise ValueError(f"{where}: a tensor subclass {type(obj).__name__} is not plain checkpoint data")
            continue
        if isinstance(obj, PLAIN_SCALARS):
            if type(obj) not in PLAIN_SCALARS:
                raise ValueError(
                    f"{where}: {type(obj).__name__} (a subclass of {type(obj).__mro__[1].__name__}) is not "
                    "plain checkpoint data"
                )
            continue
        if isinstance(obj, dict) or type(obj) in (list, tuple):
            if depth >= MAX_DEPTH:
                raise ValueError(f"{where}: nested deeper than {MAX_DEPTH} levels")
            if isinstance(obj, dict):
                for k in obj:
                    if type(k) not in (str, int):
                        raise ValueError(f"{where}: key {k!r} ({type(k).__name__}) is not a str or int")
                stack.extend((v, f"{where}[{k!r}]", depth + 1) for k, v in reversed(list(obj.items())))
            else:
                stack.extend((v, f"{where}[{i}]", depth + 1) for i, v in reversed(list(enumerate(obj))))
            continue
        raise ValueError(
            f"{where}: {type(obj).__module__}.{type(obj).__name__} is not plain checkpoint data "
            "(tensors, dict, list, tuple, str, int, float, bool, None)"
        )


# ----------------------------------------------------------------------------------------
# checksums


def _tensor_bytes(t: Tensor) -> bytes:
    t = t.detach().cpu().contiguous().reshape(-1)
    if t.dtype == torch.bool:
        t = t.to(torch.uint8)
    return t.view(torch.uint8).numpy().tobytes() if t.numel() else b""


def content_digest(obj: Any) -> str:
    """SHA-256 (hex) of plain checkpoint content: every tensor's key path, dtype, shape and bytes
    and every plain value with its type, dict keys in sorted order; the top-level
    :data:`CHECKSUM_KEY` is left out. Walks iteratively (:data:`MAX_DEPTH` bounds the nesting)."""
    h = hashlib.sha256()

    def put(tag: bytes, payload: bytes) -> None:
        h.update(tag + struct.pack("<Q", len(payload)) + payload)

    top = obj
    stack: list[tuple[Any, int]] = [(obj, 0)]
    while stack:
        obj, depth = stack.pop()
        if isinstance(obj, Tensor):
            put(b"T", f"{obj.dtype}|{tuple(obj.shape)}".encode())
            put(b"B", _tensor_bytes(obj))
        elif obj is None or isinstance(obj, (bool, int, float, str)):
            put(type(obj).__name__.encode()[:1] + b"s", repr(obj).encode("utf-8", "surrogatepass"))
        elif isinstance(obj, Mapping) or isinstance(obj, (list, tuple)):
            if depth >= MAX_DEPTH:
                raise ValueError(f"nested deeper than {MAX_DEPTH} levels")
            if isinstance(obj, Mapping):
                keys = sorted(
                    (k for k in obj if not (obj is top and k == CHECKSUM_KEY)),
                    key=lambda k: (type(k).__name__, repr(k)),
                )
                put(b"D", str(len(keys)).encode())
                for k in reversed(keys):
                    stack.append((obj[k], depth + 1))
                    stack.append((k, depth + 1))
            else:
                put(b"L" if isinstance(obj, list) else b"U", str(len(obj)).encode())
                stack.extend((v, depth + 1) for v in reversed(list(obj)))
        else:
            put(b"O", f"{type(obj).__module__}.{type(obj).__qualname__}:{obj!r}".encode("utf-8", "replace"))
    return h.hexdigest()


def with_checksum(obj: Mapping[str, Any]) -> dict[str, Any]:
    """``obj`` (a dict) with its :data:`CHECKSUM_KEY` entry set to the digest of the rest."""
    if not isinstance(obj, Mapping):
        raise ValueError(f"checkpoint: expected a dict at the top level, got {type(obj).__name__}")
    out = {k: v for k, v in obj.items() if k != CHECKSUM_KEY}
    out[CHECKSUM_KEY] = {"algorithm": "sha256", "digest": content_digest(out)}
    return out


def verify_checksum(obj: Any, source: str) -> Any:
    """``obj`` without its checksum entry after checking it (:class:`ChecksumError` naming
    ``source`` on a mismatch or a malformed entry); content without a checksum is returned as it
    is (a legacy file, see the module docstring)."""
    if not isinstance(obj, Mapping) or CHECKSUM_KEY not in obj:
        return obj
    entry = obj[CHECKSUM_KEY]
    if not isinstance(entry, Mapping) or entry.get("algorithm") != "sha256" or not isinstance(entry.get("digest"), str):
        raise ChecksumError(f"{source}: malformed {CHECKSUM_KEY!r} entry (expected sha256 and a hex digest)")
    try:
        digest = content_digest(obj)
    except ValueError as e:
        raise CheckpointError(f"{source}: {e}") from None
    if digest != entry["digest"]:
        raise ChecksumError(
            f"{source}: the content does not match its SHA-256 checksum (the file was corrupted or edited "
            "after it was written)"
        )
    return {k: v for k, v in obj.items() if k != CHECKSUM_KEY}


def save_checkpoint(obj: Mapping[str, Any], path: str | os.PathLike) -> str:
    """Check that ``obj`` (a dict) is plain (:func:`check_plain`), stamp it with its checksum
    (:func:`with_checksum`) and write it with ``torch.save`` atomically
    (:func:`hmm2torch.io_utils.atomic_write`, mode 0644)."""
    path = str(path)
    check_plain(obj, os.path.basename(path) or "checkpoint")
    stamped = with_checksum(obj)
    return atomic_write(path, lambda tmp: torch.save(stamped, tmp))


_GLOBAL = re.compile(r"GLOBAL ([\w.]+)")


def load_checkpoint(path: str | os.PathLike, what: str = "checkpoint") -> Any:
    """``torch.load(path, weights_only=True)`` on the CPU, its checksum verified and removed
    (:func:`verify_checksum`), every failure a :class:`CheckpointError` naming the file: missing,
    not a regular file, truncated / corrupt / not a torch file, nested too deep, changed after it
    was written (:class:`ChecksumError`), or an old checkpoint that pickles Python objects
    (:class:`LegacyCheckpointError`, with how to convert it)."""
    path = str(path)
    if not os.path.exists(path):
        raise CheckpointError(f"{path}: no such {what} file")
    try:
        check_regular_file(path, what)
    except ValueError as e:
        raise CheckpointError(str(e)) from None
    try:
        content = torch.load(path, map_location="cpu", weights_only=True)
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
    _check_depth(content, path)
    return verify_checksum(content, path)


def _check_depth(obj: Any, source: str) -> None:
    """A :class:`CheckpointError` naming ``source`` when containers nest deeper than
    :data:`MAX_DEPTH` (iterative, so deep content never overflows the Python stack)."""
    stack = [(obj, 0)]
    while stack:
        obj, depth = stack.pop()
        if isinstance(obj, (Mapping, list, tuple)):
            if depth >= MAX_DEPTH:
                raise CheckpointError(f"{source}: content nested deeper than {MAX_DEPTH} levels")
            stack.extend((v, depth + 1) for v in (obj.values() if isinstance(obj, Mapping) else obj))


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
        if k not in state or not isinstance(ref, Tensor):
            continue
        v = state[k]
        if not isinstance(v, Tensor):
            raise CheckpointError(f"{source}: parameter {k!r} is a {type(v).__name__}, not a tensor")
        if tuple(v.shape) != tuple(ref.shape):
            raise CheckpointError(
                f"{source}: size mismatch for {k}: the checkpoint has shape {tuple(v.shape)}, "
                f"the model {tuple(ref.shape)} (a checkpoint of another model shape)"
            )
        if _kind(v.dtype) != _kind(ref.dtype):
            raise CheckpointError(f"{source}: parameter {k!r} has dtype {v.dtype}, the model {ref.dtype}")
        if v.is_floating_point() and v.numel() and not bool(torch.isfinite(v).all()):
            bad = int((~torch.isfinite(v)).reshape(-1).nonzero()[0])
            raise CheckpointError(
                f"{source}: parameter {k!r} holds a value that is not finite "
                f"({float(v.reshape(-1)[bad])!r} at flat index {bad})"
            )


def _kind(dtype: torch.dtype) -> str:
    if dtype == torch.bool:
        return "bool"
    if dtype.is_complex:
        return "complex"
    return "float" if dtype.is_floating_point else "int"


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


MAX_COUNT = 10**7
"""Largest state / component / feature count a checkpoint description may give."""


def spec_count(spec: Mapping[str, Any], key: str, low: int = 1) -> int:
    """``spec[key]`` as an int in ``[low, MAX_COUNT]`` (an int, or a float holding one); a
    ``ValueError`` naming the key otherwise (``inf``, NaN, strings, bools, huge values)."""
    v = spec[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f"{key}: expected an integer, got {type(v).__name__} {v!r}")
    if isinstance(v, float) and not (math.isfinite(v) and v.is_integer()):
        raise ValueError(f"{key}: expected an integer, got {v!r}")
    if not low <= v <= MAX_COUNT:
        n = int(v)
        got = str(n) if abs(n) < 10**30 else f"an integer of about {int(abs(n).bit_length() * 0.30103)} digits"
        raise ValueError(f"{key}: expected an integer in [{low}, {MAX_COUNT}], got {got}")
    return int(v)


def _gm_build(spec: dict) -> GaussianMixture:
    cov = spec["covariance_type"]
    if not isinstance(cov, str):
        raise ValueError(f"covariance_type: expected a string, got {type(cov).__name__}")
    return GaussianMixture(
        spec_count(spec, "n_states"),
        spec_count(spec, "n_components"),
        spec_count(spec, "n_features"),
        cov,
        dtype=_dtype(spec["dtype"]),
    )


def _st_spec(em: StudentTMixture) -> dict:
    return {**_gm_spec(em), "learn_dof": bool(em.learn_dof)}


def _st_build(spec: dict) -> StudentTMixture:
    gm = _gm_build(spec)  # the same checked counts, covariance type and dtype
    if not isinstance(spec.get("learn_dof"), bool):
        raise ValueError(f"learn_dof: expected a bool, got {spec.get('learn_dof')!r}")
    return StudentTMixture(
        gm.n_states, gm.n_components, gm.n_features, gm.covariance_type, learn_dof=spec["learn_dof"], dtype=gm.dtype
    )


EMISSION_KINDS: dict[str, EmissionKind] = {
    "gaussian_mixture": EmissionKind(GaussianMixture, _gm_spec, _gm_build),
    "student_t_mixture": EmissionKind(StudentTMixture, _st_spec, _st_build),
}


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
    entry = EMISSION_KINDS.get(spec["kind"]) if isinstance(spec["kind"], str) else None
    if entry is None:
        raise ValueError(f"{where}: unknown emission kind {spec['kind']!r} (known: {sorted(EMISSION_KINDS)})")
    try:
        return entry.build(dict(spec))
    except KeyError as e:
        raise ValueError(f"{where}: the {spec['kind']} description lacks {e.args[0]!r}") from None
    except (TypeError, ValueError, OverflowError, RuntimeError) as e:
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


def _mask(spec: Mapping[str, Any], key: str, shape: tuple[int, ...], where: str) -> Tensor:
    v = spec[key]
    if not isinstance(v, Tensor) or v.dtype != torch.bool:
        got = f"a {v.dtype} tensor" if isinstance(v, Tensor) else type(v).__name__
        raise ValueError(f"{where}: {key} must be a bool tensor, got {got}")
    if tuple(v.shape) != shape:
        raise ValueError(f"{where}: {key} has shape {tuple(v.shape)}, expected {shape}")
    return v


def check_triples(triples: Any, n_states: int, where: str) -> Tensor:
    """``triples`` as a (K, 3) long tensor of distinct state triples in ``[0, n_states)``; a
    ``ValueError`` naming ``where`` otherwise (wrong type or shape, out-of-range or repeated
    triples)."""
    if (
        not isinstance(triples, Tensor)
        or triples.dtype in (torch.bool,)
        or triples.is_floating_point()
        or triples.is_complex()
    ):
        got = f"a {triples.dtype} tensor" if isinstance(triples, Tensor) else type(triples).__name__
        raise ValueError(f"{where}: triples must be an integer tensor (K, 3), got {got}")
    if triples.dim() != 2 or triples.shape[1] != 3:
        raise ValueError(f"{where}: triples has shape {tuple(triples.shape)}, expected (K, 3)")
    t = triples.long()
    out = (t < 0) | (t >= n_states)
    if bool(out.any()):
        row = int(out.any(1).nonzero()[0])
        raise ValueError(f"{where}: triple {row} {t[row].tolist()} has a state outside [0, {n_states})")
    key = (t[:, 0] * n_states + t[:, 1]) * n_states + t[:, 2]
    uniq, counts = torch.unique(key, return_counts=True)
    if bool((counts > 1).any()):
        k = int(uniq[counts > 1][0])
        tri = [k // (n_states * n_states), (k // n_states) % n_states, k % n_states]
        raise ValueError(f"{where}: triple {tri} is given {int(counts[counts > 1][0])} times")
    return t


def model_from_spec(spec: Mapping[str, Any], where: str = "model") -> HMM2:
    """Rebuild the HMM2 of :func:`model_spec` (parameters bit for bit); a ``ValueError`` naming
    ``where`` and the entry when the description is incomplete or malformed (counts, masks,
    triples, end mode) or its parameters do not fit (missing, not tensors, another shape or
    dtype, values that are not finite). Everything is checked before the model is built."""
    if not isinstance(spec, Mapping):
        raise CheckpointError(f"{where}: expected a model description (dict), got {type(spec).__name__}")
    try:
        N = spec_count(spec, "n_states")
        if not isinstance(spec["emission"], Mapping):
            raise ValueError(f"emission: expected a dict, got {type(spec['emission']).__name__}")
        em_spec = dict(spec["emission"])
        em_spec.setdefault("kind", "gaussian_mixture")  # the recogniser format of version 1
        em_spec.setdefault("n_states", N)
        start = _mask(spec, "start_mask", (N,), where)
        trans1 = _mask(spec, "trans1_mask", (N, N), where)
        final = _mask(spec, "final_mask", (N,), where)
        triples = check_triples(spec["triples"], N, where)
        end, sparse, state = spec["end"], spec["sparse"], spec["state_dict"]
        if not isinstance(end, str):
            raise ValueError(f"end: expected a string, got {type(end).__name__}")
        if not isinstance(sparse, bool):
            raise ValueError(f"sparse: expected true or false, got {type(sparse).__name__} {sparse!r}")
        if not isinstance(state, Mapping):
            raise ValueError(f"state_dict: expected a dict of tensors, got {type(state).__name__}")
        em = emission_from_spec(em_spec, f"{where}: emission")
        topo = Topology.from_masks(start, trans1, None, final)
        model = HMM2(N, em, topology=topo, end=end, sparse=sparse, triples=triples)
    except KeyError as e:
        raise CheckpointError(f"{where}: the model description lacks {e.args[0]!r}") from None
    except (TypeError, RuntimeError, OverflowError, IndexError) as e:
        raise CheckpointError(f"{where}: malformed model description ({type(e).__name__}: {_first_line(e)})") from None
    except ValueError as e:
        msg = str(e)
        raise CheckpointError(msg if msg.startswith(where) else f"{where}: {msg}") from None
    check_state_dict(state, model.state_dict(), where)
    try:
        model.load_state_dict(state)
    except RuntimeError as e:
        raise CheckpointError(f"{where}: the parameters do not fit the model ({_first_line(e)})") from None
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
