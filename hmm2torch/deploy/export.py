"""Export a recogniser: TorchScript module, ONNX window step, metadata and the online host (loading: :mod:`.host`).

Artefacts of ``export(rec, out_dir, name)``:

* ``<name>.pt``: TorchScript :class:`~hmm2torch.deploy.streaming.StreamingDecoder` (features,
  emissions, compiled network, label names): ``m(frames (T, D))`` -> labels, states, score,
  segments offline; ``m.window(frames, context, chart)`` steps a block online (the host drives
  it). It needs only ``torch`` (``torch.jit.load``); the metadata is embedded as
  ``extra/metadata.json``.
* ``<name>.onnx`` (optional): the per-window step with a fixed window of ``W`` frames,
  inputs ``frames (W, D) f32, context (C, D) f32, chart (P,) f64, n_valid (1,) i64`` ->
  ``charts (W, P) f64, backptr (W, P) i64, context_out (C, D) f32``; the partial traceback
  runs on the host.
* ``detector_host.py``: a copy of :mod:`hmm2torch.deploy.host`, the online host of both runtimes
  (partial traceback, artefact checks; numpy + onnxruntime for the ONNX artefact, torch for the
  ``.pt``; no hmm2torch).
* ``<name>.json``: metadata (sensors and order, units, labels, frame rate, versions, network
  sizes, the host tables of the ONNX step, and the SHA-256 of each file).

Both metadata copies carry a ``checksum`` (SHA-256 of their canonical JSON) and the embedded one
``module_sha256`` (of the module's tensors), so a ``.pt`` loaded on its own is verified too.
"""

from __future__ import annotations

import copy
import json
import math
import os
import platform
import shutil
import tempfile
from typing import Any

import torch
from torch import Tensor, nn

from ..io_utils import atomic_write, missing_packages
from . import host
from .bridge import Recogniser, as_recogniser
from .host import (
    ARTEFACT_FORMAT,
    ARTEFACT_VERSION,
    META_NAME,
    OnnxDetector,
    load_detector,
    load_torchscript,
    module_digest,
    read_metadata,
    sha256,
    stamp_metadata,
)
from .streaming import StreamingDecoder

HOST_NAME = "detector_host.py"
__all__ = [
    "ARTEFACT_FORMAT",
    "ARTEFACT_VERSION",
    "HOST_NAME",
    "OnnxDetector",
    "export",
    "export_onnx",
    "export_torchscript",
    "load_detector",
    "load_torchscript",
    "metadata",
    "missing_packages",
    "read_metadata",
]


# ----------------------------------------------------------------------------------------
# helpers


def _versions() -> dict[str, str]:
    from importlib import metadata as md

    out = {"python": platform.python_version(), "torch": torch.__version__}
    for pkg in ("hmm2torch", "onnx", "onnxruntime"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            pass
    return out


def metadata(rec: Recogniser, dec: StreamingDecoder, source: str | None = None) -> dict[str, Any]:
    fp = rec.frame_period
    return {
        "format": ARTEFACT_FORMAT,
        "format_version": ARTEFACT_VERSION,
        "sensors": [{"name": s["name"], "unit": s.get("unit", "")} for s in rec.sensors],
        "sensor_names": [s["name"] for s in rec.sensors],
        "units": [s.get("unit", "") for s in rec.sensors],
        "n_inputs": rec.n_inputs,
        "label_names": list(rec.label_names),
        "frame_period_s": fp,
        "frame_rate_hz": (1.0 / fp) if fp else None,
        "frame_spacing_m": rec.frame_spacing,
        "track": rec.track,
        "features": rec.pipeline.config(),
        "network": {
            "n_states": rec.network.n_states,
            "n_pairs": rec.network.structure.n_pairs,
            "n_triples": rec.network.structure.n_triples,
            "n_aug_pairs": dec.n_pairs,
            "max_in_degree": int(dec.pred.shape[1]),
            "end": rec.network.end,
        },
        "streaming": {"max_lag": dec.max_lag, "context_rows": dec.context_rows},
        "missing": dec.missing,  # "marginalise": the steps drop NaN readings from the density
        "versions": _versions(),
        "source": source,
        "meta": rec.meta,
    }


# ----------------------------------------------------------------------------------------
# TorchScript


def export_torchscript(rec, path: str, max_lag: int = 100, meta: dict | None = None) -> str:
    """Script the decoder of ``rec`` and write it (atomically) with the metadata embedded."""
    rec = as_recogniser(rec)
    dec = rec.decoder(max_lag=max_lag).eval()
    sm = torch.jit.script(dec)
    meta = stamp_metadata({**(meta or metadata(rec, dec)), "module_sha256": module_digest(sm)})
    extra = {META_NAME: json.dumps(meta, indent=1, allow_nan=False)}
    atomic_write(str(path), lambda tmp: sm.save(tmp, _extra_files=extra))
    return str(path)


# ----------------------------------------------------------------------------------------
# ONNX window step


class _Steps(nn.Module):
    """The pipeline's steps without its extra state (tracing cannot hold a dict in a state_dict)."""

    def __init__(self, pipeline: nn.Module) -> None:
        super().__init__()
        self.steps = copy.deepcopy(pipeline.steps)

    def forward(self, x: Tensor) -> Tensor:
        for step in self.steps:
            x = step(x)
        return x


class OnnxWindowStep(nn.Module):
    """The fixed-window step (traced for ONNX): features of the window (with ``context``, the
    previous raw frames), emission densities, and ``W`` max-plus frames; frames at
    ``w >= n_valid`` leave the chart unchanged (a short last window)."""

    def __init__(self, dec: StreamingDecoder, window: int) -> None:
        super().__init__()
        object.__setattr__(self, "dec", dec)  # not a submodule: its tensors trace as constants
        self.pipe = _Steps(dec.pipeline)
        self.window = int(window)

    def forward(self, frames: Tensor, context: Tensor, chart: Tensor, n_valid: Tensor):
        C = self.dec.context_rows
        x = torch.cat([context, frames], 0)
        obs = self.dec.log_obs(self.pipe(x)[C:])
        charts, bps = [], []
        for w in range(self.window):
            new, bp = self.dec.step(chart, obs[w])
            chart = torch.where(n_valid > w, new, chart)
            charts.append(chart)
            bps.append(bp)
        ctx = x.index_select(0, n_valid + torch.arange(C))
        return torch.stack(charts), torch.stack(bps), ctx


def export_onnx(rec, path: str, window: int = 10, max_lag: int = 100, opset: int = 17) -> dict[str, Any]:
    """Write the window step as ONNX (legacy TorchScript-based exporter, ``dynamo=False``);
    returns the host tables the detector needs (go into the metadata)."""
    if not isinstance(window, int) or isinstance(window, bool) or window < 1:
        raise ValueError(f"window: expected a positive integer, got {window!r}")
    rec = as_recogniser(rec)
    dec = rec.decoder(max_lag=max_lag).eval()
    step = OnnxWindowStep(dec, window).eval()
    C, D = dec.context_rows, dec.n_inputs
    args = (torch.zeros(window, D), torch.zeros(C, D), dec.init_chart.clone(), torch.tensor([window], dtype=torch.long))

    def write(tmp: str) -> None:
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(
                step,
                args,
                tmp,
                input_names=["frames", "context", "chart", "n_valid"],
                output_names=["charts", "backptr", "context_out"],
                opset_version=opset,
                dynamo=False,
                do_constant_folding=True,
            )

    with torch.no_grad():
        atomic_write(str(path), write)
    return {
        "window": window,
        "opset": opset,
        "exporter": "torch.onnx.export(dynamo=False)",
        "start_pair": int(dec.init_chart.argmax()),
        "pair_label": dec.pair_label.tolist(),
        "pair_start": dec.pair_start.nonzero().reshape(-1).tolist(),
        "end_weights": [None if not math.isfinite(v) else v for v in dec.end_w.tolist()],
    }


# ----------------------------------------------------------------------------------------
# all artefacts


ONNX_PACKAGES = ("onnx",)  # what writing the ONNX step needs (the ``deploy`` extra); onnxruntime runs it


def export(
    rec,
    out_dir: str,
    name: str = "detector",
    max_lag: int = 100,
    onnx_window: int | None = 10,
    source: str | None = None,
) -> dict[str, str]:
    """Write ``<name>.pt``, ``<name>.onnx`` (when ``onnx_window``), ``detector_host.py`` and
    ``<name>.json`` (files mode 0644) into ``out_dir``; returns their paths by kind.

    The optional packages are checked first (``onnx_window`` without ``onnx``: a ``ValueError``
    before any work). Every file is written into a temporary folder beside ``out_dir`` and moved
    in only when all are complete: a new ``out_dir`` appears whole by one rename, an existing one
    gets each file replaced by a rename; a failure leaves ``out_dir`` as it was."""
    rec = as_recogniser(rec)
    if not isinstance(name, str) or not name or os.sep in name or name.startswith("."):
        raise ValueError(f"name: expected a plain file stem, got {name!r}")
    if onnx_window:
        missing = missing_packages(ONNX_PACKAGES)
        if missing:
            raise ValueError(
                f"onnx_window: writing the ONNX window step needs {', '.join(missing)} (pip install "
                f"'hmm2torch[deploy]'); onnx_window=None writes the TorchScript artefact only"
            )
    out_dir = os.path.abspath(os.fspath(out_dir))
    parent = os.path.dirname(out_dir)
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=f".tmp-{os.path.basename(out_dir)}-", dir=parent)
    try:
        names = _write_artefacts(rec, tmp, name, max_lag, onnx_window, source)
        if not os.path.exists(out_dir):
            os.chmod(tmp, 0o755)
            os.rename(tmp, out_dir)
        else:
            for kind in names:
                os.replace(os.path.join(tmp, names[kind]), os.path.join(out_dir, names[kind]))
    finally:
        if os.path.exists(tmp):
            shutil.rmtree(tmp, ignore_errors=True)
    return {kind: os.path.join(out_dir, f) for kind, f in names.items()}


def _write_artefacts(rec, out_dir: str, name: str, max_lag: int, onnx_window, source) -> dict[str, str]:
    """Every artefact file in ``out_dir`` (a fresh folder); returns their file names by kind."""
    dec = rec.decoder(max_lag=max_lag)
    meta = metadata(rec, dec, source)
    paths = {"torchscript": os.path.join(out_dir, f"{name}.pt")}
    export_torchscript(rec, paths["torchscript"], max_lag=max_lag, meta=meta)
    files = {"torchscript": {"path": f"{name}.pt", "sha256": sha256(paths["torchscript"])}}
    if onnx_window:
        paths["onnx"] = os.path.join(out_dir, f"{name}.onnx")
        meta["onnx"] = export_onnx(rec, paths["onnx"], window=onnx_window, max_lag=max_lag)
        files["onnx"] = {"path": f"{name}.onnx", "sha256": sha256(paths["onnx"])}
    paths["host"] = os.path.join(out_dir, HOST_NAME)
    atomic_write(paths["host"], lambda tmp: shutil.copyfile(host.__file__, tmp))
    files["host"] = {"path": HOST_NAME, "sha256": sha256(paths["host"])}
    meta["files"] = files
    paths["metadata"] = os.path.join(out_dir, f"{name}.json")

    stamped = stamp_metadata(meta)

    def write(tmp: str) -> None:
        with open(tmp, "w") as f:
            json.dump(stamped, f, indent=1, allow_nan=False)

    atomic_write(paths["metadata"], write)
    return {kind: os.path.basename(p) for kind, p in paths.items()}
