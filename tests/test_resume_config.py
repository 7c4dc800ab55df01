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


def _recognize_run_folder(tmp_path, overrides):
    """A fake recognition run folder: its overrides and, per track, checkpoints saved at a step."""
    run = _run_folder(tmp_path, overrides, ckpt=False)
    for track, files in {"left": {"iter001.ckpt": 1, "last.ckpt": 2}, "right": {"last.ckpt": 3}}.items():
        (run / "checkpoints" / track).mkdir(parents=True)
        for name, step in files.items():
            torch.save({"global_step": step}, run / "checkpoints" / track / name)
    return run


def _typed(argv):
    from hydra import compose, initialize_config_dir

    from hmm2torch.experiments import CONFIG_DIR
    from hmm2torch.experiments.config import to_recognize_config
    from hmm2torch.experiments.train import register_configs

    register_configs()
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        cfg = compose("recognize", overrides=argv)
    cfg.output_dir = "unused"  # ${hydra:runtime.output_dir} resolves inside a Hydra run only
    return to_recognize_config(cfg)


@pytest.mark.parametrize("given", ["folder", "file"])
def test_recognize_resumed_restores_the_run_config_and_each_track_checkpoint(tmp_path, given):
    from hmm2torch.experiments.recognize.train import resume_checkpoint

    run = _recognize_run_folder(tmp_path, ["experiment=indoor", "corpus.n_train=5", "em.n_iter=4", "hmm.n_states=3"])
    spec = run if given == "folder" else run / "checkpoints" / "left" / "iter001.ckpt"
    cfg = _typed(resume_command_line([f"ckpt_path={spec}", "em.n_iter=6"], "hmm2-recognize"))
    assert cfg.name == "indoor" and cfg.corpus["n_train"] == 5 and cfg.hmm.n_states == 3  # the run's own
    assert cfg.em.n_iter == 6  # the command line on top
    left = resume_checkpoint(cfg.ckpt_path, "left")
    right = resume_checkpoint(cfg.ckpt_path, "right")
    # a file resumes its own track from it, the other tracks as from the run folder
    assert left == str(run / "checkpoints" / "left" / ("last.ckpt" if given == "folder" else "iter001.ckpt"))
    assert right == str(run / "checkpoints" / "right" / "last.ckpt")


def test_a_checkpoint_file_outside_a_run_checkpoints_folder_is_refused(tmp_path):
    from hmm2torch.experiments.recognize.train import resume_checkpoint

    torch.save({"global_step": 1}, tmp_path / "a.ckpt")
    with pytest.raises(ValueError, match=r"a.ckpt is not in a run's checkpoints/<track>/ folder"):
        resume_checkpoint(str(tmp_path / "a.ckpt"), "left")


# A recognition job interrupted (as by Ctrl-C) at the start of EM iteration ``epoch + 1`` of
# ``track``: its iteration ``epoch`` is checkpointed, the job fails.
INTERRUPTED = r"""
import sys
from hmm2torch.experiments import cli
from hmm2torch.training.lightning import modules

track, epoch = sys.argv[1], int(sys.argv[2])
start = modules.EMModule.on_train_epoch_start
def interrupted(self):
    if self.scope == track and self.current_epoch == epoch:
        raise KeyboardInterrupt
    start(self)
modules.EMModule.on_train_epoch_start = interrupted
sys.argv = ["hmm2-recognize"] + sys.argv[3:]
cli.recognize()
"""

TINY = [
    "experiment=indoor",
    "corpus.n_train=5",
    "corpus.n_test=2",
    "validation.n_runs=1",
    "em.n_iter=2",
    "hmm.n_states=3",
    "logger=none",
]


def _recognize(tmp_path, *args, interrupt=None):
    runs = tmp_path / "out" / "recognize" / "indoor"
    before = set(runs.iterdir()) if runs.is_dir() else set()
    command = [sys.executable, "-c", INTERRUPTED, *interrupt] if interrupt else [str(ROOT / "scripts" / "recognize.py")]
    r = subprocess.run(
        [*([] if interrupt else [sys.executable]), *command, *args],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=900,
        env=dict(os.environ, PYTHONPATH=str(ROOT), HMM2_OUTPUT_ROOT=str(tmp_path / "out")),
    )
    (run,) = set(runs.iterdir()) - before
    return r, run


def _rates(run):
    import json

    return json.loads((run / "summary.json").read_text())["rates_percent"]


@pytest.mark.slow
def test_recognize_resumed_from_an_interrupted_run_alone_equals_the_uninterrupted_run(tmp_path):
    r, whole = _recognize(tmp_path, *TINY)
    assert r.returncode == 0, r.stderr[-3000:]
    r, stopped = _recognize(tmp_path, *TINY, interrupt=("right", "1"))
    assert r.returncode != 0 and not (stopped / "summary.json").exists()  # it stopped early ...
    ckpts = stopped / "checkpoints"
    assert (ckpts / "right" / "iter001.ckpt").is_file() and not (ckpts / "right" / "iter002.ckpt").exists()
    for spec in (stopped, ckpts / "right" / "iter001.ckpt"):  # ... and resumes by its folder or its file alone
        r, resumed = _recognize(tmp_path, f"ckpt_path={spec}")
        assert r.returncode == 0, r.stderr[-3000:]
        assert "resuming" in r.stdout
        cfg = yaml.safe_load((resumed / ".hydra" / "config.yaml").read_text())
        assert cfg["corpus"]["n_train"] == 5 and cfg["hmm"]["n_states"] == 3 and cfg["em"]["n_iter"] == 2
        assert _rates(resumed) == _rates(whole)
        assert not (resumed / "checkpoints" / "right" / "iter001.ckpt").exists()  # restored, not retrained
        assert (resumed / "checkpoints" / "right" / "iter002.ckpt").is_file()


def test_the_embedded_passes_resume_only_when_the_track_trained_no_further(tmp_path):
    from hmm2torch.experiments.recognize.train import TrainContext, _embedded_resume

    run = _recognize_run_folder(tmp_path, ["experiment=indoor"])
    (run / "checkpoints" / "left" / "embedded").mkdir()
    torch.save({"global_step": 4}, run / "checkpoints" / "left" / "embedded" / "last.ckpt")
    ctx = TrainContext(str(tmp_path / "new"), resume={"left": str(run / "checkpoints" / "left" / "last.ckpt")})
    ctx.ckpt_path = str(run)
    assert _embedded_resume(ctx, "left", 2) == str(run / "checkpoints" / "left" / "embedded" / "last.ckpt")
    # EM went on past the checkpoint (em.n_iter raised): the earlier passes began from other models
    assert _embedded_resume(ctx, "left", 3) is None
    assert _embedded_resume(ctx, "right", 3) is None  # the track did not resume
