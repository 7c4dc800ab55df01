"""Every checkpoint the project writes loads with ``torch.load(weights_only=True)`` (tensors plus
plain data, objects rebuilt from it); old pickled checkpoints are refused with how to convert
them, and a checkpoint carrying a malicious pickle is refused without running it."""

from __future__ import annotations

import os
import runpy
import subprocess
import sys

import numpy as np
import pytest
import torch

from deploy.deploy_helpers import left_right, make_recogniser, sample_frames
from hmm2torch import HMM2, GaussianMixture
from hmm2torch.checkpoint import (
    EMISSION_KINDS,
    LegacyCheckpointError,
    check_plain,
    check_training_checkpoint,
    emission_from_spec,
    emission_spec,
    load_checkpoint,
    model_from_spec,
    model_spec,
    register_emission,
    save_checkpoint,
)
from hmm2torch.deploy import Recogniser, load_any_checkpoint, load_tracks
from hmm2torch.recognition import compile_network, parse_grammar, recognize
from hmm2torch.recognition.checkpoint import (
    FORMAT,
    FORMAT_VERSION,
    convert_checkpoint,
    grammar_spec,
    load_recognition_checkpoint,
    save_recognition_checkpoint,
)

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))


def strict_load(path):
    return torch.load(path, map_location="cpu", weights_only=True)


# ----------------------------------------------------------------------------------------
# fixtures: a small recognition checkpoint, written as the experiment writes it


@pytest.fixture(scope="module")
def parts():
    gen = torch.Generator().manual_seed(0)
    rec = make_recogniser("diag", m=1, dtype=torch.float64, seed=2)
    D = rec.network.emission.n_features
    models = {"corridor": left_right(3, torch.zeros(D), "diag", gen), "door": left_right(2, torch.ones(D), "diag", gen)}
    g = parse_grammar("corridor (door corridor)*0.6", models=list(models))
    return {
        "models": {"left": models},
        "pipelines": {"left": rec.pipeline.state_dict()},
        "grammars": {"left": g},
        "sensors": rec.sensors,
        "frame_period": 0.25,
        "config": {"name": "tiny", "recognition": {"entry_penalty": -1.0, "grammar_scale": 1.0}},
        "summary": {"rates": {"recognized": np.float64(90.0)}},
    }, rec


@pytest.fixture(scope="module")
def recognition_ckpt(parts, tmp_path_factory):
    p, _ = parts
    path = tmp_path_factory.mktemp("rc") / "checkpoint.pt"
    save_recognition_checkpoint(path, **p)
    return str(path)


def _old_pickled_checkpoint(parts, path):
    """A checkpoint as the old code wrote it: HMM2 and Grammar objects pickled."""
    p, _ = parts
    torch.save(
        {
            "format": "hmm2torch.recognition/1",
            "models": p["models"],
            "pipelines": p["pipelines"],
            "grammars": p["grammars"],
            "sensors": p["sensors"],
            "frame_period": 0.25,
            "config": p["config"],
            "summary": {"rates": {"recognized": 90.0}},
        },
        path,
    )
    return str(path)


# ----------------------------------------------------------------------------------------
# what the project writes loads with weights_only=True


def test_recognition_checkpoint_is_plain_and_rebuilds_exactly(parts, recognition_ckpt):
    p, rec = parts
    raw = strict_load(recognition_ckpt)
    check_plain(raw)
    assert raw["format"] == FORMAT and raw["format_version"] == FORMAT_VERSION
    assert raw["models"]["left"]["door"]["emission"] == {
        "kind": "gaussian_mixture",
        "n_states": 2,
        "n_components": 1,
        "n_features": 6,
        "covariance_type": "diag",
        "dtype": "float64",
    }
    ck = load_recognition_checkpoint(recognition_ckpt)
    for name, m in p["models"]["left"].items():
        back = ck["models"]["left"][name]
        assert isinstance(back, HMM2) and back.end == m.end
        for (k, a), b in zip(m.state_dict().items(), back.state_dict().values()):
            assert torch.equal(a, b), k
    g, g2 = p["grammars"]["left"], ck["grammars"]["left"]
    assert g2.names == g.names and g2.text == g.text and np.array_equal(g2.follow, g.follow)
    # the decoding network compiled from the file equals the one from the objects
    x = sample_frames(rec, 120, seed=3)
    feats = rec.pipeline(x)[None].double()
    a = recognize(compile_network(g, p["models"]["left"]), feats)
    b = recognize(compile_network(g2, ck["models"]["left"]), feats)
    assert torch.equal(a.states, b.states) and float(a.log_prob[0]) == float(b.log_prob[0])
    recs = load_tracks(recognition_ckpt)
    assert list(recs) == ["left"] and recs["left"].meta["entry_penalty"] == -1.0


def test_recogniser_checkpoint_loads_with_weights_only(tmp_path):
    rec = make_recogniser("full", m=2, dtype=torch.float32, seed=4)
    path = rec.save(str(tmp_path / "rec.pt"))
    check_plain(strict_load(path))
    back = Recogniser.load(path)
    x = sample_frames(rec, 100, seed=5)
    assert torch.equal(rec.decode(x)[1], back.decode(x)[1])
    rec.meta["bad"] = np.float32(1.0)
    with pytest.raises(ValueError, match=r"rec2\.pt\['meta'\]\['bad'\]: numpy\.float32 is not plain"):
        rec.save(str(tmp_path / "rec2.pt"))
    assert not (tmp_path / "rec2.pt").exists()


def test_model_spec_round_trip_dense_sparse_and_exit():
    gen = torch.Generator().manual_seed(1)
    em = GaussianMixture(3, 2, 2, "spherical", dtype=torch.float32, generator=gen)
    for model in (
        HMM2(3, em, topology="ergodic"),
        HMM2(3, em, topology="left_right", end="final"),
        left_right(4, torch.zeros(2), "diag", gen),
    ):
        spec = model_spec(model)
        check_plain(spec)
        back = model_from_spec(spec)
        assert back.end == model.end and back.structure.dense == model.structure.dense
        for (k, a), b in zip(model.state_dict().items(), back.state_dict().values()):
            assert torch.equal(a, b), k


def test_emission_factory_takes_one_entry_per_family():
    class Scaled(GaussianMixture):
        """A stand-in for another emission family."""

    def spec(em):
        return {"n_states": em.n_states, "n_components": em.n_components, "n_features": em.n_features}

    def build(s):
        return Scaled(s["n_states"], s["n_components"], s["n_features"], "diag", dtype=torch.float64)

    assert "scaled_test" not in EMISSION_KINDS
    register_emission("scaled_test", Scaled, spec, build)
    try:
        em = Scaled(2, 1, 3, "diag", dtype=torch.float64)
        d = emission_spec(em)
        assert d == {"kind": "scaled_test", "n_states": 2, "n_components": 1, "n_features": 3}
        model = HMM2(2, em)
        back = model_from_spec(model_spec(model))
        assert type(back.emission) is Scaled
    finally:
        del EMISSION_KINDS["scaled_test"]
    with pytest.raises(ValueError, match=r"^emission: unknown emission kind 'neural'"):
        emission_from_spec({"kind": "neural"})
    with pytest.raises(ValueError, match="has no checkpoint description"):
        emission_spec(em)


def test_lightning_checkpoints_and_models_pt_load_with_weights_only(tmp_path):
    from omegaconf import open_dict

    sys.path.insert(0, os.path.join(ROOT, "tests", "training"))
    from test_lightning_hydra import _compose
    from hmm2torch.experiments.train import train

    for name, extra in (("em", []), ("mmi", ["training=mmi"])):
        cfg = _compose(
            [
                "train_experiment=quick",
                "trainer.enable_progress_bar=false",
                "logger=none",
                "trainer.max_epochs=2",
                *extra,
            ]
        )
        with open_dict(cfg):
            cfg.paths.output_dir = str(tmp_path / name)
            cfg.paths.output_root = str(tmp_path / name)
        train(cfg)
        ckpts = sorted((tmp_path / name / "checkpoints").glob("*.ckpt"))
        assert ckpts
        for c in ckpts:
            ck = strict_load(c)
            check_plain(ck["hyper_parameters"])
            assert all(isinstance(v, (str, int, float, bool, type(None))) for v in ck["hyper_parameters"].values())
        models = strict_load(tmp_path / name / "models.pt")
        check_plain(models)
        assert models["names"] and models["state_dicts"][0]
    # and resuming goes through the safe check
    with open_dict(cfg):
        cfg.ckpt_path = str(ckpts[-1])
        cfg.trainer.max_epochs = 3
        cfg.paths.output_dir = str(tmp_path / "resumed")
    assert np.isfinite(train(cfg)["final/train/class_posterior"])


# ----------------------------------------------------------------------------------------
# refused: old pickles and malicious files


class _Marker:
    """Unpickling this creates a file (what a malicious checkpoint would do)."""

    def __init__(self, path: str) -> None:
        self.path = path

    def __reduce__(self):
        return (open, (self.path, "w"))


def _malicious_checkpoint(tmp_path):
    """A recogniser-looking file whose payload creates ``tmp_path / "pwned"`` when unpickled."""
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.pt"
    torch.save(
        {
            "format": "hmm2torch-recogniser",
            "format_version": 1,
            "payload": _Marker(str(marker)),
            "models": {},
            "pipelines": {},
            "grammars": {},
        },
        evil,
    )
    return evil, marker


def test_malicious_pickle_is_refused_and_never_runs(tmp_path):
    evil, marker = _malicious_checkpoint(tmp_path)
    loaders = [
        Recogniser.load,
        load_any_checkpoint,
        load_tracks,
        load_recognition_checkpoint,
        load_checkpoint,
        lambda p: check_training_checkpoint(p, torch.nn.Linear(1, 1)),
    ]
    for load in loaders:
        with pytest.raises(
            LegacyCheckpointError,
            match=r"evil\.pt: refused: .*pickles Python objects \((builtins|io)\.open\)"
            r".*convert_checkpoint\.py",
        ):
            load(str(evil))
        assert not marker.exists()


@pytest.mark.slow  # test_malicious_pickle_is_refused_and_never_runs checks every loader in-process
def test_malicious_pickle_is_refused_in_a_fresh_interpreter(tmp_path):
    evil, marker = _malicious_checkpoint(tmp_path)
    env = dict(os.environ, PYTHONPATH=ROOT)
    r = subprocess.run(
        [
            sys.executable,
            "-c",
            "import sys; from hmm2torch.deploy import load_tracks\n"
            "try:\n    load_tracks(sys.argv[1])\nexcept ValueError as e:\n    print(e)",
            str(evil),
        ],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
        timeout=120,
    )
    assert "refused" in r.stdout and not marker.exists(), r.stderr[-2000:]


def test_old_pickled_checkpoint_is_refused_then_converted(parts, tmp_path, monkeypatch, capsys):
    old = _old_pickled_checkpoint(parts, tmp_path / "checkpoint.pt")
    with pytest.raises(
        LegacyCheckpointError,
        match=r"checkpoint\.pt: refused: .*hmm2torch\..*convert it once .*"
        r"scripts/convert_checkpoint\.py .*checkpoint\.pt",
    ):
        load_tracks(old)
    # the script as its command line runs it (in this interpreter: no second torch import)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "argv", ["convert_checkpoint.py", old])
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_:
        runpy.run_path(os.path.join(ROOT, "scripts", "convert_checkpoint.py"), run_name="__main__")
    out, err = capsys.readouterr()
    assert exit_.value.code == 0, err[-2000:]
    new = str(tmp_path / "checkpoint.safe.pt")
    assert out.strip() == f"wrote {new}"
    check_plain(strict_load(new))
    ck = load_recognition_checkpoint(new)
    p, _ = parts
    for name, m in p["models"]["left"].items():
        for (k, a), b in zip(m.state_dict().items(), ck["models"]["left"][name].state_dict().values()):
            assert torch.equal(a, b), k
    assert ck["grammars"]["left"].names == p["grammars"]["left"].names
    assert load_any_checkpoint(new).label_names == ["corridor", "door"]
    # a file that holds something the converter does not know is not half converted
    torch.save({"thing": _Plain()}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match=r"cannot convert: .*other\.pt\['thing'\]: .*_Plain is not plain"):
        convert_checkpoint(tmp_path / "other.pt")
    assert not (tmp_path / "other.safe.pt").exists()


class _Plain:
    pass


def test_grammar_spec_is_plain(parts):
    p, _ = parts
    check_plain(grammar_spec(p["grammars"]["left"]))
    with pytest.raises(ValueError, match=r"^x\['a'\]\[1\]: builtins\.object is not plain"):
        check_plain({"a": [1, object()]}, "x")
    with pytest.raises(ValueError, match=r"^ckpt\['m'\]: hmm2torch\.model\.HMM2 is not plain"):
        check_plain({"m": p["models"]["left"]["door"]}, "ckpt")


def test_save_checkpoint_refuses_objects_before_writing(parts, tmp_path):
    p, _ = parts
    with pytest.raises(ValueError, match=r"^never\.pt\['m'\]: hmm2torch\.model\.HMM2 is not plain"):
        save_checkpoint({"m": p["models"]["left"]["door"]}, tmp_path / "never.pt")
    assert os.listdir(tmp_path) == []
