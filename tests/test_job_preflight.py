"""Every job config is checked before any work: typos answered with the nearest valid key, the
device (``auto`` picks the GPU when one is visible), the output folder, the grammars and the
optional packages; a failed run leaves ``FAILED`` with its error in its run folder."""

from __future__ import annotations

import logging
import os
import runpy
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from hmm2torch.experiments import CONFIG_DIR
from hmm2torch.experiments.cli import check_command_line
from hmm2torch.experiments.config import RecognizeConfig, to_recognize_config
from hmm2torch.experiments.preflight import (
    check_packages,
    check_recognize_config,
    check_writable,
    config_keys,
    corpus_packages,
    resolve_accelerator,
    resolve_device,
)
from hmm2torch.experiments.train import register_configs

ROOT = Path(__file__).resolve().parents[1]


def _compose(name, *overrides):
    register_configs()
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        return compose(name, overrides=list(overrides))


@pytest.mark.parametrize("cuda", [True, False])
def test_device_auto_picks_the_gpu_when_there_is_one(monkeypatch, cuda):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: cuda)
    want = "cuda" if cuda else "cpu"
    assert resolve_device("auto") == want
    assert resolve_accelerator("auto") == ("gpu" if cuda else "cpu")
    assert RecognizeConfig().decode.device == "auto"  # the default
    assert to_recognize_config(RecognizeConfig()).decode.device == want


def test_a_cuda_device_where_there_is_none_is_refused_by_key(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ValueError, match=r"decode.device=cuda: no CUDA device"):
        resolve_device("cuda", "decode.device")
    with pytest.raises(ValueError, match=r"trainer.accelerator=gpu: no CUDA device"):
        resolve_accelerator("gpu")
    with pytest.raises(ValueError, match=r"device=tpu: expected auto, cpu"):
        resolve_device("tpu")


@pytest.mark.parametrize(
    "root,arg,near",
    [
        ("train", "model.n_stats=4", "model.n_states"),
        ("train", "trainer.max_epoch=3", "trainer.max_epochs"),
        ("train", "sed=3", "seed"),
        ("recognize", "hmm.n_stats=3", "hmm.n_states"),
        ("recognize", "em.n_itr=3", "em.n_iter"),
        ("recognize", "recognition.entry_penalti=3", "recognition.entry_penalty"),
    ],
)
def test_a_typo_gets_the_nearest_valid_key(root, arg, near):
    register_configs()
    with pytest.raises(SystemExit) as exc:
        check_command_line(root, [arg], f"hmm2-{root}")
    assert f"did you mean {near}?" in str(exc.value.code)
    check_command_line(root, [f"{near}={arg.split('=')[1]}"], f"hmm2-{root}")  # the right key passes


def test_a_typo_under_a_chosen_group_and_in_a_sweep(tmp_path):
    register_configs()
    with pytest.raises(SystemExit, match=r"did you mean corpus.n_train\?"):
        check_command_line("recognize", ["experiment=rover_8", "corpus.n_trian=3,4"], "hmm2-recognize")
    check_command_line("recognize", ["experiment=rover_8", "corpus.n_train=3,4", "+extra=1"], "hmm2-recognize")


def test_the_typed_config_names_the_nearest_key_too():
    with pytest.raises(ValueError, match=r"did you mean em.n_iter"):
        to_recognize_config({"em": {"n_itr": 3}})


def test_config_keys_descend_list_items_by_index():
    """A list item's key is its index, as an override writes it; strings are leaves."""
    node = {"a": [{"b": 1}, "xy"], "c": {"d": [3]}, "e": "text"}
    assert config_keys(node) == ["a", "a.0", "a.0.b", "a.1", "c", "c.d", "c.d.0", "e"]


_LEFT = "recognition.track_features.left.steps.1"  # indoor_dropouts: the left track's RollingMin


def _refusal(*overrides):
    with pytest.raises(SystemExit) as exc:
        check_command_line("recognize", ["experiment=indoor_dropouts", *overrides], "hmm2-recognize")
    return str(exc.value.code)


def test_a_key_of_a_list_item_is_overridden_like_a_key_of_a_mapping(tmp_path):
    """A plain override of a key a list item has passes the check, and Hydra puts the value there
    (the typed tree too): in a track's pipeline and in the top-level features."""
    register_configs()
    overrides = ["experiment=indoor_dropouts", f"{_LEFT}.window=4", "features.steps.0.window=5"]
    check_command_line("recognize", overrides, "hmm2-recognize")
    cfg = _compose("recognize", f"output_dir={tmp_path}", *overrides)
    assert cfg.recognition.track_features.left.steps[1].window == 4
    assert cfg.recognition.track_features.right.steps[1].window == 3  # the other track untouched
    assert cfg.features.steps[0].window == 5
    typed = to_recognize_config(cfg)
    assert typed.recognition.track_features["left"]["steps"][1] == {
        "_target_": "hmm2torch.features.RollingMin",
        "window": 4,
        "min_present": 1,
    }


def test_a_new_key_in_a_list_item_needs_plus_as_in_a_mapping(tmp_path):
    """A key a list item lacks is refused by name, with the ``+`` form that adds it, as a key a
    plain mapping lacks (Hydra refuses both without ``+``); with ``+`` it lands, and a later plain
    override of the added key passes."""
    from hydra.errors import ConfigCompositionException

    register_configs()
    for key in (f"{_LEFT}.reach", "corpus.n_runs"):
        msg = _refusal(f"{key}=4")
        assert f"'{key}' is not a key of this config" in msg
        assert f"(+{key}=VALUE adds a new key to {key.rpartition('.')[0]})" in msg
        with pytest.raises(ConfigCompositionException, match=rf"Could not override '{key}'"):
            _compose("recognize", "experiment=indoor_dropouts", f"{key}=4")
    overrides = ["experiment=indoor_dropouts", f"+{_LEFT}.reach=4"]
    check_command_line("recognize", overrides, "hmm2-recognize")
    assert _compose("recognize", *overrides).recognition.track_features.left.steps[1].reach == 4
    overrides.append(f"{_LEFT}.reach=6")
    check_command_line("recognize", overrides, "hmm2-recognize")
    assert _compose("recognize", *overrides).recognition.track_features.left.steps[1].reach == 6


def test_the_other_refusals_of_list_items_and_typed_nodes_stay(tmp_path):
    """An index past the end of a list and a key of a typed node are refused by name; the typed
    node gets no ``+`` hint (the job refuses its unknown keys even with ``+``), nor a root key."""
    register_configs()
    msg = _refusal("recognition.track_features.left.steps.7.window=4")
    assert "'recognition.track_features.left.steps.7.window' is not a key of this config" in msg
    msg = _refusal("em.n_iters=4")
    assert "'em.n_iters' is not a key of this config; did you mean em.n_iter?" in msg and "+" not in msg
    with pytest.raises(SystemExit) as exc:  # a plain root: its top-level keys are the command's own
        check_command_line("simulate", ["out_dirr=x"], "hmm2-simulate")
    assert str(exc.value.code) == "hmm2-simulate: 'out_dirr' is not a key of this config; did you mean out_dir?"
    with pytest.raises(ValueError, match=r"em.n_iters: not a key of PlaceEMConfig"):
        to_recognize_config(_compose("recognize", f"output_dir={tmp_path}", "+em.n_iters=4"))


def test_a_bad_grammar_is_refused_before_training(tmp_path):
    cfg = _compose("recognize", f"output_dir={tmp_path}", 'recognition.grammar.left="(corridor | door"')
    with pytest.raises(ValueError, match=r"^recognition.grammar.left: "):
        check_recognize_config(cfg)
    check_recognize_config(_compose("recognize", f"output_dir={tmp_path}"))  # the shipped one parses


def test_an_output_folder_that_cannot_be_written_is_refused(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(ValueError, match=r"output_dir=.*file/run: the output folder cannot be written"):
        check_writable(blocker / "run", "output_dir")
    check_writable(tmp_path / "new" / "run", "output_dir")
    assert (tmp_path / "new" / "run").is_dir()


def test_optional_packages_of_the_corpus_are_checked(monkeypatch):
    assert corpus_packages({"_target_": "hmm2torch.corpora.loaders.table_corpus", "path": "logs/a.parquet"}) == {
        "pyarrow": "corpus.path"
    }
    assert corpus_packages({"_target_": "hmm2torch.corpora.loaders.table_corpus", "path": "logs/a.csv"}) == {}
    monkeypatch.setitem(sys.modules, "pyarrow", None)
    with pytest.raises(ValueError, match=r"corpus.path: needs the package pyarrow.*hmm2torch\[corpora\]"):
        check_packages({"pyarrow": "corpus.path"})


def test_a_failed_run_leaves_failed_with_its_error(tmp_path, monkeypatch):
    """scripts/train.py run in-process (the environment and Hydra's job logging restored after it)."""
    monkeypatch.setenv("HMM2_OUTPUT_ROOT", str(tmp_path / "out"))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "argv", ["train.py", "data=arrays", "data.path=missing.npz"])
    root, env = logging.getLogger(), dict(os.environ)
    handlers, level = list(root.handlers), root.level
    try:
        with pytest.raises(SystemExit) as failed_run:
            runpy.run_path(str(ROOT / "scripts" / "train.py"), run_name="__main__")
    finally:
        for handler in set(root.handlers) - set(handlers):
            handler.close()
        root.handlers[:], root.level = handlers, level
        os.environ.clear()
        os.environ.update(env)
    assert failed_run.value.code not in (None, 0)
    (failed,) = (tmp_path / "out").rglob("FAILED")
    text = failed.read_text()
    assert text.startswith("ValueError: data.path=missing.npz: no such file")
    assert "Traceback" in text
    assert not list((tmp_path / "out").rglob("*.ckpt"))
