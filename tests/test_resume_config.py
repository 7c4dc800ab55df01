"""Resuming restores the run's own config: ``ckpt_path=<run folder or a checkpoint in it>`` puts the
run's recorded overrides first and the command line's on top (train and recognize); a training run
folder resumes from its ``checkpoints/last.ckpt``."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from hmm2torch.experiments.cli import resume_command_line

ROOT = Path(__file__).resolve().parents[1]


def _run_folder(tmp_path, overrides, ckpt=True):
    run = tmp_path / "run"
    (run / ".hydra").mkdir(parents=True)
    (run / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(overrides))
    if ckpt:
        (run / "checkpoints" / "left").mkdir(parents=True)
        (run / "checkpoints" / "last.ckpt").write_bytes(b"x")
        (run / "checkpoints" / "left" / "iter002.ckpt").write_bytes(b"x")
    return run


def test_train_from_a_run_folder_restores_its_overrides_and_its_last_checkpoint(tmp_path):
    run = _run_folder(tmp_path, ["model.n_states=4", "trainer.max_epochs=2", "model=ergodic"])
    argv = resume_command_line([f"ckpt_path={run}", "trainer.max_epochs=5"], "hmm2-train")
    assert argv == [
        "model.n_states=4",
        "model=ergodic",
        f"ckpt_path={run}/checkpoints/last.ckpt",
        "trainer.max_epochs=5",
    ]


def test_from_a_checkpoint_file_inside_the_run(tmp_path):
    run = _run_folder(tmp_path, ["experiment=indoor", "em.n_iter=3", "ckpt_path=old"])
    ck = run / "checkpoints" / "left" / "iter002.ckpt"
    argv = resume_command_line([f"ckpt_path={ck}"], "hmm2-recognize")
    assert argv == ["experiment=indoor", "em.n_iter=3", f"ckpt_path={ck}"]  # its own ckpt_path dropped


def test_recognize_keeps_a_run_folder_and_the_command_line_wins(tmp_path):
    run = _run_folder(tmp_path, ["experiment=indoor", "em.n_iter=3"])
    argv = resume_command_line([f"ckpt_path={run}", "experiment=rover_8"], "hmm2-recognize")
    assert argv == ["em.n_iter=3", f"ckpt_path={run}", "experiment=rover_8"]


def test_nothing_changes_without_a_run_folder(tmp_path):
    (tmp_path / "a.ckpt").write_bytes(b"x")
    for argv in (["model.n_states=3"], [f"ckpt_path={tmp_path / 'a.ckpt'}"], ["ckpt_path=last"], ["ckpt_path=null"]):
        assert resume_command_line(argv, "hmm2-train") == argv


def test_a_training_run_folder_without_last_ckpt_is_refused(tmp_path):
    run = _run_folder(tmp_path, ["model.n_states=4"], ckpt=False)
    with pytest.raises(SystemExit, match=r"ckpt_path=.*run: a run folder without checkpoints/last.ckpt"):
        resume_command_line([f"ckpt_path={run}"], "hmm2-train")


def _train(cwd, *args):
    r = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "train.py"), "trainer.enable_progress_bar=false", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=900,
        env=dict(os.environ, PYTHONPATH=str(ROOT), HMM2_OUTPUT_ROOT=str(cwd / "out")),
    )
    assert r.returncode == 0, r.stderr[-3000:]
    return r


@pytest.mark.slow
def test_train_resumed_from_its_run_folder_alone_continues_its_own_config(tmp_path):
    _train(tmp_path, "train_experiment=quick", "model.n_states=4", "trainer.max_epochs=2")
    (first,) = (tmp_path / "out" / "train" / "runs").iterdir()
    _train(tmp_path, f"ckpt_path={first}", "trainer.max_epochs=3")
    second = next(p for p in (tmp_path / "out" / "train" / "runs").iterdir() if p != first)
    cfg = yaml.safe_load((second / ".hydra" / "config.yaml").read_text())
    assert cfg["model"]["n_states"] == 4 and cfg["data"]["n_train"] == 12  # the run's own, not the defaults
    assert cfg["trainer"]["max_epochs"] == 3  # the command line on top
    saved = torch.load(second / "models.pt", weights_only=False)
    assert len(saved["history"][0]) == 3  # two iterations restored, one more trained
