"""Online detection host of an exported detector: artefact checks and the partial traceback.

This file is self-contained: it imports only the standard library and numpy at import time
(onnxruntime or torch only inside the runtime that needs them), and it has no imports from
hmm2torch. ``hmm2torch.deploy.export.export`` copies it beside the artefacts as
``detector_host.py``, so a machine with numpy + onnxruntime alone runs the ONNX artefact::

    from detector_host import load_detector
    det = load_detector("detector.json", runtime="onnx")
    for frame in frames:                 # (D,) raw sensor values, in the metadata's sensor order
        for feature in det.push(frame):
            print(feature)
    det.flush()

Both runtimes (the ONNX window step and the TorchScript ``StreamingDecoder``) compute the
max-plus charts and back-pointers of a block of frames; the online decision is made here, once
for both (:class:`OnlineTraceback`): an ancestor matrix ``anc (P', W)`` holds, for every pair
alive at the newest frame, the pair its best path went through at each of the ``W`` undecided
frames. The leading frames on which every surviving path agrees are final and committed at
once; a feature (a run of equal labels, or a new segment where ``pair_start`` says so) is
emitted when its last frame and the first frame after it are committed. When the paths have not
merged after ``max_lag`` frames, the oldest frame is forced to the current best path and the
pairs that disagree with it are pruned (the only case where online results can differ from
offline decoding); the rest of a block after a forced frame is stepped again from the pruned
chart, so results do not depend on the block size.
"""

from __future__ import annotations

import hashlib
import json
import os
from typing import Any, Callable, Iterable, NamedTuple, Sequence

import numpy as np

ARTEFACT_FORMAT = "hmm2torch-detector"
ARTEFACT_VERSION = 1
META_NAME = "metadata.json"
NEG_INF = float("-inf")
MISSING_POLICIES = ("error", "marginalise")

__all__ = [
    "ARTEFACT_FORMAT",
    "ARTEFACT_VERSION",
    "MISSING_POLICIES",
    "Feature",
    "HostTables",
    "ModuleDetector",
    "OddsAlarm",
    "OnlineDetector",
    "OnlineTraceback",
    "OnnxDetector",
    "check_frames",
    "check_metadata",
    "check_missing",
    "load_detector",
    "load_torchscript",
    "read_metadata",
    "sha256",
]


class Feature(NamedTuple):
    """A detected feature: ``label`` over frames ``[start, end)``, emitted when frame
    ``emitted_at`` arrived. ``latency`` = frames received after its last frame (>= 1)."""

    label: str
    start: int
    end: int
    emitted_at: int

    @property
    def latency(self) -> int:
        return self.emitted_at - self.end + 1


# ----------------------------------------------------------------------------------------
# input frames


def check_missing(missing: Any, key: str = "missing") -> str:
    """``missing`` when it is one of :data:`MISSING_POLICIES`, else a ``ValueError`` naming ``key``."""
    if not isinstance(missing, str) or missing not in MISSING_POLICIES:
        raise ValueError(f"{key}: expected one of {list(MISSING_POLICIES)}, got {missing!r}")
    return missing


def check_frames(
    frames: Any,
    n_inputs: int,
    sensor_names: Sequence[str] | None = None,
    first: int = 0,
    allow_single: bool = True,
    missing: str = "error",
) -> np.ndarray:
    """Raw frames as a C-contiguous float32 array (F, n_inputs) (a single frame (n_inputs,) when
    ``allow_single``); a ``ValueError`` naming the frame (``first`` + its row: frames counted in
    the run) and the sensor of the first reading that is not a finite real number (NaN, a
    missing reading, unless ``missing="marginalise"``; inf; beyond float32, under both
    policies), and for complex, non-numeric or misshapen input."""
    check_missing(missing)
    if hasattr(frames, "detach") and hasattr(frames, "is_complex"):  # a torch tensor, on any device
        if frames.is_complex():
            raise ValueError("frames: complex values (expected real sensor readings)")
        frames = frames.detach().cpu()
        if not frames.is_floating_point() or frames.element_size() < 4:  # bool / ints / half: via float32
            frames = frames.float()
    try:
        if np.iscomplexobj(frames):
            raise ValueError("frames: complex values (expected real sensor readings)")
    except (TypeError, RuntimeError) as e:
        raise ValueError(f"frames: not an array of numbers ({type(e).__name__}: {str(e).splitlines()[0]})") from None
    try:
        x64 = np.asarray(frames, dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as e:
        raise ValueError(f"frames: not an array of numbers ({type(e).__name__}: {str(e).splitlines()[0]})") from None
    if x64.ndim == 1 and allow_single:
        x64 = x64[None]
    if x64.ndim != 2 or x64.shape[1] != n_inputs:
        single = f" or ({n_inputs},)" if allow_single else ""
        raise ValueError(f"frames: expected shape (F, {n_inputs}){single}, got {np.shape(frames)}")
    with np.errstate(over="ignore", invalid="ignore"):
        x = np.ascontiguousarray(x64, dtype=np.float32)
    ok = np.isfinite(x)
    if missing == "marginalise":
        ok |= np.isnan(x64)
    if not ok.all():
        r, c = (int(v[0]) for v in np.nonzero(~ok))
        name = sensor_names[c] if sensor_names is not None and c < len(sensor_names) else f"column {c}"
        v = float(x64[r, c])
        what = (
            "NaN (a missing reading)"
            if np.isnan(v)
            else f"{v!r} is not finite"
            if not np.isfinite(v)
            else f"{v!r} is beyond the float32 range"
        )
        raise ValueError(f"frames: frame {first + r}, sensor {name!r}: {what}")
    return x


# ----------------------------------------------------------------------------------------
# artefact files and metadata


MAX_JSON_DEPTH = 64  # deepest nesting accepted in metadata (an export nests at most 5 deep)
CHECKSUM_KEY = "checksum"


def _json_depth(text: str) -> int:
    depth = deepest = 0
    in_string = escaped = False
    for ch in text:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif ch in "]}":
            depth -= 1
    return deepest


def parse_metadata(text: str, source: str) -> Any:
    """The JSON metadata text; a ``ValueError`` naming ``source`` for invalid JSON, nesting
    deeper than ``MAX_JSON_DEPTH``, NaN / Infinity literals or integers too long to convert."""
    depth = _json_depth(text)
    if depth > MAX_JSON_DEPTH:
        raise ValueError(f"{source}: metadata JSON nested {depth} levels deep (at most {MAX_JSON_DEPTH})")

    def no_constant(name: str) -> Any:
        raise ValueError(f"{name} is not a JSON number")

    try:
        return json.loads(text, parse_constant=no_constant)
    except (ValueError, RecursionError) as e:  # JSONDecodeError is a ValueError
        raise ValueError(f"{source}: corrupt metadata ({type(e).__name__}: {str(e).splitlines()[0]})") from None


def metadata_digest(meta: dict) -> str:
    """SHA-256 of the metadata without its ``checksum`` entry (canonical JSON: sorted keys)."""
    body = {k: v for k, v in meta.items() if k != CHECKSUM_KEY}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def stamp_metadata(meta: dict) -> dict:
    """``meta`` with its ``checksum`` entry ({"algorithm": "sha256", "digest": hex}) set."""
    out = {k: v for k, v in meta.items() if k != CHECKSUM_KEY}
    out[CHECKSUM_KEY] = {"algorithm": "sha256", "digest": metadata_digest(out)}
    return out


def module_digest(module) -> str:
    """SHA-256 of a module's tensors (state dict: names, dtypes, shapes and bytes, sorted by
    name); needs torch."""
    import torch

    h = hashlib.sha256()
    for name, t in sorted(module.state_dict().items()):
        t = t.detach().cpu().contiguous().reshape(-1)
        if t.dtype == torch.bool:
            t = t.to(torch.uint8)
        h.update(f"{name}|{t.dtype}|{tuple(module.state_dict()[name].shape)}|".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def check_metadata(meta: Any, source: str) -> dict[str, Any]:
    """``meta`` when it is this format's metadata (format, version, sensors, labels), else a
    ``ValueError`` naming ``source``."""
    if not isinstance(meta, dict) or meta.get("format") != ARTEFACT_FORMAT:
        raise ValueError(f"{source}: not a {ARTEFACT_FORMAT} artefact (no or wrong 'format' in the metadata)")
    if meta.get("format_version") != ARTEFACT_VERSION:
        raise ValueError(
            f"{source}: artefact format version {meta.get('format_version')!r}, this code "
            f"reads version {ARTEFACT_VERSION} (re-export it)"
        )
    for key in ("sensor_names", "n_inputs", "label_names"):
        if key not in meta:
            raise ValueError(f"{source}: metadata lacks {key!r}")
    for key in ("sensor_names", "label_names"):
        v = meta[key]
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
            raise ValueError(f"{source}: metadata {key!r} must be a list of strings")
    n = meta["n_inputs"]
    if isinstance(n, bool) or not isinstance(n, int) or n != len(meta["sensor_names"]):
        raise ValueError(
            f"{source}: metadata 'n_inputs' must be the number of sensors ({len(meta['sensor_names'])}), got {n!r}"
        )
    if not meta["label_names"]:
        raise ValueError(f"{source}: metadata 'label_names' is empty")
    if CHECKSUM_KEY in meta:  # exports before checksums have none: checked field by field only
        c = meta[CHECKSUM_KEY]
        if not isinstance(c, dict) or c.get("algorithm") != "sha256" or not isinstance(c.get("digest"), str):
            raise ValueError(f"{source}: malformed metadata {CHECKSUM_KEY!r} entry")
        try:
            digest = metadata_digest(meta)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{source}: metadata cannot be checked ({e})") from None
        if digest != c["digest"]:
            raise ValueError(f"{source}: the metadata does not match its SHA-256 checksum (corrupt or edited)")
    st = meta.get("streaming")
    if st is not None:
        if not isinstance(st, dict):
            raise ValueError(f"{source}: metadata 'streaming' must be an object")
        for key in ("max_lag", "context_rows"):
            v = st.get(key)
            if isinstance(v, bool) or not isinstance(v, int) or v < (1 if key == "max_lag" else 0):
                raise ValueError(
                    f"{source}: metadata streaming.{key} must be a {'positive' if key == 'max_lag' else 'non-negative'} integer, got {v!r}"
                )
    return meta


def file_entry(meta: dict, kind: str, source: str) -> dict[str, str] | None:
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


def check_sensors(meta: dict, source: str, sensors: Sequence[str] | None, n_inputs: int | None) -> None:
    if n_inputs is not None and int(n_inputs) != int(meta["n_inputs"]):
        raise ValueError(
            f"{source}: the artefact expects {meta['n_inputs']} sensors {meta['sensor_names']}, the data has {n_inputs}"
        )
    if sensors is not None and list(sensors) != list(meta["sensor_names"]):
        raise ValueError(
            f"{source}: the artefact expects sensors {meta['sensor_names']} in this order, the data has {list(sensors)}"
        )


def read_metadata(path: str) -> dict[str, Any]:
    """The metadata of an artefact: a ``.json`` file or the metadata embedded in a ``.pt``
    (reading a ``.pt`` needs torch)."""
    path = str(path)
    if not os.path.isfile(path):
        raise ValueError(f"artefact: no file {path!r}")
    if path.endswith(".json"):
        try:
            with open(path, encoding="utf-8") as f:
                text = f.read()
        except (OSError, UnicodeDecodeError) as e:
            raise ValueError(f"{path}: corrupt metadata file ({type(e).__name__}: {e})") from None
        return check_metadata(parse_metadata(text, path), path)
    return load_torchscript(path)[1]


def _beside(meta_path: str, meta: dict, kind: str) -> str:
    """The checked path of the ``kind`` file a metadata file names (exists, SHA-256 matches)."""
    f = file_entry(meta, kind, meta_path)
    if not f:
        raise ValueError(f"{meta_path}: the metadata names no {kind} file")
    path = os.path.join(os.path.dirname(os.path.abspath(meta_path)), f["path"])
    if not os.path.isfile(path):
        raise ValueError(f"artefact: no file {path!r}")
    if sha256(path) != f["sha256"]:
        raise ValueError(
            f"{path}: its SHA-256 does not match the metadata (corrupt, or the metadata belongs to another export)"
        )
    return path


def check_archive(path: str) -> None:
    """A ``ValueError`` naming ``path`` unless it is a zip archive whose every member passes its
    CRC-32 check. Run before ``torch.jit.load``: some corrupt archives abort the process inside
    torch's own error reporting, which no ``except`` can catch."""
    import zipfile

    try:
        with zipfile.ZipFile(path) as zf:
            bad = zf.testzip()
    except Exception as e:  # noqa: BLE001 - zipfile raises BadZipFile / OSError / EOFError / zlib errors
        raise ValueError(f"{path}: corrupt or not a TorchScript artefact (not a readable zip archive: {e})") from None
    if bad is not None:
        raise ValueError(f"{path}: corrupt TorchScript artefact (member {bad!r} fails its CRC-32 check)")


def load_torchscript(path: str, sensors: Sequence[str] | None = None, n_inputs: int | None = None):
    """``(module, metadata)`` of a ``.pt`` artefact (or of the ``.pt`` a ``.json`` names; needs
    torch). Corrupt files, other format versions and mismatched sensors raise ``ValueError``."""
    import torch

    path = str(path)
    if path.endswith(".json"):
        meta = read_metadata(path)
        check_sensors(meta, path, sensors, n_inputs)
        return load_torchscript(_beside(path, meta, "torchscript"), sensors, n_inputs)
    if not os.path.isfile(path):
        raise ValueError(f"artefact: no file {path!r}")
    check_archive(path)
    extra = {META_NAME: ""}
    try:
        module = torch.jit.load(path, map_location="cpu", _extra_files=extra)
    except Exception as e:  # noqa: BLE001 - torch raises RuntimeError/ValueError/zip errors
        raise ValueError(
            f"{path}: corrupt or not a TorchScript artefact ({type(e).__name__}: "
            f"{str(e).splitlines()[0] if str(e) else ''})"
        ) from e
    raw = extra[META_NAME]
    if isinstance(raw, bytes):
        try:
            raw = raw.decode("utf-8")
        except UnicodeDecodeError as e:
            raise ValueError(f"{path}: corrupt embedded metadata (not UTF-8: {e})") from None
    meta = check_metadata(parse_metadata(raw or "null", f"{path} (embedded metadata)"), path)
    try:
        fits = (
            int(module.n_inputs) == int(meta["n_inputs"])
            and list(module.label_names) == list(meta["label_names"])
            and all(int(getattr(module, k)) == int(v) for k, v in (meta.get("streaming") or {}).items())
        )
        digest = module_digest(module) if "module_sha256" in meta else None
    except (AttributeError, RuntimeError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: not a detector module ({type(e).__name__}: {e})") from None
    if not fits:
        raise ValueError(f"{path}: the module and its embedded metadata disagree (sensors, labels or streaming)")
    if digest is not None and digest != meta["module_sha256"]:
        raise ValueError(f"{path}: the module's tensors do not match their SHA-256 checksum (corrupt or edited)")
    check_sensors(meta, path, sensors, n_inputs)
    return ScriptedDecoder(module, path), meta


class ScriptedDecoder:
    """A loaded TorchScript detector module (:func:`load_torchscript`). Calling it (``forward``)
    or its exported methods runs the scripted code; an error raised inside TorchScript (the
    module's own frame checks, an input it cannot take) comes back as a ``ValueError`` naming the
    artefact with the module's message, and inputs that are not tensors are converted first (a
    ``ValueError`` for what is not an array of real numbers). Attributes and buffers are the
    module's (``module``: the scripted module itself)."""

    CALLS = ("forward", "window", "features", "log_obs", "step", "check_frames")

    def __init__(self, module: Any, source: str) -> None:
        self.module = module
        self.source = source

    def __getattr__(self, name: str) -> Any:
        if name in ("module", "source"):  # not set yet (copy / unpickle)
            raise AttributeError(name)
        attr = getattr(self.module, name)
        if name in self.CALLS:
            return lambda *args: self._call(attr, args)
        return attr

    def __call__(self, *args: Any) -> Any:
        return self._call(self.module, args)

    def _call(self, fn: Any, args: tuple) -> Any:
        import torch

        tensors = []
        for a in args:
            if not isinstance(a, torch.Tensor):
                try:
                    a = np.asarray(a)
                    if a.dtype.kind not in "biufc":
                        raise TypeError(f"dtype {a.dtype}")
                    a = torch.from_numpy(np.ascontiguousarray(a))
                except (TypeError, ValueError, RuntimeError) as e:
                    raise ValueError(
                        f"frames: not an array of real numbers ({type(e).__name__}: {str(e).splitlines()[0]})"
                    ) from None
            tensors.append(a)
        try:
            with torch.no_grad():
                return fn(*tensors)
        except (torch.jit.Error, RuntimeError, ValueError, IndexError, TypeError) as e:
            raise ValueError(f"{self.source}: {_last_line(e).removeprefix('builtins.ValueError: ')}") from None


# ----------------------------------------------------------------------------------------
# the partial traceback


class HostTables(NamedTuple):
    """What the host needs of a compiled network (P' augmented pairs): pair_label (P',) int64
    (label index of the pair's second state, -1 for the pre-start pair), pair_start (P',) bool
    (the pair's second frame starts a new segment), end_w (P',) float64 end log-weights,
    start_chart (P',) float64 (0 at the pre-start pair, -inf elsewhere), label_names,
    n_inputs (raw sensors per frame), context_rows (raw frames of history the features need)."""

    pair_label: np.ndarray
    pair_start: np.ndarray
    end_w: np.ndarray
    start_chart: np.ndarray
    label_names: list
    n_inputs: int
    context_rows: int


class OnlineTraceback:
    """Commit and fixed-lag logic over the charts and back-pointers of consecutive frames
    (see the module docstring); ``advance`` once per frame, ``finish`` at the end of a run."""

    def __init__(
        self, pair_label: np.ndarray, pair_start: np.ndarray, label_names: Sequence[str], max_lag: int
    ) -> None:
        if not isinstance(max_lag, (int, np.integer)) or isinstance(max_lag, bool) or max_lag < 1:
            raise ValueError(f"max_lag: expected a positive integer, got {max_lag!r}")
        self.pair_label = np.asarray(pair_label, dtype=np.int64).reshape(-1)
        self.pair_start = np.asarray(pair_start, dtype=bool).reshape(-1)
        if self.pair_start.shape != self.pair_label.shape:
            raise ValueError("pair_start: expected one entry per pair of pair_label")
        if self.pair_label.max(initial=-1) >= len(label_names):
            raise ValueError("pair_label: a label index is out of range of label_names")
        self.label_names = [str(n) for n in label_names]
        self.max_lag = int(max_lag)
        self.ident = np.arange(self.pair_label.shape[0], dtype=np.int64)[:, None]
        self.reset()

    def reset(self) -> None:
        self.anc = np.zeros((self.pair_label.shape[0], 0), dtype=np.int64)
        self.t = self.committed = self.seg_start = self.n_forced = 0
        self.cur_label = -1

    def _name(self, label: int) -> str:
        return self.label_names[label] if label >= 0 else "<none>"

    def _commit(self, pairs: np.ndarray, now: int, events: list) -> None:
        for p in pairs.tolist():
            lab = int(self.pair_label[p])
            if self.cur_label < 0:
                self.cur_label, self.seg_start = lab, self.committed
            elif lab != self.cur_label or self.pair_start[p]:
                events.append(Feature(self._name(self.cur_label), self.seg_start, self.committed, now))
                self.cur_label, self.seg_start = lab, self.committed
            self.committed += 1

    def advance(self, chart: np.ndarray, backptr: np.ndarray, events: list) -> tuple[np.ndarray, bool]:
        """One frame: chart (P',) float64 after it, backptr (P',) int64 (best predecessor pair).
        Appends the completed features to ``events``; returns (the chart, pruned when the lag
        forced a decision; whether it did)."""
        self.anc = np.concatenate([self.anc[backptr], self.ident], 1)
        now = self.t
        self.t += 1
        surv = np.flatnonzero(np.isfinite(chart))
        if surv.size:
            rows = self.anc[surv]
            agree = (rows == rows[:1]).all(0)
            k = agree.shape[0] if agree.all() else int(np.argmin(agree))  # the leading agreed frames
            if k:
                self._commit(rows[0, :k], now, events)
                self.anc = self.anc[:, k:]
        if self.anc.shape[1] <= self.max_lag:
            return chart, False
        best = int(np.argmax(chart))
        keep = self.anc[best, 0]
        self._commit(self.anc[best, :1], now, events)
        chart = np.where(self.anc[:, 0] == keep, chart, NEG_INF)
        self.anc = self.anc[:, 1:]
        self.n_forced += 1
        return chart, True

    def finish(self, chart: np.ndarray, end_w: np.ndarray, events: list) -> float:
        """End the run: decide the undecided frames with the end weights (without them when no
        surviving pair may end), emit the last feature; returns the decided path's score."""
        if self.t == 0:
            return NEG_INF
        final = chart + end_w
        if not np.isfinite(final.max()):
            final = chart
        best = int(np.argmax(final))
        self._commit(self.anc[best], self.t - 1, events)
        if self.committed > self.seg_start:
            events.append(Feature(self._name(self.cur_label), self.seg_start, self.committed, self.t - 1))
        return float(final[best])


Step = Callable[[np.ndarray, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


class OnlineDetector:
    """Online feature detector: ``push(frame(s)) -> [Feature]``, ``flush()`` at the end of a run.

    step(frames (n, D) float32, context (C, D) float32, chart (P',) float64) -> (charts (n, P')
    float64, backptr (n, P') int64): the runtime's max-plus frames (``context``: the raw frames
    before the block); window: frames per step call (None: every push in one call, an ONNX
    step: its fixed window, frames are buffered until a window is full). missing: ``"error"``
    refuses a NaN reading naming its frame and sensor; ``"marginalise"`` passes it to the
    runtime, which drops it from the emission density (the runtime must have been built so).
    ``n_missing``: the missing readings pushed in the current (or last) run."""

    def __init__(
        self, step: Step, tables: HostTables, max_lag: int, window: int | None = None, missing: str = "error"
    ) -> None:
        self.missing = check_missing(missing)
        self.n_missing = 0
        if window is not None and (not isinstance(window, int) or isinstance(window, bool) or window < 1):
            raise ValueError(f"window: expected a positive integer or None, got {window!r}")
        self.step, self.tables, self.window = step, tables, window
        self.label_names = list(tables.label_names)
        self.sensor_names: list[str] | None = None  # for error messages (set by the runtimes)
        self.n_inputs = int(tables.n_inputs)
        self.context_rows = int(tables.context_rows)
        self.start_chart = np.asarray(tables.start_chart, dtype=np.float64)
        self.end_w = np.asarray(tables.end_w, dtype=np.float64)
        if self.end_w.shape != self.start_chart.shape or self.end_w.shape != np.shape(tables.pair_label):
            raise ValueError("tables: pair_label, end_w and start_chart differ in size")
        self.traceback = OnlineTraceback(tables.pair_label, tables.pair_start, self.label_names, max_lag)
        self.last_score = NEG_INF
        self.frame_hooks: list[Any] = []  # objects with .frame(detector), called after every frame
        self.reset()

    @property
    def max_lag(self) -> int:
        return self.traceback.max_lag

    @max_lag.setter
    def max_lag(self, value: int) -> None:
        if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
            raise ValueError(f"max_lag: expected a positive integer, got {value!r}")
        self.traceback.max_lag = int(value)

    @property
    def n_forced(self) -> int:
        """Frames decided by the lag (not by merged paths) in the current or last run."""
        return self.traceback.n_forced

    @property
    def n_frames(self) -> int:
        """Frames stepped in the current run."""
        return self.traceback.t

    @property
    def n_committed(self) -> int:
        return self.traceback.committed

    def reset(self) -> None:
        self.chart = self.start_chart.copy()
        self.context = np.zeros((self.context_rows, self.n_inputs), dtype=np.float32)
        self.buffer = np.zeros((0, self.n_inputs), dtype=np.float32)
        self.traceback.reset()
        self.n_missing = 0

    def score(self) -> float:
        """Log probability of the path decided by the last ``flush`` (with the end weights)."""
        return self.last_score

    def _block(self, frames: np.ndarray, events: list) -> int:
        """Step one block; returns the frames used (fewer after a forced decision)."""
        C = self.context_rows
        if self.traceback.t == 0:
            self.context = np.repeat(frames[:1], C, 0)
        charts, bps = self.step(frames, self.context, self.chart)
        n = frames.shape[0]
        used = n
        for w in range(n):
            self.chart, forced = self.traceback.advance(charts[w], bps[w], events)
            for hook in self.frame_hooks:
                hook.frame(self)
            if forced and w < n - 1:  # the rest of the block again, from the pruned chart
                used = w + 1
                break
        self.context = np.concatenate([self.context, frames[:used]], 0)[used : used + C]
        return used

    def _drain(self, events: list, final: bool = False) -> None:
        while self.buffer.shape[0] and (self.window is None or final or self.buffer.shape[0] >= self.window):
            block = self.buffer if self.window is None else self.buffer[: self.window]
            self.buffer = self.buffer[self._block(block, events) :]

    def push(self, frames) -> list[Feature]:
        """Feed raw frames (F, D) (or one frame (D,)); returns the features completed."""
        x = check_frames(
            frames,
            self.n_inputs,
            self.sensor_names,
            first=self.traceback.t + self.buffer.shape[0],
            missing=self.missing,
        )
        if self.missing == "marginalise":
            self.n_missing += int(np.isnan(x).sum())
        events: list[Feature] = []
        self.buffer = np.concatenate([self.buffer, x], 0) if self.buffer.shape[0] else x
        self._drain(events)
        return events

    def flush(self) -> list[Feature]:
        """End the run (the buffered frames, the end weights), emit the last feature and reset
        for a new run (``n_forced`` and ``score()`` keep the run's values)."""
        events: list[Feature] = []
        self._drain(events, final=True)
        if self.traceback.t == 0:
            return events
        self.last_score = self.traceback.finish(self.chart, self.end_w, events)
        forced, n_missing = self.traceback.n_forced, self.n_missing
        self.reset()
        self.traceback.n_forced, self.n_missing = forced, n_missing
        return events

    def run(self, frames, chunk: int = 1) -> list[Feature]:
        """Replay a whole run ``chunk`` frames per push, and flush."""
        if not isinstance(chunk, int) or isinstance(chunk, bool) or chunk < 1:
            raise ValueError(f"chunk: expected a positive integer, got {chunk!r}")
        x = check_frames(frames, self.n_inputs, self.sensor_names, missing=self.missing)
        self.reset()
        out: list[Feature] = []
        for s in range(0, x.shape[0], chunk):
            out += self.push(x[s : s + chunk])
        return out + self.flush()


# ----------------------------------------------------------------------------------------
# the runtimes


class OnnxDetector(OnlineDetector):
    """The detector on an ONNX window step (numpy + onnxruntime), from the metadata file
    ``<name>.json`` of an export; ``threads``: onnxruntime intra-op threads; ``missing``: see
    :class:`OnlineDetector` (``"marginalise"`` needs a step exported to marginalise: metadata
    ``missing: marginalise``)."""

    def __init__(
        self,
        metadata_path: str,
        sensors: Sequence[str] | None = None,
        n_inputs: int | None = None,
        max_lag: int | None = None,
        threads: int | None = None,
        missing: str = "error",
    ) -> None:
        check_missing(missing)
        try:
            import onnxruntime as ort
        except ImportError as e:
            raise ValueError("runtime: onnxruntime is not installed (pip install hmm2torch[deploy])") from e
        metadata_path = str(metadata_path)
        meta = read_metadata(metadata_path)
        if "onnx" not in meta or not file_entry(meta, "onnx", metadata_path):
            raise ValueError(f"{metadata_path}: the metadata names no ONNX file (export with onnx.window)")
        check_sensors(meta, metadata_path, sensors, n_inputs)
        check_exported_missing(meta, metadata_path, missing)
        path = _beside(metadata_path, meta, "onnx")
        opts = ort.SessionOptions()
        if threads:
            opts.intra_op_num_threads = int(threads)
        try:
            self.session = ort.InferenceSession(path, sess_options=opts, providers=["CPUExecutionProvider"])
        except Exception as e:  # noqa: BLE001 - onnxruntime raises its own exception types
            raise ValueError(f"{path}: onnxruntime cannot load it ({type(e).__name__}: {e})") from e
        self.meta = meta
        try:
            o = meta["onnx"]
            window = int(o["window"])
            pair_label = np.asarray(o["pair_label"], dtype=np.int64).reshape(-1)
            pair_start = np.zeros(pair_label.shape[0], dtype=bool)
            pair_start[np.asarray(o.get("pair_start", []), dtype=np.int64)] = True
            end_w = np.asarray([NEG_INF if v is None else v for v in o["end_weights"]], dtype=np.float64)
            start_chart = np.full(pair_label.shape[0], NEG_INF)
            start_chart[int(o["start_pair"])] = 0.0
            tables = HostTables(
                pair_label,
                pair_start,
                end_w,
                start_chart,
                list(meta["label_names"]),
                int(meta["n_inputs"]),
                int(meta["streaming"]["context_rows"]),
            )
            lag = int(max_lag if max_lag is not None else meta["streaming"]["max_lag"])
            _check_onnx_tables(o, tables, window, metadata_path)
            _check_session(self.session, window, tables, path)
        except KeyError as e:
            raise ValueError(f"{metadata_path}: metadata lacks {e.args[0]!r} (re-export it)") from None
        except (TypeError, ValueError, IndexError, AttributeError, OverflowError) as e:
            msg = str(e)
            raise ValueError(
                msg
                if msg.startswith((metadata_path, path))
                else f"{metadata_path}: malformed ONNX tables in the metadata ({e})"
            ) from None
        D = tables.n_inputs

        def step(frames: np.ndarray, context: np.ndarray, chart: np.ndarray):
            n = frames.shape[0]
            padded = np.zeros((window, D), dtype=np.float32)
            padded[:n] = frames
            try:
                charts, bps, _ = self.session.run(
                    None,
                    {"frames": padded, "context": context, "chart": chart, "n_valid": np.array([n], dtype=np.int64)},
                )
            except Exception as e:  # noqa: BLE001 - onnxruntime raises its own exception types
                raise ValueError(
                    f"{path}: onnxruntime failed on a window ({type(e).__name__}: {_last_line(e)})"
                ) from None
            return charts[:n], bps[:n]

        super().__init__(step, tables, lag, window, missing)
        self.sensor_names = list(meta["sensor_names"])


def check_exported_missing(meta: dict, source: str, missing: str) -> None:
    """A detector asked to marginalise runs only on an artefact exported to marginalise (metadata
    ``missing: marginalise``); a ``ValueError`` naming ``source`` otherwise."""
    exported = meta.get("missing", "error")
    if exported not in MISSING_POLICIES:
        raise ValueError(f"{source}: metadata 'missing' must be one of {list(MISSING_POLICIES)}, got {exported!r}")
    if missing == "marginalise" and exported != "marginalise":
        raise ValueError(
            f"{source}: missing='marginalise': this artefact was exported with missing='error' and its step cannot "
            "marginalise a missing reading (export a Recogniser built with missing='marginalise', or run with "
            "missing='error')"
        )


def _last_line(e: BaseException) -> str:
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    return lines[-1] if lines else type(e).__name__


def _check_onnx_tables(o: dict, tables: HostTables, window: int, source: str) -> None:
    """The ONNX host tables of the metadata fit together (sizes, index ranges, end weights)."""
    n_pairs = tables.pair_label.shape[0]
    if not 1 <= window <= 1_000_000:
        raise ValueError(f"{source}: onnx.window must be a positive integer, got {window}")
    if n_pairs == 0:
        raise ValueError(f"{source}: onnx.pair_label is empty")
    low, high = int(tables.pair_label.min()), int(tables.pair_label.max())
    if low < -1 or high >= len(tables.label_names):
        raise ValueError(f"{source}: onnx.pair_label holds label indices outside [-1, {len(tables.label_names)})")
    starts = np.asarray(o.get("pair_start", []), dtype=np.int64).reshape(-1)
    if starts.size and (starts.min() < 0 or starts.max() >= n_pairs):
        raise ValueError(f"{source}: onnx.pair_start holds pair numbers outside [0, {n_pairs})")
    sp = o["start_pair"]
    if isinstance(sp, bool) or not isinstance(sp, int) or not 0 <= sp < n_pairs:
        raise ValueError(f"{source}: onnx.start_pair must be a pair number in [0, {n_pairs}), got {sp!r}")
    if tables.end_w.shape != (n_pairs,):
        raise ValueError(f"{source}: onnx.end_weights has {tables.end_w.shape[0]} entries, onnx.pair_label {n_pairs}")
    if np.isnan(tables.end_w).any() or (tables.end_w == np.inf).any():
        raise ValueError(f"{source}: onnx.end_weights holds NaN or +inf")


def _check_session(session, window: int, tables: HostTables, path: str) -> None:
    """The ONNX model's input shapes agree with the metadata (window, sensors, context, pairs)."""
    shapes = {i.name: list(i.shape) for i in session.get_inputs()}
    expected = {
        "frames": [window, tables.n_inputs],
        "context": [tables.context_rows, tables.n_inputs],
        "chart": [tables.pair_label.shape[0]],
        "n_valid": [1],
    }
    for name, shape in expected.items():
        if name not in shapes:
            raise ValueError(f"{path}: the ONNX model has no input {name!r} (inputs: {sorted(shapes)})")
        got = shapes[name]
        if len(got) != len(shape) or any(isinstance(g, int) and g != e for g, e in zip(got, shape)):
            raise ValueError(
                f"{path}: the ONNX input {name!r} has shape {got}, the metadata implies {shape} "
                "(onnx.window, sensors or pairs disagree with the model)"
            )


def module_tables(module) -> HostTables:
    """The host tables of a (scripted or eager) ``hmm2torch.deploy.StreamingDecoder``."""
    return HostTables(
        module.pair_label.numpy(),
        module.pair_start.numpy(),
        module.end_w.numpy(),
        module.init_chart.numpy(),
        list(module.label_names),
        int(module.n_inputs),
        int(module.context_rows),
    )


class ModuleDetector(OnlineDetector):
    """The detector on a ``StreamingDecoder`` (eager, scripted, or loaded from a ``.pt``
    artefact; needs torch): its ``window`` method steps each push's frames in one call.
    ``decoder``: the module (its ``forward`` decodes a whole run offline); ``missing``: see
    :class:`OnlineDetector` (``"marginalise"`` needs a decoder built with ``missing="marginalise"``)."""

    def __init__(self, decoder, max_lag: int | None = None, missing: str = "error") -> None:
        import torch

        check_missing(missing)
        built = str(getattr(decoder, "missing", "error"))
        if missing == "marginalise" and built != "marginalise":
            raise ValueError(
                "decoder: missing='marginalise': this StreamingDecoder was built with missing='error' and cannot "
                "marginalise a missing reading (build it from a Recogniser with missing='marginalise')"
            )

        self.decoder = decoder

        def step(frames: np.ndarray, context: np.ndarray, chart: np.ndarray):
            try:
                with torch.no_grad():
                    charts, bps = decoder.window(
                        torch.from_numpy(frames), torch.from_numpy(context), torch.from_numpy(chart)
                    )
            except (RuntimeError, ValueError, IndexError, torch.jit.Error) as e:
                raise ValueError(f"decoder: the module failed on a window ({_last_line(e)})") from None
            return charts.numpy(), bps.numpy()

        try:
            tables = module_tables(decoder)
            lag = int(max_lag if max_lag is not None else decoder.max_lag)
        except (AttributeError, RuntimeError, TypeError) as e:
            raise ValueError(f"decoder: not a StreamingDecoder ({type(e).__name__}: {e})") from None
        super().__init__(step, tables, lag, missing=missing)


def load_detector(
    path: str,
    runtime: str = "torchscript",
    sensors: Sequence[str] | None = None,
    n_inputs: int | None = None,
    max_lag: int | None = None,
    threads: int | None = None,
    missing: str = "error",
):
    """A detector (``push`` / ``flush``) from an artefact: ``runtime`` torchscript (the ``.pt``,
    or the ``.json`` naming it; needs torch) or onnx (the ``.json``; ``threads``: onnxruntime
    intra-op threads). missing: ``"error"`` (a NaN reading is refused by frame and sensor) or
    ``"marginalise"`` (needs an artefact exported to marginalise)."""
    check_missing(missing)
    if runtime == "torchscript":
        module, meta = load_torchscript(path, sensors, n_inputs)
        check_exported_missing(meta, str(path), missing)
        det = ModuleDetector(module, max_lag, missing)
        det.meta = meta
        det.sensor_names = list(meta["sensor_names"])
        return det
    if runtime == "onnx":
        if not str(path).endswith(".json"):
            path = os.path.splitext(str(path))[0] + ".json"
        return OnnxDetector(path, sensors, n_inputs, max_lag, threads, missing)
    raise ValueError(f"runtime: unknown {runtime!r} (use 'torchscript' or 'onnx')")


# ----------------------------------------------------------------------------------------
# Online fault alarm

FAULT_SEP = ".fault."  # a pair label "<place>.fault.<kind>.<sensor>": the place with a sensor in fault


def fault_state(label: str) -> tuple[str, str] | None:
    """``(kind, sensor)`` of a (place, sensor state) label, None when its sensors work."""
    _, sep, rest = str(label).partition(FAULT_SEP)
    if not sep:
        return None
    kind, _, sensor = rest.partition(".")
    return kind, sensor


class Alarm(NamedTuple):
    """A sensor fault raised online: fault ``kind`` of ``sensor`` since frame ``onset`` (its
    time ``onset_time`` in s, None without a frame period), raised when frame ``raised_at`` came."""

    kind: str
    sensor: str
    onset: int
    onset_time: float | None
    raised_at: int

    @property
    def delay(self) -> int:
        """Frames from the onset to the alarm (>= ``min_frames - 1``)."""
        return self.raised_at - self.onset


class FaultAlarm:
    """A streaming fault alarm over decoded (place, sensor state) labels.

    ``min_frames``: an alarm is raised once a fault state has been decided for that many
    consecutive frames (fewer: a blip, no alarm); it is latched per (kind, sensor) until the
    sensor is decided working again for ``min_frames`` frames, and a run of a fault already
    alarmed never alarms again. ``frame_period`` (s) gives the onset times. Feed it with
    :meth:`watch` (an online detector, after each push: its current best hypothesis, so the
    alarm waits neither for the faulty segment to end nor for the paths to merge) or
    :meth:`segments` (decoded segments ``(label, start, end)``, offline). ``first_frame``: frames
    before it never count towards an alarm (e.g. 1: a first difference is 0 at a run's first
    frame by construction, which a stuck-sensor model takes for a stuck reading)."""

    def __init__(self, min_frames: int = 5, frame_period: float | None = None, first_frame: int = 0) -> None:
        if isinstance(min_frames, bool) or not isinstance(min_frames, int) or min_frames < 1:
            raise ValueError(f"min_frames: expected a positive integer, got {min_frames!r}")
        if isinstance(first_frame, bool) or not isinstance(first_frame, int) or first_frame < 0:
            raise ValueError(f"first_frame: expected an integer >= 0, got {first_frame!r}")
        self.first_frame = first_frame
        if frame_period is not None and not (
            isinstance(frame_period, (int, float)) and not isinstance(frame_period, bool) and frame_period > 0
        ):
            raise ValueError(f"frame_period: expected a positive number of seconds or None, got {frame_period!r}")
        self.min_frames, self.frame_period = min_frames, frame_period
        self.reset()

    def reset(self) -> None:
        """Forget the run: no alarm active."""
        self.active: dict[tuple[str, str], int] = {}  # (kind, sensor) -> onset frame
        self.covered: dict[tuple[str, str], int] = {}  # (kind, sensor) -> last frame of its alarmed run
        self.alarms: list[Alarm] = []

    def _run(self, label: str, start: int, end: int, now: int) -> list[Alarm]:
        """Decided frames ``[start, end)`` of one label (``end`` - ``start`` grows while open)."""
        return self._state(fault_state(label), start, end - start, now)

    def _state(self, state: tuple[str, str] | None, start: int, length: int, now: int) -> list[Alarm]:
        """``length`` frames from ``start`` in one sensor state (None: working)."""
        raised: list[Alarm] = []
        if state is None:
            if length >= self.min_frames:
                self.active.clear()
            return raised
        end = start + length - 1
        if start < self.first_frame:  # frames before first_frame do not count
            start, length = self.first_frame, end - self.first_frame + 1
            if length <= 0:
                return raised
        if state in self.active or start <= self.covered.get(state, -2) + 1:
            # the fault already alarmed (seen again as decided segments, or after a passing
            # hypothesis of a working sensor): no second alarm
            self.active.setdefault(state, start)
            self.covered[state] = max(self.covered.get(state, end), end)
            return raised
        if length >= self.min_frames:
            self.active[state] = start
            self.covered[state] = end
            t = None if self.frame_period is None else start * float(self.frame_period)
            raised.append(Alarm(state[0], state[1], start, t, now))
        self.alarms += raised
        return raised

    def segments(self, segments: Iterable[tuple[str, int, int]]) -> list[Alarm]:
        """Alarms of decoded segments (label, start, end) in order (raised at frame
        ``max(start, first_frame) + min_frames - 1``, when the state has lasted ``min_frames``
        counted frames)."""
        out: list[Alarm] = []
        for label, start, end in segments:
            first = max(int(start), self.first_frame)
            out += self._run(str(label), int(start), int(end), first + self.min_frames - 1)
        return out

    def watch(self, detector: Any, events: Sequence[Any] = ()) -> list[Alarm]:
        """Alarms after a push of ``detector`` (an ``OnlineDetector``): ``events``, the features
        that push returned (closed segments), then the run's current best hypothesis: its open
        committed segment followed by the best path over the frames not decided yet (the alarm
        need not wait for the paths to merge; ``min_frames`` guards against a passing blip)."""
        out: list[Alarm] = []
        tb = detector.traceback
        now = int(tb.t) - 1
        for e in events:
            out += self._run(str(e.label), int(e.start), int(e.end), max(now, int(e.end) - 1))
        if now < 0:
            return out
        labels: list[int] = []
        if tb.cur_label >= 0:
            labels += [int(tb.cur_label)] * int(tb.committed - tb.seg_start)
        chart = np.asarray(detector.chart)
        if tb.anc.shape[1] and np.isfinite(chart).any():
            labels += tb.pair_label[tb.anc[int(np.argmax(chart))]].tolist()
        if not labels:
            return out
        states = [None if lab < 0 else fault_state(tb.label_names[lab]) for lab in labels]
        last = states[-1]
        n = 1
        while n < len(states) and states[-1 - n] == last:
            n += 1
        return out + self._state(last, int(tb.t) - n, n, now)


def fault_groups(pair_label: np.ndarray, label_names: Sequence[str]) -> tuple[np.ndarray, list[tuple[str, str]]]:
    """The sensor state of every augmented pair: groups (P',) int64 (-1: the pre-start pair, 0:
    sensors working, g >= 1: ``states[g - 1]``), and the (kind, sensor) states in order of their
    first label."""
    states: list[tuple[str, str]] = []
    of_label = np.zeros(len(label_names), dtype=np.int64)
    for i, name in enumerate(label_names):
        st = fault_state(name)
        if st is not None:
            if st not in states:
                states.append(st)
            of_label[i] = states.index(st) + 1
    lab = np.asarray(pair_label, dtype=np.int64).reshape(-1)
    groups = np.where(lab >= 0, of_label[np.maximum(lab, 0)], -1)
    return groups, states


def _group_members(groups: np.ndarray, n_states: int) -> list[np.ndarray]:
    """The pairs of every fault state g = 1..n_states (:func:`fault_groups`), one array each."""
    return [np.flatnonzero(groups == g) for g in range(1, n_states + 1)]


class OddsAlarm:
    """A streaming fault alarm on the log odds of the online charts (a CUSUM / GLR rule).

    After each frame, for every (kind, sensor) state F of the network's labels, the odds
    ``o(F) = max chart[pairs in F] - max chart[pairs with the sensors working]``: the log
    probability of the best path now in F less that of the best path now with every sensor
    working (max-plus, the charts the decoder steps anyway). For one working state and one fault
    state entered from it at log-penalty ``pi`` (self-loops of probability 1, no way back),
    ``o_t = max(o_{t-1}, pi) + llr_t`` with ``llr_t`` the frame's log-likelihood ratio fault
    against working: Page's CUSUM recursion (``o_t - pi``), which accumulates weak evidence and
    falls back to a fresh entry on clean evidence; in a recognition network the places and
    their exits add their own costs to ``pi``. An alarm on F is raised when ``o(F) >
    threshold`` has held for ``min_frames`` consecutive counted frames (frames before
    ``first_frame`` never count); its onset is where the best path in F entered F. F is then
    latched until ``o(F) <= 0`` (the working sensors' path leads) for ``rearm_frames``
    consecutive frames. ``threshold`` 0 and ``min_frames`` 1: the first frame the best
    hypothesis is in F.

    Feed it with :meth:`watch` after each push of an online detector (``attach`` it first to
    see every frame of a multi-frame push or window), or offline with :meth:`charts` (the
    charts and back-pointers of a whole run, e.g. ``StreamingDecoder.window``: the same alarms
    when no decision was forced by the lag)."""

    def __init__(
        self,
        threshold: float = 0.0,
        min_frames: int = 1,
        rearm_frames: int = 10,
        frame_period: float | None = None,
        first_frame: int = 0,
    ) -> None:
        if isinstance(threshold, bool) or not isinstance(threshold, (int, float)) or not np.isfinite(threshold):
            raise ValueError(f"threshold: expected a finite number (log odds), got {threshold!r}")
        for key, v, low in (
            ("min_frames", min_frames, 1),
            ("rearm_frames", rearm_frames, 1),
            ("first_frame", first_frame, 0),
        ):
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise ValueError(f"{key}: expected an integer >= {low}, got {v!r}")
        if frame_period is not None and not (
            isinstance(frame_period, (int, float)) and not isinstance(frame_period, bool) and frame_period > 0
        ):
            raise ValueError(f"frame_period: expected a positive number of seconds or None, got {frame_period!r}")
        self.threshold, self.min_frames, self.rearm_frames = float(threshold), min_frames, rearm_frames
        self.frame_period, self.first_frame = frame_period, first_frame
        self._tables: tuple[int, np.ndarray, list[tuple[str, str]], list[np.ndarray]] | None = None
        self._attached: Any = None
        self.reset()

    def reset(self) -> None:
        """Forget the run: no alarm active, no frame counted."""
        self.lead: dict[tuple[str, str], int] = {}  # consecutive counted frames with o > threshold
        self.trail: dict[tuple[str, str], int] = {}  # consecutive frames with o <= 0
        self.latched: set[tuple[str, str]] = set()
        self.alarms: list[Alarm] = []
        self.pending: list[Alarm] = []

    @property
    def fault_states(self) -> list[tuple[str, str]]:
        """The (kind, sensor) states of the network last watched, in the order of the odds."""
        return [] if self._tables is None else list(self._tables[2])

    def _groups(self, pair_label: np.ndarray, label_names: Sequence[str]) -> tuple[np.ndarray, list, list]:
        """The network's pair groups, fault states and each state's pairs (computed once per network)."""
        key = id(pair_label)
        if self._tables is None or self._tables[0] != key:
            groups, states = fault_groups(pair_label, label_names)
            self._tables = (key, groups, states, _group_members(groups, len(states)))
        return self._tables[1], self._tables[2], self._tables[3]

    @staticmethod
    def group_odds(chart: np.ndarray, groups: np.ndarray, n_states: int) -> np.ndarray:
        """(n_states,) ``o(F)`` of every fault state F from a chart (P',) and the pair groups
        (-inf where F has no live pair, +inf where F has one and no working pair lives)."""
        best = np.full(n_states + 1, NEG_INF)
        live = groups >= 0
        np.maximum.at(best, groups[live], np.asarray(chart, dtype=np.float64)[live])
        work, fault = best[0], best[1:]
        with np.errstate(invalid="ignore"):
            out = fault - work
        out[~np.isfinite(fault)] = NEG_INF
        out[np.isfinite(fault) & ~np.isfinite(work)] = np.inf
        return out

    def frame_stats(self, detector: Any) -> tuple[int, np.ndarray, np.ndarray]:
        """(frame, odds (n_states,), onsets (n_states,)) of an online detector after its
        newest frame: ``o(F)`` and where the best path in F entered F (-1: no live pair)."""
        tb = detector.traceback
        groups, states, members_of = self._groups(tb.pair_label, tb.label_names)
        chart = np.asarray(detector.chart, dtype=np.float64)
        odds = self.group_odds(chart, groups, len(states))
        onsets = np.full(len(states), -1, dtype=np.int64)
        W = int(tb.anc.shape[1])
        for g in range(1, len(states) + 1):
            if not np.isfinite(odds[g - 1]) and odds[g - 1] < 0:
                continue
            members = members_of[g - 1]
            p = int(members[np.argmax(chart[members])])
            path = groups[tb.anc[p]]
            n = 0
            while n < W and path[W - 1 - n] == g:
                n += 1
            start = int(tb.t) - n
            if n == W and tb.cur_label >= 0 and self._label_group(tb, int(tb.cur_label)) == g:
                start = int(tb.seg_start)
            onsets[g - 1] = start
        return int(tb.t) - 1, odds, onsets

    def _label_group(self, tb: Any, label: int) -> int:
        st = fault_state(tb.label_names[label])
        states = self._groups(tb.pair_label, tb.label_names)[1]
        return 0 if st is None else states.index(st) + 1

    def observe(self, now: int, odds: np.ndarray, onsets: np.ndarray, states: Sequence[tuple[str, str]]) -> list[Alarm]:
        """One frame ``now``: ``odds`` and ``onsets`` (one per state of ``states``, as
        :meth:`frame_stats` returns them); returns the alarms raised at it."""
        raised: list[Alarm] = []
        for g, st in enumerate(states):
            o = float(odds[g])
            self.trail[st] = self.trail.get(st, 0) + 1 if o <= 0 else 0
            if st in self.latched:
                if self.trail[st] >= self.rearm_frames:
                    self.latched.discard(st)
                self.lead[st] = 0
                continue
            counted = now >= self.first_frame and o > self.threshold
            self.lead[st] = self.lead.get(st, 0) + 1 if counted else 0
            if self.lead[st] >= self.min_frames:
                onset = max(int(onsets[g]), self.first_frame) if onsets[g] >= 0 else now - self.min_frames + 1
                t = None if self.frame_period is None else onset * float(self.frame_period)
                raised.append(Alarm(st[0], st[1], onset, t, now))
                self.latched.add(st)
                self.lead[st] = 0
        self.alarms += raised
        return raised

    def frame(self, detector: Any) -> None:
        """The detector's per-frame hook (see :meth:`attach`): observe its newest frame."""
        now, odds, onsets = self.frame_stats(detector)
        self.pending += self.observe(now, odds, onsets, self.fault_states)

    def attach(self, detector: Any) -> "OddsAlarm":
        """Observe every frame ``detector`` (an ``OnlineDetector``) steps from now on, whatever
        its push or window size; :meth:`watch` then returns what was raised since its last call."""
        hooks = detector.frame_hooks
        if self not in hooks:
            hooks.append(self)
        self._attached = detector
        return self

    def detach(self, detector: Any) -> None:
        """Stop observing ``detector``'s frames."""
        if self in detector.frame_hooks:
            detector.frame_hooks.remove(self)
        if self._attached is detector:
            self._attached = None

    def watch(self, detector: Any, events: Sequence[Any] = ()) -> list[Alarm]:
        """Alarms after a push of ``detector``: attached, those raised at every frame since the
        last call; otherwise those of its newest frame (one frame per push: every frame)."""
        if self._attached is detector:
            out, self.pending = self.pending, []
            return out
        if detector.traceback.t == 0:
            return []
        now, odds, onsets = self.frame_stats(detector)
        return self.observe(now, odds, onsets, self.fault_states)

    def charts(
        self, charts: np.ndarray, backptr: np.ndarray, pair_label: np.ndarray, label_names: Sequence[str]
    ) -> list[Alarm]:
        """Alarms of a whole run offline: ``charts`` and ``backptr`` (T, P') of every frame (from
        the start chart), the network's ``pair_label`` (P',) and ``label_names``."""
        charts = np.asarray(charts, dtype=np.float64)
        backptr = np.asarray(backptr, dtype=np.int64)
        if charts.ndim != 2 or charts.shape != backptr.shape:
            raise ValueError(
                f"charts: expected (T, P') charts and back-pointers of one shape, got {charts.shape}, {backptr.shape}"
            )
        groups, states = fault_groups(pair_label, label_names)
        members_of = _group_members(groups, len(states))
        out: list[Alarm] = []
        for t in range(charts.shape[0]):
            odds = self.group_odds(charts[t], groups, len(states))
            onsets = np.full(len(states), -1, dtype=np.int64)
            for g in range(1, len(states) + 1):
                members = members_of[g - 1]
                if not members.size or not np.isfinite(charts[t, members]).any():
                    continue
                p, s = int(members[np.argmax(charts[t, members])]), t
                while s > 0 and groups[backptr[s, p]] == g:
                    p, s = int(backptr[s, p]), s - 1
                onsets[g - 1] = s
            out += self.observe(t, odds, onsets, states)
        return out
