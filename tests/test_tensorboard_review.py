"""The HParams tab as TensorBoard builds it (its own loaders and hparams backend, through
``tb_tags.hparams_experiment``): a training sweep gives one session per job named by its overrides,
the swept key marked as varying and listed first, ``hp_metric`` the first metric; two jobs' logs in
one folder keep each other's columns (no experiment summary hides them)."""

from __future__ import annotations

import logging
import os
import runpy
import sys
from pathlib import Path

import pytest
from torch.utils.tensorboard import SummaryWriter

from hmm2torch.experiments.tb_tags import hparams_experiment
from hmm2torch.training.tb import PRIMARY_METRIC, log_session

ROOT = Path(__file__).resolve().parents[1]


def _run_names(sessions):
    return [s.split("/")[-2] for s in sessions]  # <job>_<overrides>/tensorboard


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    """A two-job training sweep over data.seed (a key outside the main hparams) through the command
    (scripts/train.py in-process, Hydra's basic launcher; the environment and Hydra's job logging
    restored after it)."""
    out = tmp_path_factory.mktemp("sweep")
    root, env = logging.getLogger(), dict(os.environ)
    handlers, level = list(root.handlers), root.level
    argv = [
        "-m",
        "train_experiment=quick",
        "trainer.max_epochs=2",
        "trainer.enable_progress_bar=false",
        "data.seed=1,2",
    ]
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("HMM2_OUTPUT_ROOT", str(out / "outputs"))
        mp.chdir(out)
        mp.setattr(sys, "argv", ["train.py", *argv])
        try:
            runpy.run_path(str(ROOT / "scripts" / "train.py"), run_name="__main__")
        finally:
            for handler in set(root.handlers) - set(handlers):
                handler.close()
            root.handlers[:], root.level = handlers, level
            os.environ.clear()
            os.environ.update(env)
    return out / "outputs"


def test_a_sweep_has_one_session_per_job_with_the_swept_key_first(sweep):
    (folder,) = (sweep / "train" / "multirun").iterdir()  # the one sweep folder name
    exp, sessions = hparams_experiment(str(folder))
    assert len(sessions) == 2, sessions
    names = sorted(_run_names(sessions))  # readable: <job>_<its overrides>
    assert [n.split(",")[0] for n in names] == ["0_data.seed=1", "1_data.seed=2"], names
    assert all("train_experiment=quick" in n for n in names)
    varying = [h.name for h in exp.hparam_infos if h.differs]
    assert varying == ["data.seed"], varying  # the override, though not a main key
    assert exp.hparam_infos[0].name == "data.seed"  # varying first
    names = {h.name for h in exp.hparam_infos}
    assert {"model.n_states", "training.algorithm", "train_experiment", "trainer.max_epochs"} <= names
    tags = [m.name.tag for m in exp.metric_infos]
    assert tags[0] == PRIMARY_METRIC, tags[:3]
    assert not any(t.startswith("final/") for t in tags)  # the curves' last values, not copies


def test_the_primary_metric_is_the_jobs_objective(sweep):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    for run in (sweep / "train" / "multirun").glob("*/*/tensorboard"):
        acc = EventAccumulator(str(run))
        acc.Reload()
        hp = acc.Scalars(PRIMARY_METRIC)
        assert len(hp) == 1 and hp[0].step == 2
        assert hp[0].value == pytest.approx(acc.Scalars("train/loglik_per_frame")[-1].value, rel=1e-6)
        # one session per run: one start, no per-run experiment summary
        content = acc.PluginTagToContent("hparams")
        assert set(content) == {"_hparams_/session_start_info", "_hparams_/session_end_info"}


def test_two_jobs_in_one_logdir_keep_each_others_columns(tmp_path):
    runs = {
        "train/a": ({"model.n_states": 3, "training.algorithm": "baum_welch"}, -2.5),
        "train/b": ({"model.n_states": 5, "training.algorithm": "baum_welch"}, -2.1),
        "recognize/c": ({"hmm.n_states": 5, "recognition.entry_penalty": -20.0, "name": "indoor"}, 95.0),
    }
    for rel, (hp, primary) in runs.items():
        with SummaryWriter(str(tmp_path / rel)) as w:
            w.add_scalar("train/loglik_per_frame", primary, 3)
            log_session(w, hp, primary, step=3, group_name=rel)
    exp, sessions = hparams_experiment(str(tmp_path))
    assert sessions == sorted(runs)
    info = {h.name: h for h in exp.hparam_infos}
    assert set(info) == {"model.n_states", "training.algorithm", "hmm.n_states", "recognition.entry_penalty", "name"}
    assert info["model.n_states"].differs and not info["training.algorithm"].differs
    assert [m.name.tag for m in exp.metric_infos][0] == PRIMARY_METRIC


def test_tb_tags_shows_every_hparam_names_with_a_slash_included(tmp_path):
    from hmm2torch.experiments.tb_tags import describe

    with SummaryWriter(str(tmp_path / "run")) as w:
        w.add_scalar("test/recognized", 90.0, 2)
        log_session(w, {"hmm/n_states": 5, "em.n_iter": 3, "split": "test"}, 90.0, step=2)
    lines = describe(str(tmp_path))
    (session,) = [line for line in lines if line.startswith("  run: {")]
    assert "hmm/n_states=5" in session and "em.n_iter=3" in session and "split='test'" in session
    assert "hp_metric=90" in session
