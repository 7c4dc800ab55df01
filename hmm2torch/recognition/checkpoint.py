"""The recognition experiment's checkpoint (``checkpoint.pt`` of ``scripts/recognize.py``), in
the safe format of :mod:`hmm2torch.checkpoint` (loads with ``torch.load(weights_only=True)``).

File layout (format ``"hmm2torch.recognition"``, ``format_version`` 2)::

    {"format": "hmm2torch.recognition", "format_version": 2,
     "models":    {track: {label: model spec}},           # hmm2torch.checkpoint.model_spec
     "pipelines": {track: FeaturePipeline state_dict},
     "grammars":  {track: grammar spec},                  # grammar_spec below
     "sensors":   [{"name", "unit", "low", "high", "angle_deg", "no_echo"}, ...],
     "frame_period": float | None, "config": dict, "summary": dict}

:func:`load_recognition_checkpoint` returns the same dict with the objects rebuilt (``models``
{track: {label: HMM2}}, ``grammars`` {track: Grammar}). Version 1 files pickled those objects;
they are refused, and :func:`convert_checkpoint` (``scripts/convert_checkpoint.py``) rewrites
a trusted one in this format.
"""

from __future__ import annotations

import json
import os
from typing import Any, Mapping

import numpy as np
import torch

from ..checkpoint import CheckpointError, check_plain, load_checkpoint, model_from_spec, model_spec, save_checkpoint
from ..model import HMM2
from .grammar import Grammar

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "convert_checkpoint",
    "grammar_from_spec",
    "grammar_spec",
    "is_recognition_checkpoint",
    "load_recognition_checkpoint",
    "plain_json",
    "recognition_state",
    "rebuild_recognition_state",
    "save_recognition_checkpoint",
]

FORMAT = "hmm2torch.recognition"
FORMAT_VERSION = 2
KEYS = ("models", "pipelines", "grammars")


def plain_json(obj: Any) -> Any:
    """``obj`` as plain JSON data (numpy scalars / arrays and other values through ``str`` as
    ``json.dump(default=str)`` writes them): configs and summaries for a checkpoint."""

    def default(v):
        if isinstance(v, np.generic):
            return v.item()
        if isinstance(v, np.ndarray):
            return v.tolist()
        if isinstance(v, torch.Tensor):
            return v.tolist()
        return str(v)

    return json.loads(json.dumps(obj, default=default))


# ----------------------------------------------------------------------------------------
# grammar


def grammar_spec(g: Grammar) -> dict[str, Any]:
    """Plain description of a compiled (possibly re-estimated) grammar: its text, node names and
    positions, and the automaton's float64 ``initial`` (P,), ``follow`` (P, P), ``final`` (P,)."""
    if not isinstance(g, Grammar):
        raise ValueError(f"grammar: expected a Grammar, got {type(g).__name__}")
    return {
        "text": g.text,
        "names": list(g.names),
        "positions": [int(p) for p in g.positions],
        "initial": torch.as_tensor(np.asarray(g.initial, dtype=np.float64)),
        "follow": torch.as_tensor(np.asarray(g.follow, dtype=np.float64)),
        "final": torch.as_tensor(np.asarray(g.final, dtype=np.float64)),
    }


def grammar_from_spec(spec: Mapping[str, Any], where: str = "grammar") -> Grammar:
    """The grammar of :func:`grammar_spec`; a ``ValueError`` naming ``where`` and the entry when
    it is missing or malformed: node names (strings) and positions (integers) one per node,
    ``initial`` / ``follow`` / ``final`` float tensors of the right shapes holding probabilities
    (finite, in [0, 1]; ``initial`` sums to 1, each node's ``follow`` row plus ``final`` to at
    most 1)."""
    if not isinstance(spec, Mapping):
        raise ValueError(f"{where}: expected a grammar description (dict), got {type(spec).__name__}")
    try:
        raw_names, raw_positions, text = spec["names"], spec["positions"], spec["text"]
        raw = {k: spec[k] for k in ("initial", "follow", "final")}
    except KeyError as e:
        raise ValueError(f"{where}: the grammar description lacks {e.args[0]!r}") from None
    if not isinstance(raw_names, (list, tuple)) or not all(isinstance(n, str) for n in raw_names):
        raise ValueError(f"{where}: names must be a list of strings")
    if not isinstance(raw_positions, (list, tuple)) or not all(
        isinstance(p, int) and not isinstance(p, bool) and p >= 0 for p in raw_positions
    ):
        raise ValueError(f"{where}: positions must be a list of non-negative integers")
    if not isinstance(text, str):
        raise ValueError(f"{where}: text must be a string, got {type(text).__name__}")
    names, P = list(raw_names), len(raw_names)
    if P == 0 or len(raw_positions) != P:
        raise ValueError(f"{where}: positions / names do not match ({len(raw_positions)} positions, {P} names)")
    arrays = {}
    for k, shape in (("initial", (P,)), ("follow", (P, P)), ("final", (P,))):
        v = raw[k]
        if not isinstance(v, torch.Tensor) or not v.is_floating_point():
            got = f"a {v.dtype} tensor" if isinstance(v, torch.Tensor) else type(v).__name__
            raise ValueError(f"{where}: {k} must be a float tensor, got {got}")
        if tuple(v.shape) != shape:
            raise ValueError(f"{where}: {k} has shape {tuple(v.shape)}, expected {shape} for {P} nodes")
        a = v.detach().cpu().double().numpy().copy()
        if not np.isfinite(a).all() or (a < 0).any() or (a > 1).any():
            raise ValueError(f"{where}: {k} must hold probabilities in [0, 1] (finite, not negative)")
        arrays[k] = a
    if abs(arrays["initial"].sum() - 1.0) > 1e-6:
        raise ValueError(f"{where}: initial sums to {arrays['initial'].sum():.6g}, expected 1")
    out = arrays["follow"].sum(1) + arrays["final"]
    if (out > 1 + 1e-6).any():
        p = int(np.flatnonzero(out > 1 + 1e-6)[0])
        raise ValueError(f"{where}: node {p} ({names[p]}): follow row plus final sum to {out[p]:.6g} > 1")
    return Grammar(tuple(names), arrays["initial"], arrays["follow"], arrays["final"], tuple(raw_positions), text)


# ----------------------------------------------------------------------------------------
# the checkpoint


def is_recognition_checkpoint(obj: Any) -> bool:
    return isinstance(obj, dict) and all(k in obj for k in KEYS)


def recognition_state(
    models: Mapping[str, Mapping[str, HMM2]],
    pipelines: Mapping[str, Mapping[str, Any]],
    grammars: Mapping[str, Grammar],
    sensors=None,
    frame_period: float | None = None,
    config: Any = None,
    summary: Any = None,
) -> dict[str, Any]:
    """The plain checkpoint dict (see the module docstring)."""
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "models": {str(t): {str(k): model_spec(m) for k, m in ms.items()} for t, ms in models.items()},
        "pipelines": {str(t): dict(sd) for t, sd in pipelines.items()},
        "grammars": {str(t): grammar_spec(g) for t, g in grammars.items()},
        "sensors": plain_json(list(sensors or [])),
        "frame_period": frame_period,
        "config": plain_json(config),
        "summary": plain_json(summary),
    }


def save_recognition_checkpoint(path: str | os.PathLike, **parts) -> str:
    """Write :func:`recognition_state` (``parts``: its arguments) atomically."""
    return save_checkpoint(recognition_state(**parts), path)


def rebuild_recognition_state(st: Any, source: str = "<checkpoint>") -> dict[str, Any]:
    """The checkpoint dict with ``models`` and ``grammars`` rebuilt as HMM2 / Grammar objects."""
    if not is_recognition_checkpoint(st):
        raise CheckpointError(f"{source}: not a recognition checkpoint (needs keys {list(KEYS)})")
    if st.get("format") != FORMAT or st.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{source}: recognition checkpoint format {st.get('format')!r} version "
            f"{st.get('format_version')!r}, this code reads {FORMAT!r} version {FORMAT_VERSION}"
        )
    out = dict(st)
    for key in ("models", "pipelines", "grammars"):
        if not isinstance(st[key], Mapping):
            raise CheckpointError(f"{source}: {key!r} must be a dict by track, got {type(st[key]).__name__}")
    for t, ms in st["models"].items():
        if not isinstance(ms, Mapping):
            raise CheckpointError(f"{source}: models[{t!r}] must be a dict by label, got {type(ms).__name__}")
    for key in ("config", "summary"):
        if st.get(key) is not None and not isinstance(st[key], Mapping):
            raise CheckpointError(f"{source}: {key!r} must be a dict or null, got {type(st[key]).__name__}")
    out["models"] = {
        t: {k: model_from_spec(s, f"{source}: models[{t!r}][{k!r}]") for k, s in ms.items()}
        for t, ms in st["models"].items()
    }
    try:
        out["grammars"] = {t: grammar_from_spec(g, f"{source}: grammars[{t!r}]") for t, g in st["grammars"].items()}
    except ValueError as e:
        raise CheckpointError(str(e)) from None
    return out


def load_recognition_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Read a recognition checkpoint safely (``weights_only=True``) and rebuild its objects."""
    return rebuild_recognition_state(load_checkpoint(path, "recognition checkpoint"), str(path))


# ----------------------------------------------------------------------------------------
# old pickled checkpoints


def _to_plain(obj: Any) -> Any:
    """Old checkpoint content -> plain data: HMM2 -> model spec, Grammar -> grammar spec, numpy
    -> tensors / Python scalars, other objects -> refused."""
    if isinstance(obj, HMM2):
        return model_spec(obj)
    if isinstance(obj, Grammar):
        return grammar_spec(obj)
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, np.ndarray):
        return torch.as_tensor(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return {k: _to_plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_to_plain(v) for v in obj) if type(obj) in (list, tuple) else [_to_plain(v) for v in obj]
    return obj


def convert_checkpoint(src: str | os.PathLike, dst: str | os.PathLike | None = None) -> str:
    """Rewrite an old checkpoint that pickles objects (recognition ``checkpoint.pt`` version 1,
    or any file of tensors, plain data, HMM2s and Grammars) in the safe format; returns ``dst``
    (default: ``src`` with ``.safe`` before the suffix). Reading ``src`` UNPICKLES it
    (``weights_only=False``): only convert files you trust."""
    src = str(src)
    if not os.path.isfile(src):
        raise CheckpointError(f"{src}: no such checkpoint file")
    if dst is None:
        stem, ext = os.path.splitext(src)
        dst = f"{stem}.safe{ext or '.pt'}"
    try:
        old = torch.load(src, map_location="cpu", weights_only=False)  # explicit: the caller trusts src
    except Exception as e:  # noqa: BLE001 - any failure to unpickle
        raise CheckpointError(f"{src}: cannot read the old checkpoint ({type(e).__name__}: {e})") from e
    new = _to_plain(old)
    if is_recognition_checkpoint(new):
        new["format"], new["format_version"] = FORMAT, FORMAT_VERSION
        for key in ("config", "summary", "sensors"):
            if key in new:
                new[key] = plain_json(new[key])
    try:
        check_plain(new, src)
    except ValueError as e:
        raise CheckpointError(f"cannot convert: {e}") from None
    if is_recognition_checkpoint(new):
        rebuild_recognition_state(new, src)  # the result must load
    return save_checkpoint(new, dst)
