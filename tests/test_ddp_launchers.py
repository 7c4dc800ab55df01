"""Multi-process jobs and Hydra launchers: trainer=ddp under a sweep launcher that cannot start
its processes is refused before any job runs, naming the launcher to use; one cluster setting
drives both hydra/launcher=slurm and trainer=slurm."""

import os
import subprocess
import sys

import pytest
from hydra import compose, initialize_config_dir

from hmm2torch.experiments import CONFIG_DIR
from hmm2torch.experiments.distributed import launcher_refusal, processes_per_job
from hmm2torch.experiments.train import register_configs

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
register_configs()


def _compose(overrides=()):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        return compose("train", overrides=list(overrides), return_hydra_config=True)


def test_one_cluster_setting_drives_launcher_and_trainer():
    cfg = _compose(
        [
            "hydra/launcher=slurm",
            "trainer=slurm",
            "cluster.nodes=3",
            "cluster.tasks_per_node=4",
            "cluster.gpus_per_task=1",
            "cluster.partition=gpu",
            "cluster.time_min=90",
        ]
    )
    launcher, trainer = cfg.hydra.launcher, cfg.trainer
    assert (launcher.nodes, launcher.tasks_per_node) == (trainer.num_nodes, trainer.devices) == (3, 4)
    assert (launcher.gpus_per_task, launcher.partition, launcher.timeout_min) == (1, "gpu", 90)
    assert processes_per_job(trainer) == 12
    assert launcher_refusal(trainer, launcher) is None


@pytest.mark.parametrize("launcher", ["local", "basic", "submitit_local"])
def test_ddp_under_a_local_sweep_launcher_is_refused_naming_slurm(launcher):
    over = ["trainer=ddp"] + ([f"hydra/launcher={launcher}"] if launcher != "basic" else [])
    cfg = _compose(over)
    msg = launcher_refusal(cfg.trainer, cfg.hydra.launcher)
    assert msg is not None and "hydra/launcher=slurm trainer=slurm" in msg, msg
    assert launcher_refusal(_compose(over[1:]).trainer, cfg.hydra.launcher) is None  # one process: fine
    assert launcher_refusal(cfg.trainer, cfg.hydra.launcher, multirun=False) is None  # no sweep: fine


def test_slurm_launcher_with_a_trainer_that_disagrees_is_refused():
    cfg = _compose(["hydra/launcher=slurm", "trainer=ddp", "cluster.tasks_per_node=4"])
    msg = launcher_refusal(cfg.trainer, cfg.hydra.launcher)
    assert msg is not None and "use trainer=slurm" in msg and "devices=2" in msg, msg
    cfg = _compose(["hydra/launcher=slurm", "trainer=cpu", "cluster.tasks_per_node=2"])
    assert "use trainer=slurm" in launcher_refusal(cfg.trainer, cfg.hydra.launcher)


def test_script_refuses_a_ddp_sweep_before_any_job(tmp_path):
    env = dict(os.environ, HMM2_OUTPUT_ROOT=str(tmp_path / "outputs"), PYTHONPATH=ROOT)
    r = subprocess.run(
        [
            sys.executable,
            os.path.join(ROOT, "scripts", "train.py"),
            "-m",
            "train_experiment=quick",
            "trainer=ddp",
            "model.n_states=2,3",
            "hydra/launcher=local",
            f"hydra.sweep.dir={tmp_path / 'sweep'}",
        ],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode != 0
    assert "hydra/launcher=slurm trainer=slurm" in r.stderr, r.stderr[-3000:]
    assert not list((tmp_path / "sweep").glob("*/models.pt"))
    assert not list((tmp_path / "sweep").glob("0"))  # no job was started
