"""Bad checkpoints, grammars and exported artefacts get a ValueError whose message names the
file (and the parameter, key or argument), in the style of tests/test_bad_input.py."""

from __future__ import annotations

import json
import os
import shutil

import pytest
import torch

from deploy.deploy_helpers import left_right, make_recogniser
from hmm2torch.checkpoint import check_training_checkpoint, model_from_spec, model_spec, with_checksum
from hmm2torch.deploy.host import stamp_metadata
from hmm2torch.deploy import Recogniser, export, load_any_checkpoint, load_detector, load_torchscript, read_metadata
from hmm2torch.recognition import GrammarError, compile_network, parse_grammar
from hmm2torch.recognition.checkpoint import load_recognition_checkpoint, recognition_state, save_recognition_checkpoint


def _raises(match, fn, *a, **k):
    with pytest.raises(ValueError, match=match) as info:
        fn(*a, **k)
    return info.value


@pytest.fixture(scope="module")
def rec():
    return make_recogniser("diag", m=1, dtype=torch.float64, seed=21)


@pytest.fixture
def saved(rec, tmp_path):
    return rec.save(str(tmp_path / "rec.pt"))


def _edit_and_save(path, edit):
    """Edit a saved checkpoint and stamp it again (so the loaders' checks behind the checksum
    are what the test reaches)."""
    st = torch.load(path, weights_only=True)
    edit(st)
    torch.save(with_checksum(st), path)
    return path


# ----------------------------------------------------------------------------------------
# the recogniser checkpoint (hmm2torch.deploy)


def test_state_labels_of_the_wrong_length_names_the_file(saved, rec):
    _edit_and_save(saved, lambda st: st.__setitem__("state_labels", [0, 1, 2]))
    _raises(rf"rec\.pt: state_labels: expected {rec.network.n_states} entries, got 3", Recogniser.load, saved)
    _raises(r"rec\.pt: state_labels: expected", load_any_checkpoint, saved)


def test_state_labels_out_of_range_and_missing_keys(saved, rec):
    _edit_and_save(saved, lambda st: st.__setitem__("state_labels", [7] * rec.network.n_states))
    _raises(r"rec\.pt: state_labels: indices must lie in \[0, 3\)", Recogniser.load, saved)
    _edit_and_save(saved, lambda st: st.pop("label_names"))
    _raises(r"rec\.pt: malformed recogniser checkpoint \(no 'label_names'\)", Recogniser.load, saved)


def test_network_of_another_shape_names_file_and_parameter(saved):
    def grow(st):
        sd = st["network"]["state_dict"]
        sd["trans1_logits"] = torch.zeros(
            sd["trans1_logits"].shape[0] + 1, sd["trans1_logits"].shape[1] + 1, dtype=sd["trans1_logits"].dtype
        )

    _edit_and_save(saved, grow)
    _raises(
        r"rec\.pt: network: size mismatch for trans1_logits: the checkpoint has shape \(10, 10\), the model "
        r"\(9, 9\)",
        Recogniser.load,
        saved,
    )


def test_network_description_missing_or_of_another_kind(saved, rec):
    _edit_and_save(saved, lambda st: st["network"].pop("triples"))
    _raises(r"rec\.pt: network: the model description lacks 'triples'", Recogniser.load, saved)
    rec.save(saved)
    _edit_and_save(saved, lambda st: st["network"]["emission"].__setitem__("kind", "neural"))
    _raises(r"rec\.pt: network: emission: unknown emission kind 'neural'", Recogniser.load, saved)
    rec.save(saved)
    _edit_and_save(saved, lambda st: st["network"]["state_dict"].pop("start_logits"))
    _raises(r"rec\.pt: network: parameter 'start_logits' is missing", Recogniser.load, saved)


@pytest.mark.parametrize(
    "content,match",
    [
        (b"", r"bad\.pt: cannot read the recogniser checkpoint \(truncated, corrupt or not a torch file"),
        (b"garbage", r"bad\.pt: cannot read the recogniser checkpoint \(corrupt or not a torch file"),
        (b"PK\x03\x04" + b"\x00" * 40, r"bad\.pt: cannot read the recogniser checkpoint"),
    ],
)
def test_corrupt_files(tmp_path, content, match):
    (tmp_path / "bad.pt").write_bytes(content)
    _raises(match, Recogniser.load, str(tmp_path / "bad.pt"))


def test_truncated_foreign_missing_and_versions(saved, tmp_path):
    data = open(saved, "rb").read()
    (tmp_path / "cut.pt").write_bytes(data[: len(data) // 2])
    _raises(
        r"cut\.pt: cannot read the recogniser checkpoint \(truncated, corrupt or not a torch file: ",
        Recogniser.load,
        str(tmp_path / "cut.pt"),
    )
    torch.save([1, 2, 3], tmp_path / "list.pt")
    _raises(r"list\.pt: not a hmm2torch-recogniser checkpoint", Recogniser.load, str(tmp_path / "list.pt"))
    _raises(r"list\.pt: not a recogniser checkpoint this code can read", load_any_checkpoint, str(tmp_path / "list.pt"))
    _raises(r"missing\.pt: no such recogniser checkpoint file", Recogniser.load, str(tmp_path / "missing.pt"))
    _edit_and_save(saved, lambda st: st.__setitem__("format_version", 9))
    _raises(r"rec\.pt: checkpoint format version 9, this code reads version 1", Recogniser.load, saved)


# ----------------------------------------------------------------------------------------
# the recognition checkpoint (hmm2torch.recognition)


@pytest.fixture
def recognition_ckpt(rec, tmp_path):
    gen = torch.Generator().manual_seed(3)
    D = rec.network.emission.n_features
    models = {"a": left_right(3, torch.zeros(D), "diag", gen), "b": left_right(2, torch.ones(D), "diag", gen)}
    path = tmp_path / "checkpoint.pt"
    save_recognition_checkpoint(
        path,
        models={"left": models},
        pipelines={"left": rec.pipeline.state_dict()},
        grammars={"left": parse_grammar("a (b a)*", models=list(models))},
        sensors=rec.sensors,
        config={},
        summary={},
    )
    return str(path)


def test_recognition_checkpoint_errors_name_file_track_and_model(recognition_ckpt):
    p = recognition_ckpt
    _edit_and_save(p, lambda st: st.__setitem__("format_version", 1))
    _raises(
        r"checkpoint\.pt: recognition checkpoint format 'hmm2torch.recognition' version 1, this code reads "
        r"'hmm2torch.recognition' version 2",
        load_recognition_checkpoint,
        p,
    )
    _edit_and_save(p, lambda st: st.__setitem__("format_version", 2))
    _edit_and_save(
        p,
        lambda st: st["models"]["left"]["b"]["state_dict"].__setitem__(
            "exit2_logits", torch.zeros(99, dtype=torch.float64)
        ),
    )
    _raises(
        r"checkpoint\.pt: models\['left'\]\['b'\]: size mismatch for exit2_logits: the checkpoint has shape "
        r"\(99,\)",
        load_recognition_checkpoint,
        p,
    )
    _raises(r"checkpoint\.pt: models\['left'\]\['b'\]: size mismatch", load_any_checkpoint, p)


def test_recognition_checkpoint_bad_grammar_and_track(recognition_ckpt):
    p = recognition_ckpt
    _edit_and_save(p, lambda st: st["grammars"]["left"].__setitem__("follow", torch.zeros(2, 2, dtype=torch.float64)))
    _raises(
        r"checkpoint\.pt: grammars\['left'\]: follow has shape \(2, 2\), expected \(3, 3\) for 3 nodes",
        load_recognition_checkpoint,
        p,
    )
    _edit_and_save(p, lambda st: st["grammars"]["left"].pop("text"))
    _raises(r"checkpoint\.pt: grammars\['left'\]: the grammar description lacks 'text'", load_recognition_checkpoint, p)


def test_recognition_checkpoint_unknown_track_and_missing_model(recognition_ckpt, tmp_path):
    _raises(
        r"checkpoint\.pt: no track 'right' \(tracks: \['left'\]\)", load_any_checkpoint, recognition_ckpt, track="right"
    )
    _edit_and_save(recognition_ckpt, lambda st: st["models"]["left"].pop("b"))
    _raises(
        r"checkpoint\.pt: malformed recognition checkpoint, track 'left' \(ValueError: models: no model for "
        r"\['b'\] used by the grammar\)",
        load_any_checkpoint,
        recognition_ckpt,
    )


def test_recognition_state_refuses_objects_it_cannot_describe(rec):
    with pytest.raises(ValueError, match=r"^model: expected an HMM2, got str"):
        recognition_state({"left": {"a": "not a model"}}, {}, {})
    with pytest.raises(ValueError, match=r"^grammar: expected a Grammar, got str"):
        recognition_state({}, {}, {"left": "a b"})


def test_model_spec_errors_name_where():
    gen = torch.Generator().manual_seed(0)
    spec = model_spec(left_right(3, torch.zeros(2), "diag", gen))
    _raises(r"^m: expected a model description \(dict\), got list", model_from_spec, [1], "m")
    bad = dict(spec, emission=dict(spec["emission"], dtype="float16"))
    _raises(
        r"^m: emission: dtype: expected torch.float32 or torch.float64, got torch.float16", model_from_spec, bad, "m"
    )
    bad = dict(spec, emission=dict(spec["emission"], dtype="complex"))
    _raises(r"^m: emission: unknown dtype 'complex'", model_from_spec, bad, "m")


# ----------------------------------------------------------------------------------------
# Lightning training checkpoints


def _tiny_cfg(tmp_path, *extra):
    import sys
    from omegaconf import open_dict

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "training"))
    from test_lightning_hydra import _compose

    cfg = _compose(
        ["train_experiment=quick", "trainer.enable_progress_bar=false", "logger=none", "trainer.max_epochs=2", *extra]
    )
    with open_dict(cfg):
        cfg.paths.output_dir = str(tmp_path)
        cfg.paths.output_root = str(tmp_path)
    return cfg


@pytest.fixture(scope="module")
def lightning_ckpt(tmp_path_factory):
    from hmm2torch.experiments.train import train

    out = tmp_path_factory.mktemp("lt")
    train(_tiny_cfg(out))
    return str(out / "checkpoints" / "last.ckpt")


def test_truncated_lightning_checkpoint_names_the_file(lightning_ckpt, tmp_path):
    from omegaconf import open_dict
    from hmm2torch.experiments.train import train

    data = open(lightning_ckpt, "rb").read()
    cut = tmp_path / "cut.ckpt"
    cut.write_bytes(data[: len(data) // 3])
    cfg = _tiny_cfg(tmp_path / "run")
    with open_dict(cfg):
        cfg.ckpt_path = str(cut)
    _raises(
        r"cut\.ckpt: cannot read the training checkpoint \(truncated, corrupt or not a torch file: RuntimeError: "
        r"PytorchStreamReader failed",
        train,
        cfg,
    )
    with open_dict(cfg):
        cfg.ckpt_path = str(tmp_path / "none.ckpt")
    _raises(r"none\.ckpt: no such training checkpoint file", train, cfg)


def test_lightning_checkpoint_of_another_model_shape(lightning_ckpt, tmp_path):
    from omegaconf import open_dict
    from hmm2torch.experiments.train import train

    cfg = _tiny_cfg(tmp_path / "run", "model.n_states=5")
    with open_dict(cfg):
        cfg.ckpt_path = lightning_ckpt
    e = _raises(
        r"last\.ckpt: size mismatch for models\.0\.start_logits: the checkpoint has shape \(3,\), the model "
        r"\(5,\)",
        train,
        cfg,
    )
    assert not isinstance(e, RuntimeError)


def test_lightning_restore_hook_checks_shapes(lightning_ckpt, tmp_path):
    """Restoring through Trainer.fit directly (not scripts/train.py) also names file and parameter."""
    from hmm2torch.training.build import build_emission, build_model
    from hmm2torch.training.data import SimulatedDataModule
    from hmm2torch.training.lightning import EMModule, build_trainer

    ck = torch.load(lightning_ckpt, weights_only=True)
    n_classes = sum(1 for k in ck["state_dict"] if k.endswith(".start_logits"))
    dim = ck["state_dict"]["models.0.emission.means"].shape[-1]
    dm = SimulatedDataModule(
        n_classes=n_classes,
        n_states=3,
        dim=int(dim),
        n_components=1,
        n_train=6,
        n_val=0,
        min_length=8,
        max_length=12,
        batch_size=4,
        seed=1,
    )
    models = [build_model(build_emission(7, int(dim), 1, "diag", seed=c), 7) for c in range(n_classes)]
    tr = build_trainer(
        max_epochs=3, enable_progress_bar=False, default_root_dir=str(tmp_path), checkpoint_dir=str(tmp_path / "ck")
    )
    _raises(
        r"last\.ckpt: size mismatch for models\.0\.start_logits: the checkpoint has shape \(\d+,\), the model "
        r"\(7,\)",
        tr.fit,
        EMModule(models),
        datamodule=dm,
        ckpt_path=lightning_ckpt,
    )
    _raises(
        r"last\.ckpt: size mismatch for models\.0\.start_logits",
        check_training_checkpoint,
        lightning_ckpt,
        EMModule(models),
    )
    other = tmp_path / "other.ckpt"
    torch.save({"epoch": 1}, other)
    _raises(
        r"other\.ckpt: not a Lightning training checkpoint \(no 'state_dict'\)",
        check_training_checkpoint,
        str(other),
        EMModule(models),
    )


def test_truncated_lightning_checkpoint_through_build_trainer_fit(lightning_ckpt, tmp_path):
    from hmm2torch.training.build import build_emission, build_model
    from hmm2torch.training.data import SimulatedDataModule
    from hmm2torch.training.lightning import EMModule, build_trainer

    data = open(lightning_ckpt, "rb").read()
    cut = tmp_path / "cut.ckpt"
    cut.write_bytes(data[: len(data) // 3])
    ck = torch.load(lightning_ckpt, weights_only=True)
    n_classes = sum(1 for k in ck["state_dict"] if k.endswith(".start_logits"))
    dim = int(ck["state_dict"]["models.0.emission.means"].shape[-1])
    n = int(ck["state_dict"]["models.0.start_logits"].shape[0])
    dm = SimulatedDataModule(
        n_classes=n_classes, n_states=n, dim=dim, n_components=1, n_train=4, n_val=0,
        min_length=8, max_length=10, batch_size=4, seed=1,
    )  # fmt: skip
    models = [build_model(build_emission(n, dim, 1, "diag", seed=c), n) for c in range(n_classes)]
    tr = build_trainer(
        max_epochs=1, enable_progress_bar=False, default_root_dir=str(tmp_path), checkpoint_dir=str(tmp_path / "ck")
    )
    _raises(
        r"cut\.ckpt: cannot read the training checkpoint", tr.fit, EMModule(models), datamodule=dm, ckpt_path=str(cut)
    )


# ----------------------------------------------------------------------------------------
# grammars


@pytest.mark.parametrize(
    "text,match",
    [
        ("a | (b", r"^grammar: unbalanced '\(' \(no matching '\)'\) at position 4"),
        ("a )", r"^grammar: unbalanced '\)' at position 2"),
        ("a & b", r"^grammar: unexpected character '&' at position 2"),
        ("", r"^grammar: empty grammar at position 0"),
        ("( )", r"^grammar: empty group '\(\)' at position 2"),
        ("a | | b", r"^grammar: empty alternative at position 4"),
        ("*a", r"^grammar: '\*' with nothing before it at position 0"),
        ("(a?)*", r"^grammar: the body of '\*' can be empty at position 0"),
        ("a c", r"^grammar: unknown model 'c' \(known: a, b\) at position 2"),
        ("1.5 a | b", r"^grammar: branch probability 1.5 is not a probability in \[0, 1\] at position 0"),
        ("0.7 a | 0.6 b", r"^grammar: branch probabilities sum to 1.3 > 1 at position 0"),
        ("0.2 a | 0.3 b", r"^grammar: branch probabilities sum to 0.5, not 1 at position 0"),
        ("a*1", r"^grammar: a loop that never ends \('\*' with probability 1\) at position 1"),
        ("a+1.2", r"^grammar: probability of '\+' 1.2 is not a probability in \[0, 1\] at position 2"),
        ("a?1e999", r"^grammar: probability of '\?' 1e999 is not a probability in \[0, 1\] at position 2"),
    ],
)
def test_grammar_errors(text, match):
    e = _raises(match, parse_grammar, text, models=["a", "b"])
    assert isinstance(e, GrammarError) and e.text == text


def test_grammar_arguments_and_missing_models():
    _raises(r"^text: expected a string, got NoneType", parse_grammar, None)
    _raises(r"^models: expected a list of model names \(strings\), got 'ab'", parse_grammar, "a b", models="ab")
    _raises(r"^models: expected a list of model names", parse_grammar, "a", models=[1, 2])
    gen = torch.Generator().manual_seed(0)
    m = {"a": left_right(2, torch.zeros(2), "diag", gen)}
    _raises(r"^models: no model for \['b'\] used by the grammar", compile_network, parse_grammar("a b"), m)
    _raises(r"^grammar_scale: must be > 0", compile_network, parse_grammar("a"), m, grammar_scale=0.0)


# ----------------------------------------------------------------------------------------
# exported artefacts (wrong version, bad hash, wrong sensors: tests/deploy/test_export.py)


@pytest.fixture(scope="module")
def artefact(rec, tmp_path_factory):
    out = tmp_path_factory.mktemp("art")
    return export(rec, str(out), "det", max_lag=20, onnx_window=None)


def _meta_copy(artefact, tmp_path, edit, stamp=True):
    """A copy of the export with its metadata edited (and stamped again unless ``stamp`` is
    false, so the field checks behind the checksum are what the test reaches)."""
    d = tmp_path / "copy"
    shutil.copytree(os.path.dirname(artefact["metadata"]), d)
    meta = json.loads((d / "det.json").read_text())
    edit(meta)
    (d / "det.json").write_text(json.dumps(stamp_metadata(meta) if stamp else meta))
    return str(d / "det.json")


@pytest.mark.parametrize(
    "edit,match",
    [
        (lambda m: m.__setitem__("files", ["det.pt"]), r"det\.json: metadata 'files' must be an object, got list"),
        (
            lambda m: m["files"].__setitem__("torchscript", "det.pt"),
            r"det\.json: metadata files\['torchscript'\] must be "
            r"an object",
        ),
        (
            lambda m: m["files"]["torchscript"].__setitem__("path", "../det.pt"),
            r"det\.json: metadata "
            r"files\['torchscript'\] path '\.\./det\.pt' "
            r"is not a file name beside",
        ),
        (
            lambda m: m.__setitem__("sensor_names", "s0"),
            r"det\.json: metadata 'sensor_names' must be a list of strings",
        ),
        (
            lambda m: m.__setitem__("n_inputs", "4"),
            r"det\.json: metadata 'n_inputs' must be the number of sensors \(4\)",
        ),
        (lambda m: m.pop("label_names"), r"det\.json: metadata lacks 'label_names'"),
        (lambda m: m.__setitem__("format", "other"), r"det\.json: not a hmm2torch-detector artefact"),
    ],
)
def test_malformed_metadata_names_the_file(artefact, tmp_path, edit, match):
    _raises(match, load_torchscript, _meta_copy(artefact, tmp_path, edit))


def test_metadata_of_the_wrong_shape_or_encoding(tmp_path):
    for name, content in (("null.json", b"null"), ("list.json", b"[1]"), ("bytes.json", b'{"format": "\xff"}')):
        (tmp_path / name).write_bytes(content)
        _raises(
            rf"{name.replace('.', '[.]')}: (not a hmm2torch-detector artefact|corrupt metadata file)",
            read_metadata,
            str(tmp_path / name),
        )


def test_metadata_naming_a_missing_file(artefact, tmp_path):
    p = _meta_copy(artefact, tmp_path, lambda m: m["files"]["torchscript"].__setitem__("path", "gone.pt"))
    _raises(r"artefact: no file '.*gone\.pt'", load_torchscript, p)
    _raises(r"det\.json: the metadata names no ONNX file", load_detector, p, runtime="onnx")
