"""Export a recogniser: TorchScript module, ONNX window step, metadata; loading with checks.

Artefacts of ``export(rec, out_dir, name)``:

* ``<name>.pt``: TorchScript :class:`~hmm2torch.deploy.streaming.StreamingDecoder` (features,
  emissions, compiled network, label names): ``m(frames (T, D))`` -> labels, states, score,
  segments; ``m.push(frames)`` / ``m.flush()`` / ``m.reset()`` for online detection. It needs
  only ``torch`` (``torch.jit.load``); the metadata is embedded as ``extra/metadata.json``.
* ``<name>.onnx`` (optional): the per-window step with a fixed window of ``W`` frames,
  inputs ``frames (W, D) f32, context (C, D) f32, chart (P,) f64, n_valid (1,) i64`` ->
  ``charts (W, P) f64, backptr (W, P) i64, context_out (C, D) f32``; the partial traceback
  runs on the host (:class:`OnnxDetector`, numpy + onnxruntime only).
* ``<name>.json``: metadata (sensors and order, units, labels, frame rate, versions, network
  sizes, the host tables of the ONNX step, and the SHA-256 of each file).
"""
from __future__ import annotations

import copy
import hashlib
import json
import math
import os
import platform
import tempfile
from typing import Any, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from .bridge import Recogniser, as_recogniser
from .streaming import Feature, StreamingDecoder

ARTEFACT_FORMAT = "hmm2torch-detector"
ARTEFACT_VERSION = 1
META_NAME = "metadata.json"
NEG_INF = float("-inf")


# ----------------------------------------------------------------------------------------
# helpers


def _atomic_write(path: str, write) -> None:
    d = os.path.dirname(os.path.abspath(path)) or "."
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=os.path.basename(path), dir=d)
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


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
        "format": ARTEFACT_FORMAT, "format_version": ARTEFACT_VERSION,
        "sensors": [{"name": s["name"], "unit": s.get("unit", "")} for s in rec.sensors],
        "sensor_names": [s["name"] for s in rec.sensors],
        "units": [s.get("unit", "") for s in rec.sensors],
        "n_inputs": rec.n_inputs,
        "label_names": list(rec.label_names),
        "frame_period_s": fp, "frame_rate_hz": (1.0 / fp) if fp else None,
        "frame_spacing_m": rec.frame_spacing, "track": rec.track,
        "features": rec.pipeline.config(),
        "network": {"n_states": rec.network.n_states, "n_pairs": rec.network.structure.n_pairs,
                    "n_triples": rec.network.structure.n_triples, "n_aug_pairs": dec.n_pairs,
                    "max_in_degree": int(dec.pred.shape[1]), "end": rec.network.end},
        "streaming": {"max_lag": dec.max_lag, "context_rows": dec.context_rows},
        "versions": _versions(), "source": source, "meta": rec.meta,
    }


# ----------------------------------------------------------------------------------------
# TorchScript


def script_decoder(rec, max_lag: int = 100) -> torch.jit.ScriptModule:
    dec = as_recogniser(rec).decoder(max_lag=max_lag)
    return torch.jit.script(dec.eval())


def export_torchscript(rec, path: str, max_lag: int = 100, meta: dict | None = None) -> str:
    """Script the decoder of ``rec`` and write it (atomically) with the metadata embedded."""
    rec = as_recogniser(rec)
    dec = rec.decoder(max_lag=max_lag).eval()
    sm = torch.jit.script(dec)
    meta = meta or metadata(rec, dec)
    extra = {META_NAME: json.dumps(meta, indent=1)}
    _atomic_write(str(path), lambda tmp: sm.save(tmp, _extra_files=extra))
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
        object.__setattr__(self, "dec", dec)   # not a submodule: its tensors trace as constants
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
    args = (torch.zeros(window, D), torch.zeros(C, D), dec.init_chart.clone(),
            torch.tensor([window], dtype=torch.long))

    def write(tmp: str) -> None:
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(step, args, tmp, input_names=["frames", "context", "chart", "n_valid"],
                              output_names=["charts", "backptr", "context_out"], opset_version=opset,
                              dynamo=False, do_constant_folding=True)
    with torch.no_grad():
        _atomic_write(str(path), write)
    return {"window": window, "opset": opset, "exporter": "torch.onnx.export(dynamo=False)",
            "start_pair": int(dec.init_chart.argmax()), "pair_label": dec.pair_label.tolist(),
            "pair_start": dec.pair_start.nonzero().reshape(-1).tolist(),
            "end_weights": [None if not math.isfinite(v) else v for v in dec.end_w.tolist()]}


# ----------------------------------------------------------------------------------------
# all artefacts


def export(rec, out_dir: str, name: str = "detector", max_lag: int = 100, onnx_window: int | None = 10,
           source: str | None = None) -> dict[str, str]:
    """Write ``<name>.pt``, ``<name>.onnx`` (when ``onnx_window``) and ``<name>.json``."""
    rec = as_recogniser(rec)
    if not isinstance(name, str) or not name or os.sep in name:
        raise ValueError(f"name: expected a plain file stem, got {name!r}")
    os.makedirs(out_dir, exist_ok=True)
    dec = rec.decoder(max_lag=max_lag)
    meta = metadata(rec, dec, source)
    paths = {"torchscript": os.path.join(out_dir, f"{name}.pt")}
    export_torchscript(rec, paths["torchscript"], max_lag=max_lag, meta=meta)
    files = {"torchscript": {"path": f"{name}.pt", "sha256": sha256(paths["torchscript"])}}
    if onnx_window:
        paths["onnx"] = os.path.join(out_dir, f"{name}.onnx")
        meta["onnx"] = export_onnx(rec, paths["onnx"], window=onnx_window, max_lag=max_lag)
        files["onnx"] = {"path": f"{name}.onnx", "sha256": sha256(paths["onnx"])}
    meta["files"] = files
    paths["metadata"] = os.path.join(out_dir, f"{name}.json")

    def write(tmp: str) -> None:
        with open(tmp, "w") as f:
            json.dump(meta, f, indent=1)
    _atomic_write(paths["metadata"], write)
    return paths


# ----------------------------------------------------------------------------------------
# loading with validation


def _check_meta(meta: Any, source: str) -> dict[str, Any]:
    if not isinstance(meta, dict) or meta.get("format") != ARTEFACT_FORMAT:
        raise ValueError(f"{source}: not a {ARTEFACT_FORMAT} artefact (no or wrong 'format' in the metadata)")
    if meta.get("format_version") != ARTEFACT_VERSION:
        raise ValueError(f"{source}: artefact format version {meta.get('format_version')!r}, this code "
                         f"reads version {ARTEFACT_VERSION} (re-export it)")
    for key in ("sensor_names", "n_inputs", "label_names"):
        if key not in meta:
            raise ValueError(f"{source}: metadata lacks {key!r}")
    for key in ("sensor_names", "label_names"):
        v = meta[key]
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
            raise ValueError(f"{source}: metadata {key!r} must be a list of strings")
    n = meta["n_inputs"]
    if isinstance(n, bool) or not isinstance(n, int) or n != len(meta["sensor_names"]):
        raise ValueError(f"{source}: metadata 'n_inputs' must be the number of sensors "
                         f"({len(meta['sensor_names'])}), got {n!r}")
    return meta


def _file_entry(meta: dict, kind: str, source: str) -> dict[str, str] | None:
    """The ``files[kind]`` entry of the metadata (``{"path": file name beside it, "sha256": hex}``),
    None when absent; a ``ValueError`` naming ``source`` when it is malformed."""
    files = meta.get("files", {})
    if not isinstance(files, dict):
        raise ValueError(f"{source}: metadata 'files' must be an object, got {type(files).__name__}")
    f = files.get(kind)
    if f is None:
        return None
    if not isinstance(f, dict) or not isinstance(f.get("path"), str) or not isinstance(f.get("sha256"), str):
        raise ValueError(f"{source}: metadata files[{kind!r}] must be an object with string 'path' and 'sha256'")
    name = f["path"]
    if not name or os.path.isabs(name) or os.path.normpath(name).startswith("..") or "/" in name or "\\" in name:
        raise ValueError(f"{source}: metadata files[{kind!r}] path {name!r} is not a file name beside the metadata")
    return f


def _check_sensors(meta: dict, source: str, sensors: Sequence[str] | None, n_inputs: int | None) -> None:
    if n_inputs is not None and int(n_inputs) != int(meta["n_inputs"]):
        raise ValueError(f"{source}: the artefact expects {meta['n_inputs']} sensors "
                         f"{meta['sensor_names']}, the data has {n_inputs}")
    if sensors is not None and list(sensors) != list(meta["sensor_names"]):
        raise ValueError(f"{source}: the artefact expects sensors {meta['sensor_names']} in this order, "
                         f"the data has {list(sensors)}")


def read_metadata(path: str) -> dict[str, Any]:
    """The metadata of an artefact: a ``.json`` file or the metadata embedded in a ``.pt``."""
    path = str(path)
    if not os.path.isfile(path):
        raise ValueError(f"artefact: no file {path!r}")
    if path.endswith(".json"):
        try:
            with open(path) as f:
                meta = json.load(f)
        except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ValueError(f"{path}: corrupt metadata file ({type(e).__name__}: {e})") from e
        return _check_meta(meta, path)
    return load_torchscript(path)[1]


def load_torchscript(path: str, sensors: Sequence[str] | None = None, n_inputs: int | None = None,
                     expect_sha256: str | None = None):
    """``(module, metadata)`` of a ``.pt`` artefact (or of the ``.pt`` a ``.json`` names).
    Corrupt files, other format versions and mismatched sensors raise ``ValueError``."""
    path = str(path)
    if path.endswith(".json"):
        meta = read_metadata(path)
        f = _file_entry(meta, "torchscript", path)
        if not f:
            raise ValueError(f"{path}: the metadata names no TorchScript file")
        pt = os.path.join(os.path.dirname(os.path.abspath(path)), f["path"])
        _check_sensors(meta, path, sensors, n_inputs)
        return load_torchscript(pt, sensors, n_inputs, expect_sha256=f["sha256"])
    if not os.path.isfile(path):
        raise ValueError(f"artefact: no file {path!r}")
    if expect_sha256 is not None and sha256(path) != expect_sha256:
        raise ValueError(f"{path}: its SHA-256 does not match the metadata (corrupt, or the metadata "
                         "belongs to another export)")
    extra = {META_NAME: ""}
    try:
        module = torch.jit.load(path, map_location="cpu", _extra_files=extra)
    except Exception as e:  # noqa: BLE001 - torch raises RuntimeError/ValueError/zip errors
        raise ValueError(f"{path}: corrupt or not a TorchScript artefact ({type(e).__name__}: "
                         f"{str(e).splitlines()[0] if str(e) else ''})") from e
    try:
        meta = json.loads(extra[META_NAME] or "null")
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: corrupt embedded metadata ({e})") from e
    meta = _check_meta(meta, path)
    if int(module.n_inputs) != int(meta["n_inputs"]) or list(module.label_names) != list(meta["label_names"]):
        raise ValueError(f"{path}: the module and its embedded metadata disagree (sensors or labels)")
    _check_sensors(meta, path, sensors, n_inputs)
    return module, meta


# ----------------------------------------------------------------------------------------
# onnxruntime detector (numpy + onnxruntime only at run time)


class OnnxDetector:
    """Online detector on the ONNX window step: frames are buffered into windows of ``W``;
    the partial traceback (ancestor matrix, commits, fixed-lag fallback) runs in numpy.
    Same ``push`` / ``flush`` / ``reset`` calls as :class:`~hmm2torch.deploy.streaming.Detector`.
    With ``W > 1`` a forced (lag-exhausted) decision prunes the chart at the next window."""

    def __init__(self, metadata_path: str, sensors: Sequence[str] | None = None,
                 n_inputs: int | None = None, max_lag: int | None = None, threads: int | None = None) -> None:
        try:
            import onnxruntime as ort
        except ImportError as e:  # pragma: no cover - optional extra
            raise ValueError("runtime: onnxruntime is not installed (pip install hmm2torch[deploy])") from e
        meta = read_metadata(metadata_path)
        f = _file_entry(meta, "onnx", str(metadata_path))
        if not f or "onnx" not in meta:
            raise ValueError(f"{metadata_path}: the metadata names no ONNX file (export with onnx.window)")
        _check_sensors(meta, metadata_path, sensors, n_inputs)
        path = os.path.join(os.path.dirname(os.path.abspath(metadata_path)), f["path"])
        if not os.path.isfile(path):
            raise ValueError(f"artefact: no file {path!r}")
        if sha256(path) != f["sha256"]:
            raise ValueError(f"{path}: its SHA-256 does not match the metadata (corrupt, or another export)")
        opts = ort.SessionOptions()
        if threads:
            opts.intra_op_num_threads = int(threads)
        try:
            self.session = ort.InferenceSession(path, sess_options=opts, providers=["CPUExecutionProvider"])
        except Exception as e:  # noqa: BLE001
            raise ValueError(f"{path}: onnxruntime cannot load it ({type(e).__name__}: {e})") from e
        self.meta = meta
        try:
            o = meta["onnx"]
            self.window = int(o["window"])
            self.label_names = list(meta["label_names"])
            self.pair_label = np.asarray(o["pair_label"], dtype=np.int64).reshape(-1)
            self.pair_start = np.zeros(self.pair_label.shape[0], dtype=bool)
            self.pair_start[np.asarray(o.get("pair_start", []), dtype=np.int64)] = True
            self.end_w = np.asarray([NEG_INF if v is None else v for v in o["end_weights"]], dtype=np.float64)
            self.n_pairs = self.pair_label.shape[0]
            self.start_pair = int(o["start_pair"])
            self.context_rows = int(meta["streaming"]["context_rows"])
            self.n_inputs = int(meta["n_inputs"])
            self.max_lag = int(max_lag if max_lag is not None else meta["streaming"]["max_lag"])
        except KeyError as e:
            raise ValueError(f"{metadata_path}: metadata lacks {e.args[0]!r} (re-export it)") from None
        except (TypeError, ValueError, IndexError, AttributeError) as e:
            raise ValueError(f"{metadata_path}: malformed ONNX tables in the metadata ({e})") from None
        if self.end_w.shape != (self.n_pairs,) or not 0 <= self.start_pair < self.n_pairs:
            raise ValueError(f"{metadata_path}: malformed ONNX tables in the metadata (sizes disagree)")
        self.last_score = NEG_INF
        if self.max_lag < 1:
            raise ValueError(f"max_lag: expected a positive integer, got {max_lag!r}")
        self.reset()

    def reset(self) -> None:
        self.chart = np.full(self.n_pairs, NEG_INF)
        self.chart[self.start_pair] = 0.0
        self.anc = np.zeros((self.n_pairs, 0), dtype=np.int64)
        self.pruned = np.zeros(self.n_pairs, dtype=bool)
        self.context = np.zeros((self.context_rows, self.n_inputs), dtype=np.float32)
        self.buffer: list[np.ndarray] = []
        self.t = self.committed = self.seg_start = self.n_forced = 0
        self.cur_label = -1

    def score(self) -> float:
        return self.last_score

    def _name(self, lab: int) -> str:
        return self.label_names[lab] if lab >= 0 else "<none>"

    def _commit(self, pairs: np.ndarray, now: int, events: list) -> None:
        for p in pairs.tolist():
            lab = int(self.pair_label[p])
            if self.cur_label < 0:
                self.cur_label, self.seg_start = lab, self.committed
            elif lab != self.cur_label or self.pair_start[p]:
                events.append(Feature(self._name(self.cur_label), self.seg_start, self.committed, now))
                self.cur_label, self.seg_start = lab, self.committed
            self.committed += 1

    def _run_window(self, frames: np.ndarray, events: list) -> None:
        n = frames.shape[0]
        W = self.window
        if self.t == 0:
            self.context = np.repeat(frames[:1], self.context_rows, 0)
            self.n_forced = 0
        padded = np.zeros((W, self.n_inputs), dtype=np.float32)
        padded[:n] = frames
        chart = np.where(self.pruned, NEG_INF, self.chart)
        self.pruned[:] = False
        charts, bps, ctx = self.session.run(None, {"frames": padded, "context": self.context, "chart": chart,
                                                    "n_valid": np.array([n], dtype=np.int64)})
        self.context = ctx
        ident = np.arange(self.n_pairs)[:, None]
        for w in range(n):
            bp, ch = bps[w], charts[w]
            self.anc = np.concatenate([self.anc[bp], ident], 1)
            self.pruned = self.pruned[bp]
            now = self.t
            self.t += 1
            alive = np.isfinite(ch) & ~self.pruned
            surv = np.flatnonzero(alive)
            if surv.size:
                rows = self.anc[surv]
                agree = (rows == rows[:1]).all(0)
                k = int(np.cumprod(agree).sum())
                if k:
                    self._commit(rows[0, :k], now, events)
                    self.anc = self.anc[:, k:]
            if self.anc.shape[1] > self.max_lag:
                best = int(np.argmax(np.where(self.pruned, NEG_INF, ch)))
                keep = self.anc[best, 0]
                self._commit(np.array([keep]), now, events)
                self.pruned |= self.anc[:, 0] != keep
                self.anc = self.anc[:, 1:]
                self.n_forced += 1
            self.chart = ch

    def push(self, frames) -> list[Feature]:
        x = np.asarray(frames, dtype=np.float32)
        if x.ndim == 1:
            x = x[None]
        if x.ndim != 2 or x.shape[1] != self.n_inputs:
            raise ValueError(f"frames: expected shape (F, {self.n_inputs}), got {x.shape}")
        events: list[Feature] = []
        self.buffer.extend(x)
        W = self.window
        while len(self.buffer) >= W:
            block, self.buffer = np.stack(self.buffer[:W]), self.buffer[W:]
            self._run_window(block, events)
        return events

    def flush(self) -> list[Feature]:
        events: list[Feature] = []
        if self.buffer:
            block, self.buffer = np.stack(self.buffer), []
            self._run_window(block, events)
        if self.t == 0:
            return events
        chart = np.where(self.pruned, NEG_INF, self.chart)
        final = chart + self.end_w
        if not np.isfinite(final.max()):
            final = chart
        best = int(np.argmax(final))
        self.last_score = float(final[best])
        self._commit(self.anc[best], self.t - 1, events)
        if self.committed > self.seg_start:
            events.append(Feature(self._name(self.cur_label), self.seg_start, self.committed, self.t - 1))
        forced = self.n_forced
        self.reset()
        self.n_forced = forced
        return events

    def run(self, frames, chunk: int = 1) -> list[Feature]:
        x = np.asarray(frames, dtype=np.float32)
        self.reset()
        out: list[Feature] = []
        for s in range(0, x.shape[0], chunk):
            out += self.push(x[s:s + chunk])
        return out + self.flush()


def load_detector(path: str, runtime: str = "torchscript", sensors: Sequence[str] | None = None,
                  n_inputs: int | None = None, max_lag: int | None = None, threads: int | None = None):
    """A detector (``push`` / ``flush``) from an artefact: ``runtime`` torchscript or onnx
    (``threads``: onnxruntime intra-op threads)."""
    from .streaming import Detector
    if runtime == "torchscript":
        module, meta = load_torchscript(path, sensors, n_inputs)
        if max_lag is not None:
            module.max_lag = int(max_lag)
        det = Detector(module)
        det.meta = meta
        return det
    if runtime == "onnx":
        if not str(path).endswith(".json"):
            path = os.path.splitext(str(path))[0] + ".json"
        return OnnxDetector(path, sensors, n_inputs, max_lag, threads)
    raise ValueError(f"runtime: unknown {runtime!r} (use 'torchscript' or 'onnx')")
