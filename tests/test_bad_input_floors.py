"""Floors of the checkpoint, artefact, grammar and detector readers: every bad input is a
ValueError naming the file or argument, raised on load (not on first use); checksums catch
changed bits; frames that are not finite real numbers never reach a decoder."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest
import torch

from deploy.deploy_helpers import make_recogniser, sample_frames
from hmm2torch.checkpoint import (
    ChecksumError,
    check_training_checkpoint,
    load_checkpoint,
    model_from_spec,
    model_spec,
    save_checkpoint,
    with_checksum,
)
from hmm2torch.deploy import ModuleDetector, Recogniser, export, load_detector, load_torchscript, recognition_tracks
from hmm2torch.deploy.host import stamp_metadata
from hmm2torch.recognition import GrammarError, parse_grammar
from hmm2torch.recognition.checkpoint import load_recognition_checkpoint, recognition_state
from hmm2torch.structure import PairStructure


def _raises(match, fn, *a, **k):
    with pytest.raises(ValueError, match=match) as info:
        fn(*a, **k)
    assert not isinstance(info.value, (RecursionError, IndexError, KeyError, TypeError))
    return info.value


@pytest.fixture(scope="module")
def rec():
    return make_recogniser("diag", m=1, dtype=torch.float64, seed=23)


@pytest.fixture
def saved(rec, tmp_path):
    return rec.save(str(tmp_path / "rec.pt"))


def _edit(path, edit, stamp=True):
    st = torch.load(path, weights_only=True)
    edit(st)
    torch.save(with_checksum(st) if stamp else st, path)
    return path


# ----------------------------------------------------------------------------------------
# checksums


def _flip_a_bit_inside(path, tensor):
    raw = bytearray(open(path, "rb").read())
    data = tensor.contiguous().numpy().tobytes()
    at = raw.find(data)
    assert at >= 0, "the tensor's bytes are stored as they are"
    raw[at + len(data) // 2] ^= 0x04
    open(path, "wb").write(bytes(raw))


def test_a_flipped_bit_in_a_stored_tensor_is_detected(saved):
    st = torch.load(saved, weights_only=True)
    assert st["checksum"]["algorithm"] == "sha256" and len(st["checksum"]["digest"]) == 64
    _flip_a_bit_inside(saved, st["network"]["state_dict"]["emission.means"])
    e = _raises(r"rec\.pt: the content does not match its SHA-256 checksum", Recogniser.load, saved)
    assert isinstance(e, ChecksumError)


def test_an_edited_plain_value_is_detected_and_the_checksum_is_not_returned(saved):
    st = load_checkpoint(saved)
    assert "checksum" not in st
    _edit(saved, lambda s: s.__setitem__("track", "other"), stamp=False)
    _raises(r"rec\.pt: the content does not match its SHA-256 checksum", load_checkpoint, saved)
    _edit(saved, lambda s: s.__setitem__("checksum", {"algorithm": "md5", "digest": "0"}), stamp=False)
    _raises(r"rec\.pt: malformed 'checksum' entry", load_checkpoint, saved)


def test_a_legacy_checkpoint_without_checksum_still_loads_and_is_still_validated(saved, rec):
    _edit(saved, lambda s: s.pop("checksum"), stamp=False)
    back = Recogniser.load(saved)
    x = sample_frames(rec, 30)
    assert torch.equal(back.decode(x)[0], rec.decode(x)[0])
    _edit(saved, lambda s: s["network"]["state_dict"]["emission.means"].fill_(float("nan")), stamp=False)
    _raises(r"rec\.pt: network: parameter 'emission\.means' holds a value that is not finite", Recogniser.load, saved)


def test_checksum_is_deterministic_and_covers_every_tensor(rec, tmp_path):
    a, b = rec.save(str(tmp_path / "a.pt")), rec.save(str(tmp_path / "b.pt"))
    da = torch.load(a, weights_only=True)["checksum"]["digest"]
    assert da == torch.load(b, weights_only=True)["checksum"]["digest"]
    st = rec.state()
    st["network"]["state_dict"]["trans2_logits"] = st["network"]["state_dict"]["trans2_logits"].clone()
    st["network"]["state_dict"]["trans2_logits"][0] += 1e-12
    assert with_checksum(st)["checksum"]["digest"] != da


def test_deeply_nested_checkpoint_content_is_refused(tmp_path):
    deep: list = []
    cur = deep
    for _ in range(200):
        cur.append([])
        cur = cur[0]
    torch.save({"a": deep}, tmp_path / "deep.pt")
    _raises(r"deep\.pt: content nested deeper than 32 levels", load_checkpoint, tmp_path / "deep.pt")
    with pytest.raises(ValueError, match=r"nested deeper than 32 levels"):
        save_checkpoint({"a": deep}, tmp_path / "never.pt")
    assert not (tmp_path / "never.pt").exists()


def test_fifo_in_place_of_a_checkpoint_is_refused(tmp_path):
    os.mkfifo(tmp_path / "ck.pt")
    _raises(r"ck\.pt: not a regular file", load_checkpoint, tmp_path / "ck.pt")


# ----------------------------------------------------------------------------------------
# model descriptions: types and indices checked before anything is built


@pytest.fixture(scope="module")
def spec(rec):
    return model_spec(rec.network)


@pytest.mark.parametrize(
    "edit,match",
    [
        (lambda s: s.__setitem__("triples", s["triples"] + 100), r"triple 0 \[\d+, \d+, \d+\] has a state outside"),
        (lambda s: s.__setitem__("triples", s["triples"].double()), r"triples must be an integer tensor"),
        (
            lambda s: s.__setitem__("triples", torch.cat([s["triples"], s["triples"][:1]])),
            r"triple \[.*\] is given 2 times",
        ),
        (lambda s: s.__setitem__("n_states", float("inf")), r"n_states: expected an integer, got inf"),
        (lambda s: s.__setitem__("n_states", "9"), r"n_states: expected an integer, got str"),
        (lambda s: s.__setitem__("n_states", 10**5000), r"n_states: expected an integer in \[1, 10000000\]"),
        (
            lambda s: s["emission"].__setitem__("n_components", float("inf")),
            r"emission: n_components: expected an integer, got inf",
        ),
        (
            lambda s: s["emission"].__setitem__("n_components", True),
            r"emission: n_components: expected an integer, got bool",
        ),
        (lambda s: s["emission"].__setitem__("covariance_type", None), r"emission: covariance_type: expected a string"),
        (lambda s: s.__setitem__("emission", None), r"emission: expected a dict, got NoneType"),
        (lambda s: s.__setitem__("start_mask", s["start_mask"].float()), r"start_mask must be a bool tensor"),
        (lambda s: s.__setitem__("trans1_mask", s["trans1_mask"][:2]), r"trans1_mask has shape \(2, \d+\)"),
        (lambda s: s.__setitem__("end", "bogus"), r"end: unknown 'bogus'"),
        (lambda s: s.__setitem__("end", None), r"end: expected a string"),
        (lambda s: s.__setitem__("sparse", "yes"), r"sparse: expected true or false"),
        (lambda s: s.pop("final_mask"), r"the model description lacks 'final_mask'"),
        (lambda s: s.__setitem__("state_dict", None), r"state_dict: expected a dict of tensors"),
        (
            lambda s: s["state_dict"].__setitem__("start_logits", [0.0] * 9),
            r"parameter 'start_logits' is a list, not a tensor",
        ),
        (
            lambda s: s["state_dict"].__setitem__("start_logits", torch.zeros(9, dtype=torch.long)),
            r"parameter 'start_logits' has dtype torch.int64",
        ),
        (
            lambda s: s["state_dict"]["trans2_logits"].__setitem__(3, float("inf")),
            r"parameter 'trans2_logits' holds a value that is not finite \(inf at flat index 3\)",
        ),
        (
            lambda s: s["state_dict"]["emission.means"].fill_(float("nan")),
            r"parameter 'emission\.means' holds a value that is not finite",
        ),
    ],
)
def test_malformed_model_description_is_named(spec, edit, match):
    import copy

    bad = copy.deepcopy(spec)
    edit(bad)
    _raises(r"^ck\.pt: network: " + match, model_from_spec, bad, "ck.pt: network")


def test_pair_structure_refuses_out_of_range_and_repeated_triples():
    start, t1 = torch.ones(3, dtype=torch.bool), torch.ones(3, 3, dtype=torch.bool)
    good = torch.tensor([[0, 1, 2], [1, 2, 0]])
    assert PairStructure.reachable(start, t1, good, 3).n_triples == 2
    _raises(
        r"triples: row 1 \[1, 2, 3\] has a state outside \[0, 3\)",
        PairStructure.reachable,
        start,
        t1,
        torch.tensor([[0, 1, 2], [1, 2, 3]]),
        3,
    )
    _raises(r"triples: row 0 \[-1, 0, 0\]", PairStructure.reachable, start, t1, torch.tensor([[-1, 0, 0]]), 3)
    _raises(
        r"triples: \[0, 1, 2\] is given 2 times",
        PairStructure.reachable,
        start,
        t1,
        torch.tensor([[0, 1, 2], [0, 1, 2]]),
        3,
    )
    _raises(r"triples: expected integer state numbers", PairStructure.reachable, start, t1, good.float(), 3)
    _raises(r"start_mask: expected a tensor of shape \(3,\)", PairStructure.reachable, start[:2], t1, good, 3)


def test_hmm2_with_a_repeated_sparse_triple_is_refused():
    from hmm2torch.emissions import GaussianMixture
    from hmm2torch.model import HMM2

    em = GaussianMixture(3, 1, 2, "diag")
    _raises(
        r"triples: \[0, 1, 2\] is given 2 times",
        HMM2,
        3,
        em,
        sparse=True,
        triples=torch.tensor([[0, 1, 2], [0, 1, 2], [1, 2, 0]]),
    )


def test_lightning_state_dict_with_a_non_tensor_entry_is_refused(tmp_path, spec):
    net = model_from_spec(spec)
    sd = {f"models.0.{k}": v for k, v in net.state_dict().items()}
    module = torch.nn.Module()
    module.models = torch.nn.ModuleList([net])
    torch.save({"state_dict": dict(sd, **{"models.0.start_logits": "zeros"})}, tmp_path / "a.ckpt")
    _raises(
        r"a\.ckpt: parameter 'models\.0\.start_logits' is a str, not a tensor",
        check_training_checkpoint,
        tmp_path / "a.ckpt",
        module,
    )
    bad = dict(sd)
    bad["models.0.trans1_logits"] = bad["models.0.trans1_logits"].clone().fill_(float("nan"))
    torch.save({"state_dict": bad}, tmp_path / "b.ckpt")
    _raises(
        r"b\.ckpt: parameter 'models\.0\.trans1_logits' holds a value that is not finite",
        check_training_checkpoint,
        tmp_path / "b.ckpt",
        module,
    )
    torch.save({"state_dict": sd}, tmp_path / "c.ckpt")
    assert check_training_checkpoint(tmp_path / "c.ckpt", module)["state_dict"].keys() == sd.keys()


# ----------------------------------------------------------------------------------------
# the recogniser checkpoint: None / missing / mistyped entries, decode parameters, pipeline


@pytest.mark.parametrize(
    "edit,match",
    [
        (lambda s: s.__setitem__("network", None), r"network: expected a model description \(dict\), got NoneType"),
        (lambda s: s.__setitem__("pipeline", None), r"malformed recogniser checkpoint: pipeline"),
        (lambda s: s["pipeline"].__setitem__("state_dict", None), r"malformed recogniser checkpoint: pipeline"),
        (lambda s: s.__setitem__("sensors", None), r"sensors: expected a list of sensor specs"),
        (lambda s: s.__setitem__("sensors", [{"unit": "m"}] * 4), r"sensors: expected a list of sensor specs"),
        (lambda s: s.__setitem__("label_names", None), r"label_names: expected a list of strings"),
        (lambda s: s.__setitem__("label_names", [1, 2, 3]), r"label_names: expected a list of strings"),
        (lambda s: s.__setitem__("state_labels", None), r"malformed recogniser checkpoint|state_labels"),
        (
            lambda s: s.__setitem__("state_labels", torch.zeros(9)),
            r"state_labels: expected integer label indices, got dtype torch.float32",
        ),
        (lambda s: s.__setitem__("meta", None), r"meta: expected a dict, got NoneType"),
        (
            lambda s: s.__setitem__("frame_period", float("nan")),
            r"frame_period: expected a finite number > 0 or None, got nan",
        ),
        (lambda s: s.__setitem__("frame_period", "0.25"), r"frame_period: expected a finite number > 0 or None"),
        (lambda s: s.__setitem__("track", 3), r"track: expected a string or None"),
        (lambda s: s.__setitem__("decode_params", 5), r"decode_params: expected a dict of tensors or null, got int"),
        (lambda s: s["decode_params"].pop("log_end2"), r"malformed recogniser checkpoint \(no 'log_end2'\)"),
        (
            lambda s: s["decode_params"].__setitem__("log_end2", s["decode_params"]["log_end2"][:-1]),
            r"decode_params: log_end2: has shape \(\d+, \d+\), expected",
        ),
        (
            lambda s: s["decode_params"].__setitem__("log_start", s["decode_params"]["log_start"].long()),
            r"decode_params: log_start: expected a float tensor, got a torch.int64 tensor",
        ),
        (
            lambda s: s["decode_params"]["log_trans2"].__setitem__(0, float("nan")),
            r"decode_params: log_trans2: holds NaN or \+inf",
        ),
        (
            lambda s: s.__setitem__("segment_pairs", s["segment_pairs"].float()),
            r"segment_pairs: expected a bool tensor",
        ),
        (
            lambda s: s["pipeline"]["state_dict"].__setitem__("steps.2.mean", torch.zeros(5)),
            r"steps\.2\.mean / std: lengths 5 and 6 differ",
        ),
        (
            lambda s: s["pipeline"]["state_dict"].update(
                {"steps.2.mean": torch.zeros(5), "steps.2.std": torch.ones(5)}
            ),
            r"pipeline: outputs \(5,\) features per frame, the network's emission 6|pipeline: cannot compute features",
        ),
        (
            lambda s: s["pipeline"]["state_dict"].__setitem__("steps.2.std", -torch.ones(6)),
            r"steps\.2\.std: must be > 0",
        ),
    ],
)
def test_recogniser_checkpoint_entries_are_checked_on_load(saved, edit, match):
    _edit(saved, edit)
    _raises(r"^.*rec\.pt: .*" + match, Recogniser.load, saved)


def test_recognition_checkpoint_grammar_and_decoding_settings(rec, tmp_path):
    from deploy.deploy_helpers import left_right  # noqa: F401 - the helper module builds the models
    from hmm2torch.recognition.grammar import Grammar
    from hmm2torch.recognition.checkpoint import save_recognition_checkpoint

    g = Grammar(("a",), np.array([1.0]), np.array([[0.9]]), np.array([0.1]), (0,), "a+0.9")
    models = {"a": rec.network}
    cfg = {"recognition": {"entry_penalty": -1.0, "grammar_scale": 1.0}}
    parts = dict(models={"t": models}, pipelines={"t": rec.pipeline.state_dict()}, grammars={"t": g}, config=cfg)
    path = save_recognition_checkpoint(str(tmp_path / "ck.pt"), **parts)
    assert load_recognition_checkpoint(path)["grammars"]["t"].names == ("a",)
    for key, value, match in (
        ("final", torch.tensor([-0.1]), r"grammars\['t'\]: final must hold probabilities in \[0, 1\]"),
        ("follow", torch.tensor([[float("nan")]]), r"grammars\['t'\]: follow must hold probabilities"),
        ("initial", torch.tensor([1], dtype=torch.long), r"grammars\['t'\]: initial must be a float tensor"),
        ("final", torch.tensor([0.5]), r"grammars\['t'\]: node 0 \(a\): follow row plus final sum to 1\.4 > 1"),
        ("names", [None], r"grammars\['t'\]: names must be a list of strings"),
        ("positions", ["0"], r"grammars\['t'\]: positions must be a list of non-negative integers"),
    ):
        st = recognition_state(**parts)
        st["grammars"]["t"][key] = value
        save_checkpoint(st, tmp_path / "bad.pt")
        _raises(r"bad\.pt: " + match, load_recognition_checkpoint, tmp_path / "bad.pt")
    for rc, match in (
        ({"entry_penalty": float("nan")}, r"config\.recognition\.entry_penalty: expected a finite number, got nan"),
        (
            {"entry_penalty": {"a": float("inf")}},
            r"config\.recognition\.entry_penalty\['a'\]: expected a finite number",
        ),
        ({"grammar_scale": float("inf")}, r"config\.recognition\.grammar_scale: expected a finite number > 0, got inf"),
        ({"grammar_scale": "2"}, r"config\.recognition\.grammar_scale: expected a finite number > 0, got '2'"),
    ):
        ck = load_recognition_checkpoint(path)
        ck["config"] = {"recognition": rc}
        _raises(r"^ck\.pt: " + match, recognition_tracks, ck, "ck.pt")


# ----------------------------------------------------------------------------------------
# grammars


@pytest.mark.parametrize("text", ["(" * 245 + "a" + ")" * 245, "(" * 5000 + "a" + ")" * 5000, "a" + "?" * 2000])
def test_deep_grammars_are_refused_without_recursion(text):
    e = _raises(r"groups and operators nested deeper than 100", parse_grammar, text)
    assert isinstance(e, GrammarError) and e.position <= 101
    assert parse_grammar("(" * 99 + "a" + ")" * 99).names == ("a",)


# ----------------------------------------------------------------------------------------
# detectors: frames that are not finite real numbers


@pytest.fixture(scope="module")
def artefact(rec, tmp_path_factory):
    out = tmp_path_factory.mktemp("art")
    return export(rec, str(out), "det", max_lag=20, onnx_window=4)


BAD_FRAMES = [
    (float("nan"), r"NaN \(a missing reading\)"),
    (float("inf"), r"inf is not finite"),
    (1e300, r"1e\+300 is beyond the float32 range"),
]


@pytest.mark.parametrize("value,what", BAD_FRAMES)
def test_recogniser_refuses_non_finite_frames_naming_frame_and_sensor(rec, value, what):
    x = sample_frames(rec, 12)
    x = x.double()
    x[7, 2] = value
    _raises(rf"^frames: frame 7, sensor 's2': {what}", rec.segments, x)
    _raises(r"^frames: complex values", rec.segments, x.to(torch.complex64))
    _raises(r"^frames: not an array of numbers", rec.decode, [["a"] * 4] * 3)


@pytest.mark.parametrize("runtime", ["torchscript", "onnx"])
@pytest.mark.parametrize("value,what", BAD_FRAMES)
def test_detectors_refuse_non_finite_frames_naming_frame_and_sensor(artefact, rec, runtime, value, what):
    pytest.importorskip("onnxruntime") if runtime == "onnx" else None
    det = load_detector(artefact["metadata"], runtime=runtime)
    x = sample_frames(rec, 10).numpy().astype(np.float64)
    det.push(x[:6])
    bad = x[6:].copy()
    bad[2, 1] = value
    _raises(rf"^frames: frame 8, sensor 's1': {what}", det.push, bad)
    _raises(r"^frames: complex values", det.push, bad.astype(np.complex128))
    _raises(
        r"^frames: frame 3, sensor 's1'",
        det.run,
        np.where((np.arange(10)[:, None] == 3) & (np.arange(4) == 1), np.nan, x),
    )


def test_module_detector_and_scripted_module_translate_torchscript_errors(artefact, rec):
    module, _ = load_torchscript(artefact["torchscript"])
    x = sample_frames(rec, 10)
    x[4, 0] = float("nan")
    # the scripted module refuses inside TorchScript; the loaded module says so as a ValueError
    e = _raises(r"det\.pt: frames: frame 4, sensor 0", module, x)
    assert "Traceback" not in str(e) and not isinstance(e, torch.jit.Error)
    _raises(r"det\.pt: frames: expected shape \(T, 4\)", module, x[:, :2])
    _raises(r"^frames: not an array of real numbers", module, "not frames")
    det = ModuleDetector(module)
    C = module.context_rows
    e = _raises(
        r"^decoder: the module failed on a window \(.*frames: frame 4, sensor 0",
        det.step,
        x.numpy(),
        np.zeros((C, 4), np.float32),
        det.start_chart.copy(),
    )
    assert "Traceback" not in str(e)


# ----------------------------------------------------------------------------------------
# artefacts


def _copy(artefact, tmp_path):
    d = tmp_path / "copy"
    shutil.copytree(os.path.dirname(artefact["metadata"]), d)
    return d


def test_torchscript_artefact_loaded_directly_is_verified(artefact, tmp_path):
    d = _copy(artefact, tmp_path)
    module, meta = load_torchscript(str(d / "det.pt"))
    assert "module_sha256" in meta and meta["checksum"]["algorithm"] == "sha256"
    with torch.no_grad():
        module.em_offset[0] += 1.0
    module.save(str(d / "det.pt"), _extra_files={"metadata.json": json.dumps(meta)})
    _raises(r"det\.pt: the module's tensors do not match their SHA-256 checksum", load_torchscript, str(d / "det.pt"))
    _raises(r"det\.pt: its SHA-256 does not match the metadata", load_torchscript, str(d / "det.json"))


def test_edited_metadata_is_detected_by_its_checksum(artefact, tmp_path):
    d = _copy(artefact, tmp_path)
    meta = json.loads((d / "det.json").read_text())
    meta["label_names"][0] = "other"
    (d / "det.json").write_text(json.dumps(meta))
    _raises(r"det\.json: the metadata does not match its SHA-256 checksum", load_detector, str(d / "det.json"))


def test_deep_or_non_standard_metadata_json_is_refused(tmp_path):
    from hmm2torch.deploy import read_metadata

    (tmp_path / "deep.json").write_text('{"format": ' + "[" * 3000 + "]" * 3000 + "}")
    _raises(r"deep\.json: metadata JSON nested 3001 levels deep", read_metadata, str(tmp_path / "deep.json"))
    (tmp_path / "nan.json").write_text('{"format": NaN}')
    _raises(
        r"nan\.json: corrupt metadata \(ValueError: NaN is not a JSON number\)",
        read_metadata,
        str(tmp_path / "nan.json"),
    )


@pytest.mark.parametrize(
    "edit,match",
    [
        (
            lambda o: o.__setitem__("window", 7),
            r"det\.onnx: the ONNX input 'frames' has shape \[4, 4\], the metadata implies \[7, 4\]",
        ),
        (
            lambda o: o.__setitem__("pair_label", o["pair_label"] + [0]),
            r"onnx\.end_weights has \d+ entries, onnx\.pair_label \d+",
        ),
        (
            lambda o: o.__setitem__("pair_label", [99] * len(o["pair_label"])),
            r"onnx\.pair_label holds label indices outside \[-1, 3\)",
        ),
        (lambda o: o.__setitem__("pair_start", [-1]), r"onnx\.pair_start holds pair numbers outside"),
        (lambda o: o.__setitem__("start_pair", -1), r"onnx\.start_pair must be a pair number"),
        (lambda o: o.__setitem__("start_pair", None), r"malformed ONNX tables"),
    ],
)
def test_onnx_tables_that_disagree_with_the_model_are_refused_on_load(artefact, tmp_path, edit, match):
    pytest.importorskip("onnxruntime")
    d = _copy(artefact, tmp_path)
    meta = json.loads((d / "det.json").read_text())
    edit(meta["onnx"])
    (d / "det.json").write_text(json.dumps(stamp_metadata(meta)))
    _raises(match, load_detector, str(d / "det.json"), runtime="onnx")


def test_hybrid_checkpoint_is_stamped_and_validated(tmp_path):
    from hmm2torch.recognition.grammar import parse_grammar
    from hmm2torch.recognition.hybrid import load_hybrid, save_hybrid
    from hmm2torch.neural import build_neural_emission
    from hmm2torch.training.hybrid import build_hybrid_models

    em = build_neural_emission(4, 2, hidden=4, layers=1, context=(0, 0), seed=0)
    hm = build_hybrid_models(em, ["a", "b"], 2)
    g = parse_grammar("(a b)+", models=["a", "b"])
    path = save_hybrid(tmp_path / "h.pt", hm, g)
    hm2, g2 = load_hybrid(path)
    assert g2.names == g.names and list(hm2.labels) == ["a", "b"]
    for edit, match in (
        (
            lambda s: s["topology"]["a"].__setitem__("triples", s["topology"]["a"]["triples"] + 9),
            r"topology\['a'\]: triple 0",
        ),
        (
            lambda s: s["grammar"].__setitem__("final", -s["grammar"]["final"]),
            r"grammar: final must hold probabilities",
        ),
        (
            lambda s: s["transitions"]["b"]["trans1_logits"].fill_(float("nan")),
            r"transitions\['b'\]: parameter 'trans1_logits' holds",
        ),
        (lambda s: s["sizes"].__setitem__("a", float("inf")), r"a: expected an integer, got inf"),
        (lambda s: s.pop("grammar"), r"the hybrid checkpoint lacks 'grammar'"),
    ):
        _edit(path, edit)
        _raises(r"h\.pt: " + match, load_hybrid, path)
        save_hybrid(path, hm, g)
    _flip_a_bit_inside(path, torch.load(path, weights_only=True)["transitions"]["a"]["trans2_logits"])
    _raises(r"h\.pt: the content does not match its SHA-256 checksum", load_hybrid, path)


def test_onnxruntime_errors_reach_the_caller_as_value_errors(artefact, rec):
    ort = pytest.importorskip("onnxruntime")
    det = load_detector(artefact["metadata"], runtime="onnx")
    real = det.session

    class WrongInput:
        """The real session, fed a chart of the wrong length (as a mismatched artefact would)."""

        def run(self, outputs, feeds):
            return real.run(outputs, dict(feeds, chart=feeds["chart"][:-1]))

    det.session = WrongInput()
    e = _raises(r"det\.onnx: onnxruntime failed on a window \(", det.push, sample_frames(rec, 8).numpy())
    assert "Traceback" not in str(e) and ort is not None
