"""Mutation fuzzing of every file the project writes (corpus JSON / CSV / Parquet, recogniser
checkpoints, exported artefacts, grammars), with a fixed seed and a bounded number of examples.

The contract, for every mutated input: the reader either returns a sound object, which is then
used (validated, decoded, run), or raises a ``ValueError`` (a subclass) whose message names the
file; no other exception, and nothing on disk changes either way. Longer variants (more
examples) are marked slow."""

from __future__ import annotations

import copy
import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from corpora.corpora_helpers import small_corpus
from deploy.deploy_helpers import make_recogniser, sample_frames
from hmm2torch.checkpoint import save_checkpoint, with_checksum
from hmm2torch.corpora import read_corpus, validate_corpus, write_corpus
from hmm2torch.deploy import Recogniser, export, load_detector
from hmm2torch.deploy.host import stamp_metadata
from hmm2torch.recognition import GrammarError, parse_grammar
from hmm2torch.recognition.checkpoint import grammar_from_spec, grammar_spec

FAST = dict(max_examples=20, derandomize=True, deadline=20_000, database=None)
SLOW = dict(max_examples=300, derandomize=True, deadline=None, database=None)
QUIET = [HealthCheck.too_slow, HealthCheck.function_scoped_fixture, HealthCheck.data_too_large]


def fuzz(**extra):
    return settings(**{**FAST, **extra}, suppress_health_check=QUIET)


def fuzz_slow(**extra):
    return settings(**{**SLOW, **extra}, suppress_health_check=QUIET)


# ----------------------------------------------------------------------------------------
# mutations


CELLS = st.sampled_from([b"", b"nan", b"NaN", b"inf", b"-inf", b"1e999", b"?", b"x", b" ", b"9" * 5000, b"1,2"])


def byte_mutations():
    """A list of edits to a byte string: flip a bit, truncate, delete or duplicate a range, insert
    bytes (positions as fractions of the length)."""
    frac = st.floats(0.0, 1.0, allow_nan=False, exclude_max=True)
    op = st.one_of(
        st.tuples(st.just("flip"), frac, st.integers(0, 7)),
        st.tuples(st.just("cut"), frac),
        st.tuples(st.just("delete"), frac, st.integers(1, 64)),
        st.tuples(st.just("repeat"), frac, st.integers(1, 64)),
        st.tuples(st.just("insert"), frac, st.binary(min_size=1, max_size=16)),
        st.tuples(
            st.just("text"), frac, st.sampled_from([b"nan", b"inf", b"", b",", b"\n", b"-", b"1e999", b"\x00", b'"'])
        ),
        st.tuples(st.just("cell"), frac, CELLS),
        st.tuples(st.just("cell"), frac, CELLS),
    )
    return st.lists(op, min_size=1, max_size=3)


def mutate_bytes(data: bytes, ops) -> bytes:
    b = bytearray(data)
    for op in ops:
        at = int(op[1] * max(1, len(b)))
        if op[0] == "flip" and b:
            b[min(at, len(b) - 1)] ^= 1 << op[2]
        elif op[0] == "cut":
            del b[at:]
        elif op[0] == "delete":
            del b[at : at + op[2]]
        elif op[0] == "repeat":
            b[at:at] = b[at : at + op[2]]
        elif op[0] in ("insert", "text"):
            b[at:at] = op[2]
        elif op[0] == "cell":  # replace one comma / line separated field (of a CSV or JSON text)
            starts = [0] + [i + 1 for i, c in enumerate(b) if c in b",\n"]
            start = starts[min(int(op[1] * len(starts)), len(starts) - 1)]
            end = start
            while end < len(b) and b[end] not in b",\n":
                end += 1
            b[start:end] = op[2]
    return bytes(b)


JUNK = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(10**20), 10**20),
    st.sampled_from([float("nan"), float("inf"), -float("inf"), 1e308, -1.0, 0.0, 0.5]),
    st.text(max_size=8),
    st.lists(st.integers(-3, 3), max_size=4),
    st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
)


def leaves(obj, path=()):
    """Key paths of every leaf and container below ``obj`` (dicts and lists), in order."""
    out = [path]
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += leaves(v, (*path, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out += leaves(v, (*path, i))
    return out


def replace_at(obj, path, value):
    if not path:
        return value
    cur = obj
    for k in path[:-1]:
        cur = cur[k]
    cur[path[-1]] = value
    return obj


def tensor_junk(t: torch.Tensor):
    """Ways to spoil a stored tensor: NaN / inf in it, another dtype, a shorter or reshaped copy."""
    return st.sampled_from(["nan", "inf", "long", "short", "flat", "bool", "none", "list"]).map(
        lambda kind: _spoil(t, kind)
    )


def _spoil(t: torch.Tensor, kind: str):
    if kind == "nan" and t.is_floating_point() and t.numel():
        return t.clone().reshape(-1).index_fill(0, torch.tensor([0]), float("nan")).reshape(t.shape)
    if kind == "inf" and t.is_floating_point() and t.numel():
        return t.clone().reshape(-1).index_fill(0, torch.tensor([t.numel() - 1]), float("inf")).reshape(t.shape)
    if kind == "long":
        return t.long()
    if kind == "short" and t.numel():
        return t.reshape(-1)[:-1].clone()
    if kind == "bool":
        return t.bool()
    if kind == "none":
        return None
    if kind == "list":
        return t.tolist()
    return t.reshape(-1).clone()


# ----------------------------------------------------------------------------------------
# the contract


def snapshot(root: Path) -> dict[str, str]:
    """Every file below ``root``: relative path -> SHA-256 of its bytes and its mode."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in filenames + dirnames:
            p = Path(dirpath) / name
            rel = str(p.relative_to(root))
            if p.is_file() and not p.is_symlink():
                out[rel] = hashlib.sha256(p.read_bytes()).hexdigest() + oct(p.stat().st_mode)
            else:
                out[rel] = "dir" if p.is_dir() else "other"
    return out


def check_contract(root: Path, names: list[str], load, use) -> str:
    """``load()`` returns an object that ``use`` accepts, or raises a ValueError naming one of
    ``names``; nothing below ``root`` changes. Returns "loaded" or "refused"."""
    before = snapshot(root)
    try:
        obj = load()
    except ValueError as e:
        msg = str(e)
        assert any(n in msg for n in names), f"the error names none of {names}: {msg}"
        assert len(msg) < 4000, "the message stays readable"
        outcome = "refused"
    else:
        use(obj)
        outcome = "loaded"
    assert snapshot(root) == before, "a reader changed files on disk"
    event(outcome)
    return outcome


# ----------------------------------------------------------------------------------------
# corpora: manifest.json, segments.csv, run CSV and Parquet files


@pytest.fixture(scope="module")
def corpus_dirs(tmp_path_factory):
    base = tmp_path_factory.mktemp("fuzz_corpus")
    write_corpus(small_corpus(), base / "csv")
    try:
        import pyarrow  # noqa: F401

        write_corpus(small_corpus(), base / "parquet", fmt="parquet")
    except ImportError:
        pass
    return base


def use_corpus(corpus):
    """A loaded corpus is sound: finite readings, consistent runs, and the validator runs."""
    for run in corpus.runs:
        assert np.isfinite(run.frames).all() and np.isfinite(run.time).all()
        assert all(np.isfinite(v).all() for v in run.aux.values())
        assert run.frames.shape == (run.n_frames, len(corpus.sensors))
    issues = validate_corpus(corpus)
    assert all(i.kind for i in issues)


def _corpus_case(corpus_dirs, fmt: str, target: str, ops):
    src = corpus_dirs / fmt
    if not src.exists():
        pytest.skip("pyarrow is not installed")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "c"
        shutil.copytree(src, root)
        path = root / target if target != "run" else sorted((root / "runs").iterdir())[1]
        path.write_bytes(mutate_bytes(path.read_bytes(), ops))
        return check_contract(root, [path.name, "manifest.json"], lambda: read_corpus(root), use_corpus)


@fuzz(max_examples=30)
@given(target=st.sampled_from(["manifest.json", "segments.csv", "run"]), ops=byte_mutations())
def test_fuzz_corpus_csv_bytes(corpus_dirs, target, ops):
    _corpus_case(corpus_dirs, "csv", target, ops)


@fuzz()
@given(
    target=st.sampled_from(["segments.csv", "run"]),
    ops=st.lists(st.tuples(st.just("cell"), st.floats(0.0, 1.0, exclude_max=True), CELLS), min_size=1, max_size=2),
)
def test_fuzz_corpus_csv_cells(corpus_dirs, target, ops):
    """Cells of the CSV files replaced by empty, NaN, inf, non-numeric, huge or split values."""
    _corpus_case(corpus_dirs, "csv", target, ops)


@fuzz()
@given(ops=byte_mutations())
def test_fuzz_corpus_parquet_bytes(corpus_dirs, ops):
    _corpus_case(corpus_dirs, "parquet", "run", ops)


@fuzz()
@given(data=st.data())
def test_fuzz_manifest_structure(corpus_dirs, data):
    manifest = json.loads((corpus_dirs / "csv" / "manifest.json").read_text())
    path = data.draw(st.sampled_from(leaves(manifest)))
    value = data.draw(st.one_of(JUNK, st.just("[" * 300 + "]" * 300)))
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "c"
        shutil.copytree(corpus_dirs / "csv", root)
        text = json.dumps(
            replace_at(copy.deepcopy(manifest), path, value if not isinstance(value, str) or "[" not in value else None)
        )
        if isinstance(value, str) and value.startswith("["):
            text = text.replace("null", value, 1) if "null" in text else text
        (root / "manifest.json").write_text(text)
        check_contract(root, ["manifest.json"], lambda: read_corpus(root), use_corpus)


# ----------------------------------------------------------------------------------------
# recogniser checkpoints


@pytest.fixture(scope="module")
def rec():
    return make_recogniser("diag", m=1, dtype=torch.float64, seed=5)


@pytest.fixture(scope="module")
def frames(rec):
    return sample_frames(rec, 24)


@pytest.fixture(scope="module")
def ckpt_bytes(rec, tmp_path_factory):
    p = rec.save(str(tmp_path_factory.mktemp("fuzz_ck") / "rec.pt"))
    return Path(p).read_bytes()


def use_recogniser(frames):
    def use(r):
        labels, states, log_prob = r.decode(frames)
        assert labels.shape == (frames.shape[0],)
        # frames sampled from the network: a sound recogniser finds a path with a finite score
        assert bool(torch.isfinite(log_prob)), "accepted, but decodes to a NaN / -inf score"
        assert bool(((labels >= 0) & (labels < len(r.label_names))).all())
        r.segments(frames)

    return use


@fuzz()
@given(ops=byte_mutations())
def test_fuzz_checkpoint_bytes(ckpt_bytes, frames, ops):
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / "rec.pt"
        p.write_bytes(mutate_bytes(ckpt_bytes, ops))
        check_contract(Path(tmp), ["rec.pt"], lambda: Recogniser.load(str(p)), use_recogniser(frames))


def _state_paths(state):
    out = []

    def walk(obj, path):
        out.append(path)
        if isinstance(obj, dict):
            for k, v in obj.items():
                walk(v, (*path, k))
        elif isinstance(obj, list):
            for i, v in enumerate(obj):
                walk(v, (*path, i))

    walk(state, ())
    return [p for p in out if p and p[0] != "checksum"]


def _get(obj, path):
    for k in path:
        obj = obj[k]
    return obj


@fuzz()
@given(data=st.data())
def test_fuzz_checkpoint_structure(rec, frames, data):
    """A leaf or entry of the stored checkpoint replaced (and the file stamped again, so the
    field checks behind the checksum are what is fuzzed)."""
    state = rec.state()
    path = data.draw(st.sampled_from(_state_paths(state)))
    old = _get(state, path)
    value = data.draw(tensor_junk(old) if isinstance(old, torch.Tensor) else JUNK)
    state = replace_at(copy.deepcopy(state), path, value)
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / "rec.pt"
        torch.save(with_checksum(state), p)
        check_contract(Path(tmp), ["rec.pt"], lambda: Recogniser.load(str(p)), use_recogniser(frames))


# ----------------------------------------------------------------------------------------
# exported artefacts


@pytest.fixture(scope="module")
def artefact_dir(rec, tmp_path_factory):
    out = tmp_path_factory.mktemp("fuzz_art")
    export(rec, str(out), "det", max_lag=20, onnx_window=4)
    return out


def use_detector(frames):
    def use(det):
        feats = det.run(frames.numpy(), chunk=5)
        assert all(f.end > f.start and f.label in det.label_names for f in feats)

    return use


@fuzz(max_examples=12)
@given(runtime=st.sampled_from(["torchscript", "onnx"]), data=st.data())
def test_fuzz_artefact_metadata_structure(artefact_dir, frames, runtime, data):
    pytest.importorskip("onnxruntime") if runtime == "onnx" else None
    meta = json.loads((artefact_dir / "det.json").read_text())
    paths = [p for p in leaves(meta) if p and p[0] != "checksum"]
    path = data.draw(st.sampled_from(paths))
    value = data.draw(JUNK)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "a"
        shutil.copytree(artefact_dir, root)
        edited = replace_at(copy.deepcopy(meta), path, value)
        try:
            text = json.dumps(stamp_metadata(edited) if isinstance(edited, dict) else edited, allow_nan=False)
        except ValueError:  # NaN / inf: written as the non-standard literal a careless writer would
            text = json.dumps(edited)
        (root / "det.json").write_text(text)
        check_contract(
            root,
            ["det.json", "det.pt", "det.onnx"],
            lambda: load_detector(str(root / "det.json"), runtime=runtime),
            use_detector(frames),
        )


@fuzz()
@given(target=st.sampled_from(["det.json", "det.pt", "det.onnx"]), ops=byte_mutations())
def test_fuzz_artefact_bytes(artefact_dir, frames, target, ops):
    runtime = "onnx" if target == "det.onnx" else "torchscript"
    pytest.importorskip("onnxruntime") if runtime == "onnx" else None
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "a"
        shutil.copytree(artefact_dir, root)
        p = root / target
        p.write_bytes(mutate_bytes(p.read_bytes(), ops))
        source = str(root / ("det.pt" if target == "det.pt" else "det.json"))
        check_contract(
            root,
            ["det.json", "det.pt", "det.onnx"],
            lambda: load_detector(source, runtime=runtime),
            use_detector(frames),
        )


# ----------------------------------------------------------------------------------------
# grammars

GRAMMAR_TOKENS = st.sampled_from(
    ["a", "b", "c_d", "(", ")", "|", "*", "+", "?", "0.5", "0.3", "1", "2", " ", "((", "))"]
)


def use_grammar(g):
    assert g.n_nodes == len(g.names) == len(g.positions)
    again = grammar_from_spec(grammar_spec(g))  # the probabilities pass the loader's checks
    assert again.names == g.names


@fuzz()
@given(tokens=st.lists(GRAMMAR_TOKENS, min_size=1, max_size=40), depth=st.integers(0, 400))
def test_fuzz_grammar_text(tokens, depth):
    text = "(" * depth + " ".join(tokens) + ")" * depth
    try:
        g = parse_grammar(text, models=["a", "b", "c_d"])
    except GrammarError as e:
        assert 0 <= e.position <= len(text)
    else:
        use_grammar(g)


# ----------------------------------------------------------------------------------------
# failed calls leave the disk as it was


def test_failed_writes_and_loads_change_nothing_on_disk(rec, tmp_path):
    root = tmp_path / "work"
    write_corpus(small_corpus(), root / "corpus")
    ck = rec.save(str(root / "rec.pt"))
    export(rec, str(root / "art"), "det", max_lag=20, onnx_window=None)
    before = snapshot(root)
    failures = [
        lambda: write_corpus(small_corpus(), root / "corpus"),  # exists, no overwrite
        lambda: save_checkpoint({"x": object()}, ck),  # not plain: refused before writing
        lambda: save_checkpoint({"x": [[[]]] * 2 + [json.loads("[" * 40 + "]" * 40)]}, ck),  # too deep
        lambda: export(rec, str(root / "art"), "a/b"),  # bad name
        lambda: Recogniser.load(str(root / "corpus" / "manifest.json")),
        lambda: read_corpus(root / "art"),
        lambda: load_detector(str(root / "corpus" / "segments.csv")),
    ]
    for call in failures:
        with pytest.raises(ValueError):
            call()
        assert snapshot(root) == before


# ----------------------------------------------------------------------------------------
# longer variants


@pytest.mark.slow
@fuzz_slow()
@given(target=st.sampled_from(["manifest.json", "segments.csv", "run"]), ops=byte_mutations())
def test_fuzz_corpus_csv_bytes_long(corpus_dirs, target, ops):
    _corpus_case(corpus_dirs, "csv", target, ops)


@pytest.mark.slow
@fuzz_slow()
@given(data=st.data())
def test_fuzz_checkpoint_structure_long(rec, frames, data):
    test_fuzz_checkpoint_structure.hypothesis.inner_test(rec, frames, data)


@pytest.mark.slow
@fuzz_slow()
@given(target=st.sampled_from(["det.json", "det.pt", "det.onnx"]), ops=byte_mutations())
def test_fuzz_artefact_bytes_long(artefact_dir, frames, target, ops):
    test_fuzz_artefact_bytes.hypothesis.inner_test(artefact_dir, frames, target, ops)
