"""Regressions of the classes that ``scripts/fuzz_readers.py`` found: each input is refused with a
ValueError naming the file or argument (or loads sound), never a crash, a hang or a silently
wrong result. The last test runs the fuzzer itself on a few inputs with a fixed seed."""

from __future__ import annotations

import copy
import importlib
import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from corpora.corpora_helpers import small_corpus
from deploy.deploy_helpers import left_right, make_recogniser, sample_frames
from hmm2torch import HMM2
from hmm2torch.corpora import read_corpus, read_htk_labels, write_corpus
from hmm2torch.corpora.loaders import load_ts, table_corpus
from hmm2torch.deploy import export, load_torchscript
from hmm2torch.deploy.host import check_frames
from hmm2torch.recognition import compile_network, parse_grammar
from hmm2torch.training.em import fit

ROOT = Path(__file__).resolve().parents[1]


def _id(value) -> str:
    try:
        return repr(value)[:30]
    except ValueError:  # holds an integer too long for repr
        return f"{type(value).__name__}-with-a-huge-int"


def _raises(match, fn, *a, **k):
    with pytest.raises(ValueError, match=match) as info:
        fn(*a, **k)
    assert not isinstance(info.value, (RecursionError, IndexError, KeyError, TypeError, OverflowError))
    return info.value


@pytest.fixture(scope="module")
def members():
    gen = torch.Generator().manual_seed(5)
    return {
        "a": left_right(3, torch.zeros(2), "diag", gen),
        "b": left_right(2, torch.full((2,), 3.0), "diag", gen),
    }


# ----------------------------------------------------------------------------------------
# compile_network


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"entry_penalty": 2**63}, r"^entry_penalty: expected a finite number <= 700"),
        ({"entry_penalty": 10**5000}, r"^entry_penalty: .*an integer of 5001 digits"),
        ({"entry_penalty": {"a": None}}, r"^entry_penalty\['a'\]: expected a finite number"),
        ({"entry_penalty": {"b": ""}}, r"^entry_penalty\['b'\]: expected a finite number"),
        ({"entry_penalty": {"default": 10**30}}, r"^entry_penalty\['default'\]"),
        ({"entry_penalty": -(10**400)}, r"^entry_penalty: expected a finite number"),
        ({"grammar_scale": 10**400}, r"^grammar_scale: must be > 0 and finite \(a number <= 1e\+06\)"),
        ({"grammar_scale": 1e300}, r"^grammar_scale: "),
    ],
    ids=_id,
)
def test_compile_network_refuses_penalties_and_scales_beyond_the_float_range(members, kw, match):
    g = parse_grammar("(a | b)+", ["a", "b"])
    _raises(match, compile_network, g, members, **kw)


def test_compile_network_decoding_weights_stay_finite_at_the_largest_penalty(members):
    g = parse_grammar("(a | b)+", ["a", "b"])
    net = compile_network(g, members, entry_penalty=700.0)
    for t in net.decode_params[:5]:
        assert not torch.isnan(t).any() and not torch.isposinf(t).any()


def test_a_self_loop_compiles_when_the_model_has_rows_for_pairs_it_never_visits(members):
    """``left_right`` fills trans2 rows for pairs (i, j) with i > j, which a left-right model never
    visits; a self-loop's re-entry pair (last, first) is such a pair. Oracle: the same models with
    those rows zero (allowed: rows of pairs that cannot occur may be all zero) give the same
    network likelihood of every sequence."""
    zeroed = {}
    for name, m in members.items():
        t2 = m.trans2.detach().clone()
        n = m.n_states
        for i in range(n):
            for j in range(n):
                if i > j:
                    t2[i, j] = 0.0
        zeroed[name] = HMM2.from_params(
            m.start_probs.detach(), m.trans1.detach(), t2, copy.deepcopy(m.emission), end="exit",
            exit1=m.exit1.detach(), exit2=m.exit2.detach(),
        )  # fmt: skip
    g = parse_grammar("b+ a", ["a", "b"])
    net = compile_network(g, members)
    ref = compile_network(g, zeroed)
    x = torch.randn(2, 12, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    x[:, :6] += 3.0
    ll, ll_ref = net.model.log_likelihood(x), ref.model.log_likelihood(x)
    assert torch.isfinite(ll).all()
    torch.testing.assert_close(ll, ll_ref, rtol=1e-10, atol=1e-10)


# ----------------------------------------------------------------------------------------
# HTK labels, corpora, tables


def _lab(tmp_path, text):
    p = tmp_path / "r.lab"
    p.write_text(text)
    return p


def test_htk_labels_refuse_reversed_negative_and_huge_times(tmp_path):
    assert [tuple(s.__dict__.values()) for s in read_htk_labels(_lab(tmp_path, "0 2500000 a\n"), 0.25)] == [(0, 1, "a")]
    _raises(r"r\.lab:2: expected 0 <= start <= end, got start 3500000, end 0", read_htk_labels,
            _lab(tmp_path, "0 2500000 a\n3500000 0 b\n"), 0.25)  # fmt: skip
    _raises(r"r\.lab:1: expected 0 <= start <= end", read_htk_labels, _lab(tmp_path, "-5 10 a\n"), 0.25)
    _raises(r"r\.lab:1: start/end beyond any frame index", read_htk_labels, _lab(tmp_path, f"0 {10**400} a\n"), 0.25)
    for fp in (10**400, float("inf"), 1e305, None, "0.25"):
        _raises(r"^frame_period: expected a finite number", read_htk_labels, _lab(tmp_path, "0 1 a\n"), fp)


def _segments(root: Path, edit) -> None:
    p = root / "segments.csv"
    lines = p.read_text().splitlines()
    p.write_text("\n".join(edit(lines)) + "\n")


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda f: f.__setitem__(2, "zebra"), r"run 'r0', track 'side': label 'zebra' is not in the track's label set"),
        (lambda f: f.__setitem__(1, "nope"), r"run 'r0': track 'nope' is not in the manifest's label_sets"),
        (lambda f: f.__setitem__(4, "1000"), r"run 'r0', track 'side': segment \[\d+, 1000\) is not inside the run's"),
        (lambda f: f.__setitem__(3, "-3"), r"run 'r0', track 'side': segment \[-3, "),
    ],
)
def test_read_corpus_refuses_segments_outside_the_runs_tracks_and_labels(tmp_path, fmt, edit, match):
    root = write_corpus(small_corpus(), tmp_path / "c", fmt=fmt)
    header = (root / "segments.csv").read_text().splitlines()[0].split(",")
    order = ["run_id", "track", "label", "start", "end"]

    def change(lines):
        fields = lines[1].split(",")
        ordered = [fields[header.index(c)] for c in order]
        edit(ordered)
        for c, v in zip(order, ordered):
            fields[header.index(c)] = v
        lines[1] = ",".join(fields)
        return lines

    _segments(root, change)
    before = {p: p.read_bytes() for p in root.rglob("*") if p.is_file()}
    _raises(rf"segments\.csv: {match}", read_corpus, root)
    assert {p: p.read_bytes() for p in root.rglob("*") if p.is_file()} == before


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_a_run_file_name_too_long_is_refused_naming_it(tmp_path, fmt):
    root = write_corpus(small_corpus(), tmp_path / "c", fmt=fmt)
    m = (root / "manifest.json").read_text()
    (root / "manifest.json").write_text(m.replace(f'"runs/r0.{fmt}"', f'"runs/r{"x" * 300}.{fmt}"'))
    _raises(r"runs/rxxx+\.(csv|parquet): cannot open \(File name too long\)", read_corpus, root)


@pytest.fixture
def tables(tmp_path):
    rng = np.random.default_rng(0)
    for k in range(2):
        rows = ["time,s0,s1,label"] + [
            f"{0.25 * i},{rng.uniform(0, 5):.3f},{rng.uniform(0, 5):.3f},{'door' if i < 10 else 'wall'}"
            for i in range(20)
        ]
        (tmp_path / f"run{k}.csv").write_text("\n".join(rows) + "\n")
    return str(tmp_path / "*.csv")


@pytest.mark.parametrize(
    "key, value",
    [
        ("low", 10**400),
        ("low", "x"),
        ("high", {"s0": [1, 2]}),
        ("no_echo", float("nan")),
        ("sensors", 3),
        ("sensors", {"s0": 1}),
        ("labels", "door"),
        ("unit", 1.5),
        ("track", None),
        ("snap", "yes"),
        ("ring_first_deg", float("nan")),
        ("ring_step_deg", "10"),
        ("train_fraction", 10**400),
        ("rate_hz", 1e-320),
        ("name", 7),
    ],
    ids=_id,
)
def test_table_corpus_refuses_arguments_of_the_wrong_type_naming_them(tables, key, value):
    kw = {"sensors": ["s0", "s1"], "label_column": "label", key: value}

    _raises(rf"^{key}: ", table_corpus, tables, **kw)


def test_table_corpus_takes_a_bound_beyond_int64(tables):
    c = table_corpus(tables, sensors=["s0", "s1"], label_column="label", low=-(2**63) - 1)
    assert c.sensors[0].low < -9e18 and len(c.runs) == 4


# ----------------------------------------------------------------------------------------
# training and model arguments


@pytest.fixture(scope="module")
def model():
    return left_right(3, torch.zeros(2), "diag", torch.Generator().manual_seed(2))


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"seed": 2**63}, r"^seed: expected an integer in \[0, 2\*\*62\)"),
        ({"seed": -1}, r"^seed: "),
        ({"n_init": 10**30}, r"^n_init: expected an integer in \[1, 10000\]"),
        ({"n_iter": 2**63}, r"^n_iter: expected an integer in \[1, 1000000\]"),
        ({"variance_floor": float("inf")}, r"^variance_floor: must be a finite non-negative number"),
        ({"tol": 10**5000}, r"^tol: must be a finite non-negative number, got an integer of 5001 digits"),
        ({"missing": 10**5000}, r"^missing: expected one of"),
    ],
    ids=_id,
)
def test_fit_refuses_out_of_range_settings_naming_them(model, kw, match):
    m = copy.deepcopy(model)
    x = torch.randn(2, 8, 2, dtype=torch.float64)
    _raises(match, fit, m, x, torch.tensor([8, 6]), log_summary=False, **kw)


def test_fit_and_from_params_refuse_uint64_arrays_naming_the_argument(model):
    x = torch.randn(2, 8, 2, dtype=torch.float64)
    _raises(r"^lengths: expected integers of at most 63 bits", fit, copy.deepcopy(model), x,
            np.asarray([8, 2**63]), log_summary=False)  # fmt: skip
    kw = dict(trans1=model.trans1.detach(), trans2=model.trans2.detach(), emission=copy.deepcopy(model.emission))
    _raises(r"^start_probs: numbers of dtype uint64 are not supported", HMM2.from_params, 2**63, **kw)
    _raises(r"^atol: expected a finite number >= 0", HMM2.from_params, model.start_probs.detach(), atol=10**400, **kw)
    _raises(
        r"^end: unknown an integer of 5001 digits", HMM2.from_params, model.start_probs.detach(), end=10**5000, **kw
    )
    _raises(r"^final_states: expected a list of state numbers", HMM2.from_params, model.start_probs.detach(),
            end="final", final_states=10**5000, **kw)  # fmt: skip


# ----------------------------------------------------------------------------------------
# frames into recognisers, detectors and TorchScript


@pytest.fixture(scope="module")
def rec():
    return make_recogniser("diag", m=1, dtype=torch.float64, seed=31)


def test_no_frames_are_refused_by_decode_not_given_minus_infinity(rec):
    _raises(r"^frames: no frames to decode", rec.decode, np.zeros((0, 4)))
    _raises(r"^frames: no frames to decode", rec.segments, np.zeros((0, 4), np.float32))


@pytest.mark.parametrize("frames", [10**5000, [[10**400] * 4], [[1, 2, 3, 10**39]]], ids=_id)
def test_frames_of_huge_python_integers_are_refused_naming_frames(frames):
    _raises(r"^frames: ", check_frames, frames, 4)


@pytest.fixture(scope="module")
def scripted(rec, tmp_path_factory):
    d = tmp_path_factory.mktemp("ts")
    return export(rec, str(d / "out"), name="det", max_lag=20, onnx_window=None)["torchscript"]


def test_a_loaded_torchscript_module_refuses_frames_with_a_value_error_naming_it(rec, scripted):
    module, _ = load_torchscript(scripted)
    x = sample_frames(rec, 12)
    labels, _, score, _ = module(x)
    assert labels.shape == (12,) and torch.isfinite(score)
    bad = x.clone()
    bad[3, 2] = float("inf")
    for frames, match in [
        (bad, r"det\.pt: frames: frame 3, sensor 2"),
        (x.to(torch.complex64), r"det\.pt: frames: complex values"),
        (x[:, :3], r"det\.pt: frames: expected shape \(T, 4\)"),
        ("frames", r"^frames: not an array of real numbers"),
        ({"a": 1}, r"^frames: not an array of real numbers"),
    ]:
        e = _raises(match, module, frames)
        assert "Traceback" not in str(e)
    assert module.context_rows >= 1 and module.module is not None  # attributes are the module's


# ----------------------------------------------------------------------------------------
# the fuzzer itself (scripts/fuzz_readers.py): a few inputs with a fixed seed


def test_the_fuzzer_runs_and_classifies_a_few_inputs(tmp_path, capsys, monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "scripts"))  # the worker process imports it by name
    fz = importlib.import_module("fuzz_readers")
    targets = ["corpus_csv", "htk_labels", "grammar_text", "ckpt_recogniser", "frames_recogniser", "pickles"]
    fixtures = tmp_path / "fx"
    rc = fz.main(["--seed", "7", "--inputs", "30", "--fixtures", str(fixtures), "--targets", *targets, "--no-export"])
    out = capsys.readouterr().out
    total = re.search(r"\| \*\*all\*\* \| (\d+) \| (\d+) \|", out)
    assert total and int(total.group(1)) >= 25 and total.group(1) == total.group(2), out  # all clean
    assert rc == 0, out  # no crash, hang or silently wrong input
    # fixtures are read-only and unchanged by the run
    assert all(p.stat().st_mode & 0o222 == 0 for p in fixtures.rglob("*") if p.is_file())
    shutil.rmtree(fixtures, ignore_errors=True)


# ----------------------------------------------------------------------------------------
# .ts files

TS = "@problemName toy\n@dimensions 2\n@classLabel true up down\n@data\n1,2,3:4,5,6:up\n7,8:9,10:down\n"


@pytest.mark.parametrize("fp", [10**400, float("inf"), 1e300, [], "1", 0, None], ids=_id)
def test_load_ts_refuses_a_frame_period_that_is_not_a_finite_positive_number(tmp_path, fp):
    (tmp_path / "a.ts").write_text(TS)
    assert load_ts(str(tmp_path / "a.ts"), frame_period=0.5).runs[1].time.tolist() == [0.0, 0.5]
    _raises(r"^frame_period: expected a finite number of seconds > 0", load_ts, str(tmp_path / "a.ts"), frame_period=fp)


def test_a_fifo_in_place_of_a_ts_file_is_refused_not_read(tmp_path):
    os.mkfifo(tmp_path / "a.ts")  # reading it would block forever
    _raises(r"a\.ts: not a regular file \(a FIFO", load_ts, str(tmp_path / "a.ts"))


def test_a_torchscript_archive_with_a_changed_byte_is_refused_before_torch_reads_it(scripted, tmp_path):
    """Some corrupt archives abort the process inside ``torch.jit.load``'s error reporting; every
    member's CRC-32 is checked first."""
    import zipfile

    bad = tmp_path / "det.pt"
    shutil.copyfile(scripted, bad)
    with zipfile.ZipFile(bad) as zf:
        info = next(i for i in zf.infolist() if i.filename.endswith(".py") and i.compress_size > 100)
    raw = bytearray(bad.read_bytes())
    start = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra)  # the member's data
    raw[start + info.compress_size // 2] ^= 0x20
    bad.write_bytes(bytes(raw))
    # a flipped byte in a deflated member fails either its CRC-32 or the decompression itself
    _raises(
        r"det\.pt: corrupt (TorchScript artefact \(member .* fails its CRC-32 check\)|or not a TorchScript "
        r"artefact \(not a readable zip archive)",
        load_torchscript,
        str(bad),
    )
    bad.write_bytes(b"PK\x03\x04" + b"\x00" * 40)
    _raises(r"det\.pt: corrupt or not a TorchScript artefact \(not a readable zip archive", load_torchscript, str(bad))


def test_an_empty_split_part_names_the_fractions(tables):
    _raises(r"split 'validation': empty part .*\(train_fraction, validation_fraction\)", table_corpus, tables,
            sensors=["s0", "s1"], label_column="label", train_fraction=0.5, validation_fraction=0.01)  # fmt: skip
