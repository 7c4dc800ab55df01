"""A mutation fuzzer over every public reader and loader: mutated files and arguments go through
the readers, and whatever loads is then used (decoded, scored, pushed through a detector).

Each input is classified:
  clean   a sound object, or a ``ValueError`` naming the file or the argument;
  crash   any other exception (signature: its type and innermost project frame);
  hang    no answer within ``--timeout`` seconds (each input runs in a worker process);
  wrong   loaded, then unsound (NaN / -inf where finite is required, wrong shapes, labels outside
          the vocabulary), unusable on first use, or a failed call that changed files on disk;
  unclear a ``ValueError`` that names neither the file nor the argument.

Usage::

    python scripts/fuzz_readers.py --seed 1 --inputs 5000 [--targets NAME ...] [--timeout 20]

Inputs are generated from ``(seed, target, index)``, so a run is reproducible; ``--show`` prints
every non-clean input with its message.
"""

from __future__ import annotations

import argparse
import builtins
import collections
import copy
import hashlib
import io
import json
import math
import multiprocessing as mp
import os
import pickle
import re
import shutil
import stat
import sys
import tempfile
import time
import traceback
from pathlib import Path
from typing import Any, Callable

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

OUTCOMES = ("clean", "crash", "hang", "wrong", "unclear")

# ---------------------------------------------------------------------------------------------
# fixtures: files the project writes, built once per run into a read-only folder

RAW = ["s0", "s1", "s2", "s3"]
NAMES = ("corridor", "door", "cross")
GRAMMAR_TEXT = "(corridor (door | cross))+0.7 corridor?"


def _left_right(n, centre, gen, stay=0.7):
    import torch

    from hmm2torch.emissions import GaussianMixture
    from hmm2torch.model import HMM2

    D = centre.shape[-1]
    mu = centre[None, None, :].expand(n, 1, D).double() + 0.3 * torch.randn(n, 1, D, generator=gen, dtype=torch.float64)
    var = 0.4 + torch.rand(n, 1, D, generator=gen, dtype=torch.float64)
    em = GaussianMixture.from_params(torch.ones(n, 1, dtype=torch.float64), mu, var, covariance_type="diag")
    t2 = torch.zeros(n, n, n, dtype=torch.float64)
    t1 = torch.zeros(n, n, dtype=torch.float64)
    for j in range(n):
        t1[j, j] = stay
        t2[:, j, j] = stay
        if j < n - 1:
            t1[j, j + 1] = 1 - stay
            t2[:, j, j + 1] = 1 - stay
    e1 = torch.zeros(n, dtype=torch.float64)
    e1[-1] = 1 - stay
    e2 = torch.zeros(n, n, dtype=torch.float64)
    e2[:, -1] = 1 - stay
    start = torch.zeros(n, dtype=torch.float64)
    start[0] = 1
    return HMM2.from_params(start, t1, t2, em, end="exit", exit1=e1, exit2=e2)


def build_models(seed: int = 0):
    """Three small left-right exit models over 6 features, and a pipeline over the 4 raw sensors."""
    import torch

    from hmm2torch.features import Derivative, FeaturePipeline, Normalize, SelectSensors

    gen = torch.Generator().manual_seed(seed)
    centres = [torch.zeros(6), torch.full((6,), 2.0), torch.tensor([-2.0, 2.0, 0.0] * 2)]
    models = {name: _left_right(n, centres[i], gen) for i, (name, n) in enumerate(zip(NAMES, (3, 2, 4)))}
    pipe = FeaturePipeline([SelectSensors(["s0", "s2", "s3"]), Derivative(keep=True, window=2), Normalize()])
    pipe.bind(RAW)
    pipe.fit([torch.randn(200, 4, generator=gen) * 2 + 1])
    return models, pipe


def small_corpus(seed: int = 0):
    from hmm2torch.corpora import Corpus, Run, Segment, SensorSpec

    rng = np.random.default_rng(seed)
    sensors = [SensorSpec("a", "inch", 0.0, 10.0, 90.0), SensorSpec("b", "A", None, None)]
    runs = []
    for i in range(3):
        n = 20 + 5 * i
        cut = int(rng.integers(3, n - 3))
        runs.append(
            Run(
                f"r{i}",
                rng.uniform(0, 10, (n, 2)),
                np.arange(n) * 0.25,
                sensors,
                tracks={"side": [Segment(0, cut, "x"), Segment(cut, n, "y")]},
                aux={"distance": np.cumsum(rng.uniform(0.05, 0.15, n))},
                aux_units={"distance": "m"},
                meta={"k": i},
            )
        )
    return Corpus(
        "toy",
        sensors,
        {"side": ["x", "y"]},
        runs,
        splits={"train": ["r0", "r1"], "test": ["r2"]},
        generator={"target": "toy"},
        seed=seed,
        frame_period=0.25,
        aux_units={"distance": "m"},
    )


def build_fixtures(root: Path, with_export: bool = True) -> None:
    import torch

    from hmm2torch.corpora import export_htk_labels, write_corpus
    from hmm2torch.deploy import export, from_network
    from hmm2torch.recognition import compile_network, parse_grammar
    from hmm2torch.recognition.checkpoint import save_recognition_checkpoint

    root.mkdir(parents=True, exist_ok=True)
    corpus = small_corpus()
    write_corpus(corpus, root / "corpus_csv", fmt="csv")
    write_corpus(corpus, root / "corpus_parquet", fmt="parquet")
    export_htk_labels(corpus, root / "htk", "side")
    # an own table: time, four sensors, a label column; and a segment file
    rng = np.random.default_rng(0)
    tables = root / "tables"
    tables.mkdir()
    for k in range(2):
        n = 40
        lab = np.where(np.arange(n) < 20, "door", "wall")
        rows = ["time,s0,s1,s2,s3,label"] + [
            f"{0.25 * i:.2f},{rng.uniform(0, 5):.4f},{rng.uniform(0, 5):.4f},{rng.uniform(0, 5):.4f},"
            f"{rng.uniform(0, 5):.4f},{lab[i]}"
            for i in range(n)
        ]
        (tables / f"run{k}.csv").write_text("\n".join(rows) + "\n")
    models, pipe = build_models()
    grammar = parse_grammar(GRAMMAR_TEXT, list(NAMES))
    net = compile_network(grammar, models)
    rec = from_network(net, pipe, "side", [{"name": n, "unit": "m"} for n in RAW], frame_period=0.25, frame_spacing=0.1)
    rec.save(str(root / "recogniser.pt"))
    save_recognition_checkpoint(
        str(root / "recognition.pt"),
        models={"left": models},
        pipelines={"left": pipe.state_dict()},
        grammars={"left": grammar},
        sensors=[{"name": n, "unit": "m"} for n in RAW],
        frame_period=0.25,
        config={"recognition": {"entry_penalty": 0.0, "grammar_scale": 1.0}},
        summary={},
    )
    one = models["door"]
    torch.save(
        {"epoch": 1, "global_step": 3, "state_dict": {k: v.clone() for k, v in one.state_dict().items()}},
        root / "lightning.ckpt",
    )
    if with_export:
        export(rec, str(root / "export"), name="detector", max_lag=50, onnx_window=8)
    (root / "grammar.txt").write_text(GRAMMAR_TEXT)
    for p in root.rglob("*"):
        if p.is_file():
            p.chmod(0o444)


# ---------------------------------------------------------------------------------------------
# mutations

EDGE_NUMBERS = [
    "nan",
    "NaN",
    "inf",
    "-inf",
    "Infinity",
    "1e309",
    "-1e309",
    "-0",
    "0",
    "-1",
    "1e-320",
    "9" * 5000,
    "9" * 400,
    "0x1f",
    "1_000",
    "",
    "?",
    " ",
    "1e",
    "--1",
    "2**64",
    str(2**63),
    str(-(2**63) - 1),
    "1.7976931348623157e308",
    "3.4e39",
    "\u0661",
    "١٢",
    "１",
]
EDGE_VALUES: list[Any] = [
    None,
    True,
    False,
    0,
    -1,
    1,
    2**63,
    -(2**63) - 1,
    10**30,
    10**5000,
    float("nan"),
    float("inf"),
    float("-inf"),
    1e-320,
    -0.0,
    "",
    "x",
    "nan",
    "\u202e\U0001f600",
    "a" * 10000,
    [],
    {},
    [1, 2, 3],
    {"a": 1},
    (1,),
    b"bytes",
    1j,
]


def pick(rng, options) -> Any:
    """One of ``options`` as it is (a Python object, never a numpy scalar)."""
    options = list(options)
    return options[int(rng.integers(len(options)))]


def _edge_value(rng) -> Any:
    return EDGE_VALUES[int(rng.integers(len(EDGE_VALUES)))]


def mutate_bytes(data: bytes, rng) -> bytes:
    b = bytearray(data)
    op = int(rng.integers(7))
    n = len(b)
    if n == 0:
        return bytes(rng.integers(0, 256, int(rng.integers(1, 64)), dtype=np.uint8))
    if op == 0:  # bit flips
        for _ in range(int(rng.integers(1, 9))):
            i = int(rng.integers(n))
            b[i] ^= 1 << int(rng.integers(8))
    elif op == 1:  # truncation
        b = b[: int(rng.integers(n))]
    elif op == 2:  # insertion
        i = int(rng.integers(n + 1))
        b[i:i] = bytes(rng.integers(0, 256, int(rng.integers(1, 64)), dtype=np.uint8))
    elif op == 3:  # duplication of a chunk
        i = int(rng.integers(n))
        j = min(n, i + int(rng.integers(1, 256)))
        b[j:j] = b[i:j]
    elif op == 4:  # deletion of a chunk
        i = int(rng.integers(n))
        del b[i : i + int(rng.integers(1, 256))]
    elif op == 5:  # overwrite a chunk with 0x00 / 0xff
        i = int(rng.integers(n))
        k = int(rng.integers(1, 32))
        b[i : i + k] = bytes([0 if rng.random() < 0.5 else 255]) * len(b[i : i + k])
    else:  # random byte values
        for _ in range(int(rng.integers(1, 33))):
            b[int(rng.integers(n))] = int(rng.integers(256))
    return bytes(b)


_NUM = re.compile(r"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")


def mutate_text(text: str, rng, kind: str = "text") -> str:
    """Text-level mutations; ``kind`` csv / json / grammar adds format-aware ones."""
    op = int(rng.integers(12))
    lines = text.split("\n")
    if op == 0:  # replace a number with an edge case
        nums = list(_NUM.finditer(text))
        if nums:
            m = nums[int(rng.integers(len(nums)))]
            return text[: m.start()] + EDGE_NUMBERS[int(rng.integers(len(EDGE_NUMBERS)))] + text[m.end() :]
    if op == 1:  # duplicate a line
        i = int(rng.integers(len(lines)))
        lines.insert(i, lines[i])
        return "\n".join(lines)
    if op == 2:  # delete a line
        i = int(rng.integers(len(lines)))
        del lines[i]
        return "\n".join(lines)
    if op == 3 and kind == "csv":  # duplicate / drop / swap fields of one line
        i = int(rng.integers(len(lines)))
        f = lines[i].split(",")
        j = int(rng.integers(len(f)))
        r = rng.random()
        if r < 0.33:
            f.insert(j, f[j])
        elif r < 0.66 and len(f) > 1:
            del f[j]
        else:
            k = int(rng.integers(len(f)))
            f[j], f[k] = f[k], f[j]
        lines[i] = ",".join(f)
        return "\n".join(lines)
    if op == 4:  # a very long field / token
        i = int(rng.integers(len(text) + 1))
        filler = "9" if rng.random() < 0.5 else "x"
        return text[:i] + filler * int(pick(rng, [1000, 140_000, 300_000])) + text[i:]
    if op == 5 and kind == "json":  # deep nesting around a value
        depth = int(pick(rng, [40, 70, 300, 3000, 100_000]))
        m = list(re.finditer(r":\s*", text))
        if m:
            at = m[int(rng.integers(len(m)))].end()
            return text[:at] + "[" * depth + "1" + "]" * depth + text[at:]
    if op == 5 and kind == "grammar":
        depth = int(pick(rng, [50, 99, 101, 245, 1000, 20000]))
        return "(" * depth + text + ")" * depth
    if op == 6:  # unicode / control characters
        i = int(rng.integers(len(text) + 1))
        junk = pick(rng, ["\x00", "\ufeff", "\u202e", "\udcff", "é", "\r", "\t", "\U0001f600", '"', "'", "\\", ","])
        return text[:i] + str(junk) * int(rng.integers(1, 4)) + text[i:]
    if op == 7 and kind == "json":  # type swap of a value
        m = list(re.finditer(r'(:\s*)("[^"]*"|-?\d[\d.eE+-]*|true|false|null|\[\]|\{\})', text))
        if m:
            x = m[int(rng.integers(len(m)))]
            new = pick(rng, ['"x"', "1", "-1", "1e400", "null", "true", "[]", "{}", '[1,"a"]', '{"a":null}', "0.5"])
            return text[: x.start(2)] + str(new) + text[x.end(2) :]
    if op == 8 and kind == "json":  # duplicate key
        m = list(re.finditer(r'"(\w+)"\s*:', text))
        if m:
            x = m[int(rng.integers(len(m)))]
            return text[: x.start()] + x.group(0) + " 7, " + text[x.start() :]
    if op == 9 and kind == "grammar":  # operators and huge numbers
        toks = text.split()
        i = int(rng.integers(len(toks) + 1))
        toks.insert(
            i, str(pick(rng, ["*", "+", "?", "|", "(", ")", "1e400", "2", "0", "0.0", "9" * 5000, "*0.9 ", "|)"]))
        )
        return " ".join(toks)
    if op == 10:
        return mutate_bytes(text.encode("utf-8", "surrogatepass"), rng).decode("utf-8", "replace")
    # empty, whitespace or truncated text
    r = rng.random()
    return "" if r < 0.2 else ("   \n" if r < 0.3 else text[: int(rng.integers(len(text) + 1))])


# structures (checkpoints as dicts / lists / tensors)


def _paths(obj: Any, prefix: tuple = (), out: list | None = None, depth: int = 0) -> list[tuple]:
    out = [] if out is None else out
    if depth > 12:
        return out
    if isinstance(obj, dict):
        for k, v in obj.items():
            out.append(prefix + (k,))
            _paths(v, prefix + (k,), out, depth + 1)
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            out.append(prefix + (i,))
            _paths(v, prefix + (i,), out, depth + 1)
    return out


def _get(obj, path):
    for k in path:
        obj = obj[k]
    return obj


def _set(obj, path, value, delete=False):
    parent = _get(obj, path[:-1])
    k = path[-1]
    if isinstance(parent, tuple):
        lst = list(parent)
        if delete:
            del lst[k]
        else:
            lst[k] = value
        _set(obj, path[:-1], tuple(lst))
        return
    if delete:
        del parent[k]
    else:
        parent[k] = value


def mutate_tensor(t, rng):
    import torch

    op = int(rng.integers(9))
    t = t.clone()
    if op == 0 and t.numel() and t.is_floating_point():
        t.view(-1)[int(rng.integers(t.numel()))] = float(pick(rng, [np.nan, np.inf, -np.inf, 1e300, -1e300]))
    elif op == 1 and t.numel():  # bit flip inside the tensor's bytes
        raw = bytearray(t.contiguous().view(torch.uint8).numpy().tobytes()) if t.dtype != torch.bool else None
        if raw:
            i = int(rng.integers(len(raw)))
            raw[i] ^= 1 << int(rng.integers(8))
            t = torch.frombuffer(raw, dtype=torch.uint8).view(t.dtype).reshape(t.shape).clone()
    elif op == 2:
        t = t.to(pick(rng, [torch.int64, torch.float32, torch.float16, torch.complex64, torch.bool, torch.uint8]))
    elif op == 3:
        t = t.reshape(-1)[: max(0, t.numel() - int(rng.integers(1, 3)))] if t.numel() else t.reshape(1, 0)
    elif op == 4:
        t = torch.cat([t.reshape(-1), t.reshape(-1)[:1]]) if t.numel() else torch.zeros(3)
    elif op == 5 and t.dim() >= 1:
        t = t.unsqueeze(0)
    elif op == 6 and t.numel():
        t.view(-1)[int(rng.integers(t.numel()))] = (
            int(pick(rng, [-1, 10**6, 2**40, 99])) if not t.is_floating_point() else -5.0
        )
    elif op == 7:
        t = torch.zeros(0, dtype=t.dtype)
    elif t.numel() and not t.dtype == torch.bool:
        t = t * float(pick(rng, [0.0, -1.0, 1e6, 1e-30]))
    return t


def mutate_structure(obj: Any, rng) -> Any:
    import torch

    obj = copy.deepcopy(obj)
    for _ in range(int(rng.integers(1, 3))):
        paths = _paths(obj)
        if not paths:
            return _edge_value(rng)
        # prefer paths whose value is a tensor or a leaf: most of the interesting content
        path = paths[int(rng.integers(len(paths)))]
        value = _get(obj, path)
        op = int(rng.integers(8))
        if isinstance(value, torch.Tensor) and op < 5:
            _set(obj, path, mutate_tensor(value, rng))
        elif op == 0 and isinstance(_get(obj, path[:-1]), (dict, list)):
            _set(obj, path, None, delete=True)
        elif op == 1:
            _set(obj, path, _edge_value(rng))
        elif op == 2:  # deep nesting
            deep: Any = 1
            for _ in range(int(pick(rng, [40, 200, 800]))):
                deep = [deep]
            _set(obj, path, deep)
        elif op == 3 and isinstance(value, (list, tuple)) and value:  # duplicate an entry
            lst = list(value)
            lst.insert(int(rng.integers(len(lst))), lst[int(rng.integers(len(lst)))])
            _set(obj, path, type(value)(lst))
        elif op == 4 and isinstance(value, (int, float)) and not isinstance(value, bool):
            _set(obj, path, pick(rng, [value + 1, value - 1, -value, value * 1000, float(value), str(value)]))
        elif op == 5 and isinstance(value, str):
            _set(obj, path, pick(rng, [value + "x", "", value.upper(), value * 3, "../../etc"]))
        elif op == 6 and isinstance(value, dict) and value:
            k = list(value)[int(rng.integers(len(value)))]
            value[str(k) + "_extra"] = value[k]
        else:
            _set(obj, path, _edge_value(rng))
    return obj


# ---------------------------------------------------------------------------------------------
# the worker side: context, soundness checks, targets


class Wrong(Exception):
    """A loaded object is unsound (message: what)."""


class Ctx:
    def __init__(self, fixtures: Path) -> None:
        import torch

        torch.set_num_threads(1)
        from hmm2torch.deploy import Recogniser

        self.fix = fixtures
        self.rec = Recogniser.load(str(fixtures / "recogniser.pt"))
        self.models, self.pipe = build_models()
        gen = torch.Generator().manual_seed(3)
        self.frames = (torch.randn(30, 4, generator=gen) * 2 + 1).numpy()
        self.rec_state = torch.load(fixtures / "recogniser.pt", weights_only=True)
        self.recog_state = torch.load(fixtures / "recognition.pt", weights_only=True)
        self.lightning = torch.load(fixtures / "lightning.ckpt", weights_only=True)
        self.scratch: Path | None = None


def finite(t, what: str, allow_neg_inf: bool = False) -> None:
    import torch

    t = torch.as_tensor(t)
    if t.is_complex():
        raise Wrong(f"{what}: complex")
    if t.is_floating_point():
        if torch.isnan(t).any():
            raise Wrong(f"{what}: NaN")
        if torch.isposinf(t).any() or (not allow_neg_inf and torch.isneginf(t).any()):
            raise Wrong(f"{what}: infinite")


def check_model(m, what: str = "model") -> None:
    p = m.log_params()
    for k in ("log_start", "log_trans1", "log_trans2", "log_end1", "log_end2"):
        v = getattr(p, k, None)
        if v is not None:
            finite(v, f"{what}.{k}", allow_neg_inf=True)
    for name, t in m.state_dict().items():
        finite(t, f"{what}.{name}", allow_neg_inf=True)


def check_recogniser(rec, frames) -> None:
    check_model(rec.network, "network")
    labels, states, lp = rec.decode(frames)
    if labels.shape != (len(frames),):
        raise Wrong(f"decode: labels shape {tuple(labels.shape)}")
    finite(lp, "decode log_prob")
    if ((labels < 0) | (labels >= len(rec.label_names))).any():
        raise Wrong("decode: labels outside the vocabulary")
    segs = rec.segments(frames)
    if any(s[0] not in rec.label_names for s in segs):
        raise Wrong("segments: label outside the vocabulary")


def check_detector(det, frames, names) -> None:
    feats = det.run(frames, chunk=7)
    names = det.traceback.label_names  # the artefact's own vocabulary
    for f in feats:
        if f.label not in names:
            raise Wrong(f"detector: label {f.label!r} outside the vocabulary")
        if not (0 <= f.start <= f.end <= len(frames)):
            raise Wrong(f"detector: segment [{f.start}, {f.end}) outside the frames")
    score = det.score() if callable(det.score) else det.score
    if not math.isfinite(score):
        raise Wrong(f"detector: score {score}")


def check_corpus(corpus, missing: str = "error") -> None:
    from hmm2torch.corpora import validate_corpus

    for run in corpus.runs:
        fr = np.asarray(run.frames)
        if fr.ndim != 2 or fr.shape[1] != len(corpus.sensors):
            raise Wrong(f"run {run.run_id}: frames shape {fr.shape}")
        if len(run.time) != len(fr):
            raise Wrong(f"run {run.run_id}: {len(run.time)} times for {len(fr)} frames")
        if not np.isfinite(np.asarray(run.time, dtype=float)).all():
            raise Wrong(f"run {run.run_id}: non-finite time")
        bad = ~np.isfinite(fr)
        if missing == "error" and bad.any() or np.isinf(fr).any():
            raise Wrong(f"run {run.run_id}: non-finite reading")
        for k, a in run.aux.items():
            if not np.isfinite(np.asarray(a, dtype=float)).all():
                raise Wrong(f"run {run.run_id}: aux {k} non-finite")
        for track, segs in run.tracks.items():
            allowed = set(corpus.label_sets.get(track, []))
            for s in segs:
                if not (0 <= s.start < s.end <= len(fr)):
                    raise Wrong(f"run {run.run_id}: segment {s} outside [0, {len(fr)}]")
                if allowed and s.label not in allowed:
                    raise Wrong(f"run {run.run_id}: label {s.label!r} not in the label set")
    issues = validate_corpus(corpus, missing=missing)
    bad = [i for i in issues if i.kind in ("bad_segment", "unknown_label", "unknown_track")]
    if bad:
        raise Wrong(f"validate_corpus reports {bad[0].kind} on a corpus the reader accepted")


def check_grammar(g, ctx: Ctx) -> None:
    for name, a in (("initial", g.initial), ("follow", g.follow), ("final", g.final)):
        a = np.asarray(a, dtype=float)
        if not np.isfinite(a).all() or (a < 0).any() or (a > 1 + 1e-9).any():
            raise Wrong(f"grammar.{name}: not probabilities")
    row = np.asarray(g.follow).sum(1) + np.asarray(g.final)
    if len(row) and not np.allclose(row, 1, atol=1e-6):
        raise Wrong("grammar: follow + final rows do not sum to 1")
    if not np.isclose(np.asarray(g.initial).sum(), 1, atol=1e-6):
        raise Wrong("grammar: initial does not sum to 1")


# ----- writing helpers (inside the input's scratch folder)


def scratch_copy(ctx: Ctx, rel: str) -> Path:
    src = ctx.fix / rel
    dst = ctx.scratch / rel
    if src.is_dir():
        shutil.copytree(src, dst)
        for p in dst.rglob("*"):
            if p.is_file():
                p.chmod(0o644)
    else:
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, dst)
    return dst


def special_file(path: Path, rng) -> str:
    """Replace ``path`` by a FIFO, a directory, an empty file or a dangling link; returns which."""
    if path.is_dir():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()
    kind = str(pick(rng, ["fifo", "dir", "empty", "dangling", "missing"]))
    if kind == "fifo":
        os.mkfifo(path)
    elif kind == "dir":
        path.mkdir()
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "dangling":
        path.symlink_to(path.parent / "no-such-target")
    return kind


def evil_pickle_bytes(sentinel: Path, rng) -> bytes:
    """A pickle that creates ``sentinel`` when unpickled (raw or inside a torch zip)."""

    class Evil:
        def __reduce__(self):
            r = int(rng.integers(3))
            if r == 0:
                return (builtins.open, (str(sentinel), "w"))
            if r == 1:
                return (builtins.exec, (f"open({str(sentinel)!r}, 'w').close()",))
            return (os.system, (f"touch {sentinel}",))

    payload: Any = Evil()
    if rng.random() < 0.5:
        payload = {"format": "hmm2torch.recogniser", "state_dict": payload, "models": {"a": payload}}
    if rng.random() < 0.5:
        return pickle.dumps(payload, protocol=int(rng.integers(2, 6)))
    import torch

    buf = io.BytesIO()
    torch.save(payload, buf)
    return buf.getvalue()


def save_structure(obj, path: Path, rng, restamp: bool) -> None:
    import torch

    from hmm2torch.checkpoint import with_checksum

    if restamp and isinstance(obj, dict):
        try:
            obj = with_checksum(obj)
        except Exception as e:  # noqa: BLE001 - content the digest cannot take: saved unstamped
            obj = dict(obj, unstamped=type(e).__name__)
    buf = io.BytesIO()
    torch.save(obj, buf)
    path.write_bytes(buf.getvalue())


# ----- targets: each returns (call, names); call() loads and uses, returns None when sound

Target = Callable[[Ctx, Any], tuple[Callable[[], None], list[str]]]
TARGETS: dict[str, Target] = {}


def target(name: str, weight: float = 1.0):
    def deco(fn):
        fn.weight = weight
        TARGETS[name] = fn
        return fn

    return deco


def _corpus_target(fmt: str):
    def make(ctx: Ctx, rng):
        from hmm2torch.corpora import read_corpus

        root = scratch_copy(ctx, f"corpus_{fmt}")
        files = sorted(p for p in root.iterdir() if p.is_file())
        f = files[int(rng.integers(len(files)))]
        r = rng.random()
        if r < 0.06:
            special_file(f, rng)
        elif f.suffix == ".parquet" or r < 0.25:
            f.write_bytes(mutate_bytes(f.read_bytes(), rng))
        else:
            kind = "json" if f.suffix == ".json" else "csv"
            f.write_text(mutate_text(f.read_text(), rng, kind), encoding="utf-8", errors="surrogatepass")
        missing = "marginalise" if rng.random() < 0.2 else "error"

        def call():
            corpus = read_corpus(root, missing=missing)
            check_corpus(corpus, missing)

        return call, [str(root), f.name]

    return make


target("corpus_csv", 2.0)(_corpus_target("csv"))
target("corpus_parquet", 1.0)(_corpus_target("parquet"))


@target("validate_path", 0.5)
def _validate_path(ctx, rng):
    from hmm2torch.corpora import validate_path

    root = scratch_copy(ctx, "corpus_csv")
    f = sorted(p for p in root.iterdir() if p.is_file())
    f = f[int(rng.integers(len(f)))]
    if rng.random() < 0.1:
        special_file(f, rng)
    else:
        f.write_text(mutate_text(f.read_text(), rng, "json" if f.suffix == ".json" else "csv"), errors="surrogatepass")

    def call():
        issues = validate_path(root)
        for i in issues:
            str(i)

    return call, [str(root), f.name]


@target("table_corpus", 1.5)
def _table_corpus(ctx, rng):
    from hmm2torch.corpora.loaders import table_corpus

    root = scratch_copy(ctx, "tables")
    f = root / f"run{int(rng.integers(2))}.csv"
    if rng.random() < 0.06:
        special_file(f, rng)
    else:
        f.write_text(mutate_text(f.read_text(), rng, "csv"), errors="surrogatepass")

    def call():
        c = table_corpus(
            str(root / "*.csv"),
            sensors=["s0", "s1", "s2", "s3"],
            time_column="time",
            label_column="label",
            labels=["door", "wall"],
        )
        check_corpus(c)

    return call, [str(root), f.name]


@target("table_corpus_args", 1.0)
def _table_args(ctx, rng):
    from hmm2torch.corpora.loaders import table_corpus

    root = scratch_copy(ctx, "tables")
    kw: dict[str, Any] = dict(sensors=["s0", "s1", "s2", "s3"], time_column="time", label_column="label")
    key = str(
        pick(
            rng,
            [
                "low",
                "high",
                "no_echo",
                "train_fraction",
                "validation_fraction",
                "frame_period",
                "rate_hz",
                "sensors",
                "time_column",
                "label_column",
                "labels",
                "unit",
                "ring_step_deg",
                "ring_first_deg",
                "missing",
                "track",
                "fill_label",
                "segment_units",
                "name",
                "snap",
            ],
        )
    )
    kw[key] = _edge_value(rng)

    def call():
        c = table_corpus(str(root / "*.csv"), **kw)
        check_corpus(c)

    return call, [key, str(root)]


@target("htk_labels", 1.0)
def _htk(ctx, rng):
    from hmm2torch.corpora import read_htk_labels

    root = scratch_copy(ctx, "htk")
    f = sorted(root.iterdir())[0]
    fp: Any = 0.25
    r = rng.random()
    if r < 0.08:
        special_file(f, rng)
    elif r < 0.2:
        fp = _edge_value(rng)
    else:
        f.write_text(mutate_text(f.read_text(), rng), errors="surrogatepass")

    def call():
        segs = read_htk_labels(f, frame_period=fp)
        for s in segs:
            if not (isinstance(s.start, int) and isinstance(s.end, int)) or s.start < 0 or s.end < s.start:
                raise Wrong(f"segment {s}")

    return call, [str(f), f.name, "frame_period"]


TS_TEXT = """# a comment
@problemName toy
@timeStamps false
@missing false
@univariate false
@dimensions 2
@equalLength false
@classLabel true up down
@data
1,2,3:4,5,6:up
7,8:9,10:down
1.5,2,3,4:5,6,7,8:up
"""


@target("ts_files", 0.8)
def _ts(ctx, rng):
    from hmm2torch.corpora.loaders import load_ts

    f = ctx.scratch / "a_TRAIN.ts"
    if rng.random() < 0.08:
        special_file(f, rng)
    else:
        f.write_text(mutate_text(TS_TEXT, rng, "csv"), errors="surrogatepass")
    fp: Any = 0.5 if rng.random() < 0.85 else _edge_value(rng)

    def call():
        c = load_ts({"train": f}, frame_period=fp)
        check_corpus(c)

    return call, [str(f), f.name, "frame_period"]


@target("grammar_text", 1.5)
def _grammar_text(ctx, rng):
    from hmm2torch.recognition import compile_network, parse_grammar

    text = mutate_text(GRAMMAR_TEXT, rng, "grammar")
    known = list(NAMES) if rng.random() < 0.7 else None

    def call():
        g = parse_grammar(text, known)
        check_grammar(g, ctx)
        if set(g.models) <= set(NAMES):
            net = compile_network(g, ctx.models)
            check_model(net.model, "network")
            for k in range(5):
                finite(net.decode_params[k], "network.decode_params", allow_neg_inf=True)

    return call, ["grammar", "models", "text"]


@target("compile_network_args", 0.8)
def _compile_args(ctx, rng):
    from hmm2torch.recognition import compile_network, parse_grammar

    g = parse_grammar(GRAMMAR_TEXT, list(NAMES))
    kw: dict[str, Any] = {}
    key = str(pick(rng, ["entry_penalty", "grammar_scale", "models"]))
    if key == "models":
        models = dict(ctx.models)
        k = str(pick(rng, NAMES))
        models[k] = _edge_value(rng) if rng.random() < 0.5 else models[str(pick(rng, NAMES))].__class__
        kw["models"] = models
    elif key == "entry_penalty" and rng.random() < 0.3:
        kw[key] = {str(pick(rng, list(NAMES) + ["default", "nope"])): _edge_value(rng)}
    else:
        kw[key] = _edge_value(rng)
    kw.setdefault("models", ctx.models)

    def call():
        net = compile_network(g, **kw)
        check_model(net.model, "network")
        for k in range(5):
            finite(net.decode_params[k], "network.decode_params", allow_neg_inf=True)

    return call, [key, "models"]


def _params_of(m):
    return (
        m.start_probs.detach().clone(),
        m.trans1.detach().clone(),
        m.trans2.detach().clone(),
    )


@target("from_params_args", 1.0)
def _from_params(ctx, rng):
    import torch

    from hmm2torch.model import HMM2

    m = ctx.models["door"]
    start, t1, t2 = _params_of(m)
    kw: dict[str, Any] = dict(
        start_probs=start,
        trans1=t1,
        trans2=t2,
        emission=copy.deepcopy(m.emission),
        end="exit",
        exit1=m.exit1.detach().clone(),
        exit2=m.exit2.detach().clone(),
    )
    key = str(
        pick(
            rng,
            ["start_probs", "trans1", "trans2", "exit1", "exit2", "end", "final_states", "sparse", "atol", "emission"],
        )
    )
    v = kw.get(key)
    if isinstance(v, torch.Tensor) and rng.random() < 0.6:
        kw[key] = mutate_tensor(v, rng)
    else:
        kw[key] = _edge_value(rng)
    if key == "final_states":
        kw["end"] = "final"

    def call():
        model = HMM2.from_params(**kw)
        check_model(model)

    return call, [key, *kw]  # a message may name the argument that disagrees with the mutated one


@target("fit_args", 0.6)
def _fit_args(ctx, rng):
    import torch

    from hmm2torch.training.em import fit

    m = copy.deepcopy(ctx.models["door"])
    x = torch.randn(2, 12, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(int(rng.integers(100))))
    lengths = torch.tensor([12, 10])
    kw: dict[str, Any] = {"n_iter": 2}
    key = str(
        pick(
            rng,
            [
                "seed",
                "n_iter",
                "tol",
                "variance_floor",
                "min_variance",
                "algorithm",
                "batch_size",
                "missing",
                "init",
                "n_init",
                "x",
                "lengths",
                "min_occupancy",
            ],
        )
    )
    if key == "x":
        x = mutate_tensor(x, rng)
    elif key == "lengths":
        lengths = mutate_tensor(lengths, rng) if rng.random() < 0.7 else _edge_value(rng)
    else:
        kw[key] = _edge_value(rng)

    def call():
        fit(m, x, lengths, log_summary=False, **kw)
        check_model(m)

    return call, [key]


def _checkpoint_target(fixture: str, load: str):
    def make(ctx: Ctx, rng):

        path = ctx.scratch / fixture
        base = {"recogniser.pt": ctx.rec_state, "recognition.pt": ctx.recog_state, "lightning.ckpt": ctx.lightning}[
            fixture
        ]
        r = rng.random()
        if r < 0.3:
            path.write_bytes(mutate_bytes((ctx.fix / fixture).read_bytes(), rng))
        elif r < 0.35:
            special_file(path, rng)
        elif r < 0.4:
            sentinel = ctx.scratch / "PWNED"
            path.write_bytes(evil_pickle_bytes(sentinel, rng))
        else:
            obj = {k: v for k, v in base.items() if k != "checksum"}
            save_structure(mutate_structure(obj, rng), path, rng, restamp=rng.random() < 0.8)

        def call():
            try:
                _use_checkpoint(ctx, path, load)
            finally:
                if (ctx.scratch / "PWNED").exists():
                    raise Wrong("a malicious pickle was executed")

        return call, [str(path), path.name]

    return make


def _use_checkpoint(ctx, path: Path, load: str) -> None:
    import torch

    from hmm2torch.checkpoint import check_training_checkpoint
    from hmm2torch.deploy import Recogniser, load_any_checkpoint, load_tracks
    from hmm2torch.recognition.checkpoint import load_recognition_checkpoint

    if load == "recogniser":
        rec = Recogniser.load(str(path))
        _used(lambda: check_recogniser(rec, ctx.frames))
    elif load == "any":
        rec = load_any_checkpoint(str(path), track="left" if "recognition" in path.name else None)
        _used(lambda: check_recogniser(rec, ctx.frames))
    elif load == "tracks":
        recs = load_tracks(str(path))
        _used(lambda: [check_recogniser(r, ctx.frames) for r in recs.values()])
    elif load == "recognition":
        st = load_recognition_checkpoint(str(path))

        def use():
            for ms in st["models"].values():
                for k, m in ms.items():
                    check_model(m, k)
                    x = torch.randn(1, 15, m.emission.n_features, dtype=m.dtype)
                    finite(
                        m.log_likelihood(x) if hasattr(m, "log_likelihood") else m.viterbi(x).log_prob,
                        "loglik",
                        allow_neg_inf=True,
                    )
            for g in st["grammars"].values():
                check_grammar(g, ctx)

        _used(use)
    elif load == "lightning":
        module = copy.deepcopy(ctx.models["door"])
        ck = check_training_checkpoint(str(path), module)

        def use():
            module.load_state_dict(ck["state_dict"])
            check_model(module)
            x = torch.randn(1, 15, 6, dtype=module.dtype)
            vit = module.viterbi(x)
            finite(vit.log_prob, "viterbi", allow_neg_inf=True)

        _used(use)


def _used(use: Callable[[], Any]) -> None:
    """Run ``use`` on a loaded object: any exception there means it was not validated on load."""
    try:
        use()
    except Wrong:
        raise
    except Exception as e:  # noqa: BLE001 - classified: an object that loaded must work
        raise Wrong(f"loaded, then failed on first use: {type(e).__name__}: {str(e)[:200]}") from e


target("ckpt_recogniser", 2.0)(_checkpoint_target("recogniser.pt", "recogniser"))
target("ckpt_any", 1.0)(_checkpoint_target("recogniser.pt", "any"))
target("ckpt_recognition", 1.5)(_checkpoint_target("recognition.pt", "recognition"))
target("ckpt_recognition_tracks", 1.0)(_checkpoint_target("recognition.pt", "tracks"))
target("ckpt_lightning", 1.0)(_checkpoint_target("lightning.ckpt", "lightning"))


@target("artefact_torchscript", 1.2)
def _artefact_ts(ctx, rng):
    from hmm2torch.deploy import load_detector

    root = scratch_copy(ctx, "export")
    which = str(pick(rng, ["detector.pt", "detector.json", "detector.json"]))
    f = root / which
    r = rng.random()
    if r < 0.06:
        special_file(f, rng)
    elif which.endswith(".json") and r < 0.7:
        f.write_text(mutate_text(f.read_text(), rng, "json"), errors="surrogatepass")
    else:
        f.write_bytes(mutate_bytes(f.read_bytes(), rng))
    entry = str(pick(rng, ["detector.pt", "detector.json"]))

    def call():
        det = load_detector(str(root / entry), runtime="torchscript")
        _used(lambda: check_detector(det, ctx.frames, ctx.rec.label_names))

    return call, [str(root), which, entry]


@target("artefact_onnx", 1.2)
def _artefact_onnx(ctx, rng):
    from hmm2torch.deploy import load_detector

    root = scratch_copy(ctx, "export")
    which = str(pick(rng, ["detector.onnx", "detector.json", "detector.json"]))
    f = root / which
    r = rng.random()
    if r < 0.06:
        special_file(f, rng)
    elif which.endswith(".json") and r < 0.7:
        f.write_text(mutate_text(f.read_text(), rng, "json"), errors="surrogatepass")
    else:
        f.write_bytes(mutate_bytes(f.read_bytes(), rng))

    def call():
        det = load_detector(str(root / "detector.json"), runtime="onnx")
        _used(lambda: check_detector(det, ctx.frames, ctx.rec.label_names))

    return call, [str(root), which, "detector.json"]


@target("metadata_struct", 0.8)
def _metadata_struct(ctx, rng):
    """The artefact's JSON as a structure: wrong types, missing keys, NaN, huge numbers (re-stamped
    when the digest is recomputable, so the checks behind the digest are reached)."""
    from hmm2torch.deploy import load_detector
    from hmm2torch.deploy.host import stamp_metadata

    root = scratch_copy(ctx, "export")
    f = root / "detector.json"
    meta = json.loads(f.read_text())
    meta = mutate_structure(meta, rng)
    runtime = str(pick(rng, ["torchscript", "onnx"]))
    try:
        if rng.random() < 0.8 and isinstance(meta, dict):
            meta = stamp_metadata(meta)
        f.write_text(json.dumps(meta, default=str))
    except (ValueError, TypeError, RecursionError, OverflowError):
        f.write_text("{}")

    def call():
        det = load_detector(str(f), runtime=runtime)
        _used(lambda: check_detector(det, ctx.frames, ctx.rec.label_names))

    return call, [str(root), "detector.json", "detector"]


def _frames_variant(ctx, rng):
    import torch

    x = ctx.frames.copy()
    op = int(rng.integers(10))
    if op == 0:
        x[int(rng.integers(len(x))), int(rng.integers(4))] = float(pick(rng, [np.nan, np.inf, -np.inf]))
        return x
    if op == 1:
        return x.astype(np.complex128)
    if op == 2:
        return x[:, : int(rng.integers(4))]
    if op == 3:
        return np.concatenate([x, x[:, :1]], 1)
    if op == 4:
        return x[None]
    if op == 5:
        return x.astype(pick(rng, [np.int64, np.float16, np.bool_, np.uint8, object]))
    if op == 6:
        return _edge_value(rng)
    if op == 7:
        return x[:0]
    if op == 8:
        return torch.from_numpy(x).to(pick(rng, [torch.float32, torch.complex64, torch.int32, torch.bfloat16]))
    y = x * float(pick(rng, [1e30, 1e300, -1e300, 1e-300]))
    return y


@target("frames_recogniser", 1.0)
def _frames_rec(ctx, rng):
    x = _frames_variant(ctx, rng)
    how = str(pick(rng, ["segments", "decode", "decoder"]))

    def call():
        if how == "decoder" and isinstance(x, np.ndarray) and x.dtype.kind in "biufc":
            import torch

            dec = ctx.rec.decoder(max_lag=10)
            out = dec(torch.from_numpy(np.ascontiguousarray(x)))
            for t in out:
                finite(t, "streaming decoder", allow_neg_inf=True)
            return
        if how != "decode":
            segs = ctx.rec.segments(x)
            if any(s[0] not in ctx.rec.label_names for s in segs):
                raise Wrong("label outside the vocabulary")
        else:
            labels, states, lp = ctx.rec.decode(x)
            finite(lp, "log_prob")
            if ((labels < 0) | (labels >= len(ctx.rec.label_names))).any():
                raise Wrong("labels outside the vocabulary")

    return call, ["frames", "frame", "sensor"]


def _detector(ctx, kind: str):
    cache = getattr(ctx, "_detectors", None)
    if cache is None:
        cache = ctx._detectors = {}
    if kind not in cache:
        from hmm2torch.deploy import ModuleDetector, OnlineDetector, load_detector

        if kind == "module":
            cache[kind] = ModuleDetector(ctx.rec.decoder(max_lag=20))
        elif kind == "online_ts":
            cache[kind] = load_detector(str(ctx.fix / "export" / "detector.json"), runtime="torchscript")
        elif kind == "onnx":
            cache[kind] = load_detector(str(ctx.fix / "export" / "detector.json"), runtime="onnx")
        else:
            from hmm2torch.deploy import load_torchscript

            cache[kind] = load_torchscript(str(ctx.fix / "export" / "detector.pt"))[0]
        del OnlineDetector
    return cache[kind]


@target("frames_detectors", 1.5)
def _frames_det(ctx, rng):
    x = _frames_variant(ctx, rng)
    kind = str(pick(rng, ["module", "online_ts", "onnx", "torchscript_raw"]))

    def call():

        det = _detector(ctx, kind)
        if kind == "torchscript_raw":
            out = det(x)
            for t in out:
                finite(t, "torchscript output", allow_neg_inf=True)
            return
        det.reset()
        feats = det.push(x)
        feats += det.flush()
        for f in feats:
            if f.label not in ctx.rec.label_names:
                raise Wrong(f"label {f.label!r} outside the vocabulary")
        score = det.score() if callable(det.score) else det.score
        if det.n_frames and not math.isfinite(score):  # no frames: no path, and -inf is its score
            raise Wrong(f"score {score}")

    return call, ["frames", "frame", "sensor"]


@target("pickles", 0.5)
def _pickles(ctx, rng):
    from hmm2torch.checkpoint import load_checkpoint
    from hmm2torch.deploy import Recogniser, load_any_checkpoint, load_detector

    sentinel = ctx.scratch / "PWNED"
    path = ctx.scratch / str(pick(rng, ["x.pt", "x.ckpt", "detector.pt"]))
    path.write_bytes(evil_pickle_bytes(sentinel, rng))
    how = int(rng.integers(4))

    def call():
        try:
            if how == 0:
                load_checkpoint(str(path))
            elif how == 1:
                Recogniser.load(str(path))
            elif how == 2:
                load_any_checkpoint(str(path))
            else:
                load_detector(str(path), runtime="torchscript")
        finally:
            if sentinel.exists():
                raise Wrong("a malicious pickle was executed")
        raise Wrong("a malicious pickle was accepted")

    return call, [str(path), path.name]


# ---------------------------------------------------------------------------------------------
# classification


def snapshot(*roots: Path) -> dict[str, tuple]:
    out = {}
    for root in roots:
        for dirpath, dirnames, filenames in os.walk(root):
            for n in sorted(dirnames + filenames):
                p = os.path.join(dirpath, n)
                st = os.lstat(p)
                if stat.S_ISREG(st.st_mode):
                    with open(p, "rb") as fh:
                        out[p] = ("f", st.st_size, st.st_mode, hashlib.sha1(fh.read()).hexdigest())
                else:
                    out[p] = ("o", stat.S_IFMT(st.st_mode), st.st_mode)
    return out


def signature(exc: BaseException) -> str:
    frames = traceback.extract_tb(exc.__traceback__)
    inner = "?"
    for fr in frames:
        if f"{os.sep}hmm2torch{os.sep}" in fr.filename:
            inner = f"{Path(fr.filename).relative_to(ROOT).as_posix() if fr.filename.startswith(str(ROOT)) else fr.filename}:{fr.name}"
    return f"{type(exc).__name__} @ {inner}"


def run_one(ctx: Ctx, name: str, seed: int, index: int) -> dict[str, Any]:
    rng = np.random.default_rng([seed, sum(map(ord, name)) * 7919 + len(name), index])  # as in main(--one)
    ctx.scratch = Path(tempfile.mkdtemp(prefix="fz-"))
    try:
        try:
            call, names = TARGETS[name](ctx, rng)
        except Exception as e:  # noqa: BLE001 - a generator fault, not the library's
            return {"outcome": "skip", "msg": f"generator: {type(e).__name__}: {e}"}
        before = snapshot(ctx.fix, ctx.scratch)
        t0 = time.perf_counter()
        try:
            call()
            return {"outcome": "clean", "s": time.perf_counter() - t0}
        except Wrong as e:
            return {"outcome": "wrong", "sig": f"wrong: {str(e)[:90]}", "msg": str(e)[:300]}
        except ValueError as e:
            msg = str(e)
            after = snapshot(ctx.fix, ctx.scratch)
            if after != before:
                changed = sorted(set(after.items()) ^ set(before.items()))[:1]
                return {
                    "outcome": "wrong",
                    "sig": "wrong: a failed call changed the disk",
                    "msg": f"{changed} {msg[:200]}",
                }
            if any(n and str(n) in msg for n in names):
                return {"outcome": "clean"}
            return {"outcome": "unclear", "sig": f"unclear: {signature(e)}", "msg": msg[:300]}
        except RecursionError as e:
            return {"outcome": "crash", "sig": signature(e), "msg": "RecursionError"}
        except Exception as e:  # noqa: BLE001 - every other exception is a crash, by design
            return {"outcome": "crash", "sig": signature(e), "msg": f"{type(e).__name__}: {str(e)[:300]}"}
    finally:
        shutil.rmtree(ctx.scratch, ignore_errors=True)


def worker(conn, fixtures: str) -> None:
    import logging
    import warnings

    warnings.filterwarnings("ignore")
    logging.disable(logging.CRITICAL)
    sys.setrecursionlimit(3000)
    ctx = Ctx(Path(fixtures))
    conn.send("ready")
    while True:
        job = conn.recv()
        if job is None:
            return
        try:
            res = run_one(ctx, *job)
        except BaseException as e:  # noqa: BLE001 - keep the worker alive, report the fault
            res = {"outcome": "crash", "sig": signature(e), "msg": f"{type(e).__name__}: {e}"[:300]}
        conn.send(res)


class Pool:
    def __init__(self, fixtures: Path, timeout: float) -> None:
        self.fixtures, self.timeout = str(fixtures), timeout
        self.ctx = mp.get_context("spawn")
        self._start()

    def _start(self) -> None:
        self.conn, child = self.ctx.Pipe()
        self.proc = self.ctx.Process(target=worker, args=(child, self.fixtures), daemon=True)
        self.proc.start()
        if not self.conn.poll(300) or self.conn.recv() != "ready":
            raise SystemExit("the fuzz worker did not start")

    def run(self, job) -> dict[str, Any]:
        self.conn.send(job)
        if self.conn.poll(self.timeout):
            try:
                return self.conn.recv()
            except EOFError:
                pass
            self._restart()
            return {"outcome": "crash", "sig": "worker died", "msg": "the worker process died"}
        self._restart()
        return {"outcome": "hang", "sig": f"hang: {job[0]}", "msg": f"no answer in {self.timeout} s"}

    def _restart(self) -> None:
        self.proc.kill()
        self.proc.join()
        self._start()

    def close(self) -> None:
        try:
            self.conn.send(None)
        except OSError:
            pass
        self.proc.join(5)
        if self.proc.is_alive():
            self.proc.kill()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--inputs", type=int, default=5000, help="total inputs, shared by target weight")
    ap.add_argument("--targets", nargs="*", default=None, help=f"subset of {sorted(TARGETS)}")
    ap.add_argument("--timeout", type=float, default=60.0, help="seconds per input before it counts as a hang")
    ap.add_argument("--fixtures", default=None, help="reuse a fixture folder (built when missing)")
    ap.add_argument("--show", action="store_true", help="print every non-clean input")
    ap.add_argument("--json", default=None, help="write the results to this file")
    ap.add_argument(
        "--one", nargs=2, metavar=("TARGET", "INDEX"), help="run one input in this process, with its traceback"
    )
    ap.add_argument("--no-export", action="store_true", help="no TorchScript / ONNX fixtures (their targets skipped)")
    ap.add_argument("--replay", default=None, help="rerun only the non-clean inputs of a --json file (its seed)")
    args = ap.parse_args(argv)
    names = args.targets or sorted(TARGETS)
    unknown = [n for n in names if n not in TARGETS]
    if unknown:
        ap.error(f"unknown targets {unknown}")
    t0 = time.time()
    tmp = None
    if args.fixtures:
        fixtures = Path(args.fixtures)
        if not (fixtures / "grammar.txt").exists():
            build_fixtures(fixtures, not args.no_export)
    else:
        tmp = tempfile.mkdtemp(prefix="fuzz-fixtures-")
        fixtures = Path(tmp) / "fx"
        build_fixtures(fixtures, not args.no_export)
    if not (fixtures / "export").exists():
        names = [n for n in names if not n.startswith(("artefact_", "metadata_", "frames_detectors"))]
    if args.one:
        ctx = Ctx(fixtures)
        rng = np.random.default_rng([args.seed, sum(map(ord, args.one[0])) * 7919 + len(args.one[0]), int(args.one[1])])
        ctx.scratch = Path(tempfile.mkdtemp(prefix="fz-"))
        call, _ = TARGETS[args.one[0]](ctx, rng)
        call()
        print("loaded and used without an error")
        return 0
    weights = np.array([TARGETS[n].weight for n in names])
    counts = np.maximum(1, np.round(args.inputs * weights / weights.sum()).astype(int))
    pool = Pool(fixtures, args.timeout)
    table: dict[str, collections.Counter] = {n: collections.Counter() for n in names}
    sigs: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    examples: dict[str, str] = {}
    records = []
    t1 = time.time()
    try:
        jobs = [(n, i) for n, c in zip(names, counts) for i in range(c)]
        if args.replay:
            old = json.loads(Path(args.replay).read_text())
            args.seed = old["seed"]
            jobs = [
                (r["target"], r["index"]) for r in old["records"] if r["outcome"] != "clean" and r["target"] in names
            ]
        order = np.random.default_rng(args.seed).permutation(len(jobs))
        for k in order:
            n, i = jobs[k]
            res = pool.run((n, args.seed, int(i)))
            if res["outcome"] == "skip":
                continue
            table[n][res["outcome"]] += 1
            if res["outcome"] != "clean":
                sigs[res["outcome"]][f"{n}: {res['sig']}"] += 1
                examples.setdefault(f"{n}: {res['sig']}", f"[{n} #{i}] {res.get('msg', '')}")
                if args.show:
                    print(f"{res['outcome']:8s} {n} #{i}: {res.get('msg', '')[:240]}", flush=True)
            records.append({"target": n, "index": int(i), **res})
    finally:
        pool.close()
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)
    total = collections.Counter()
    print(
        f"\nseed {args.seed}: {sum(sum(c.values()) for c in table.values())} inputs in {time.time() - t1:.0f} s "
        f"(+{t1 - t0:.0f} s fixtures)\n"
    )
    print(f"| target | inputs | {' | '.join(OUTCOMES)} | ms per clean input |")
    print("|---|---:|" + "---:|" * (len(OUTCOMES) + 1))
    for n in names:
        c = table[n]
        total.update(c)
        ms = [r["s"] * 1e3 for r in records if r["target"] == n and "s" in r]
        med = f"{np.median(ms):.0f}" if ms else "-"
        print(f"| {n} | {sum(c.values())} | " + " | ".join(str(c[o]) for o in OUTCOMES) + f" | {med} |")
    print(f"| **all** | {sum(total.values())} | " + " | ".join(str(total[o]) for o in OUTCOMES) + " |")
    n_all = max(1, sum(total.values()))
    print(f"\nunclear: {100 * total['unclear'] / n_all:.2f} %")
    for outcome in ("crash", "hang", "wrong", "unclear"):
        if sigs[outcome]:
            print(f"\n{outcome} signatures ({len(sigs[outcome])}):")
            for s, k in sigs[outcome].most_common():
                print(f"  {k:5d}  {s}\n         e.g. {examples[s][:300]}")
    if args.json:
        Path(args.json).write_text(json.dumps({"seed": args.seed, "records": records}, indent=1, default=str))
    return 0 if all(total[o] == 0 for o in ("crash", "hang", "wrong")) else 1


if __name__ == "__main__":
    sys.exit(main())
