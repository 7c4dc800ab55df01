"""Multi-process jobs and Hydra launchers: trainer=ddp under a sweep launcher that cannot start
its processes is refused before any job runs, naming the launcher to use; one cluster setting
drives both hydra/launcher=slurm and trainer=slurm."""

import os
import runpy
import subprocess
import sys

import pytest
from hydra import compose, initialize_config_dir

from hmm2torch.experiments import CONFIG_DIR
from hmm2torch.experiments.distributed import launcher_refusal, processes_per_job
from hmm2torch.experiments.train import register_configs
from ddp_launch import ROOT, free_port, worker_env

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


def test_script_refuses_a_ddp_sweep_before_any_job(tmp_path, monkeypatch):
    """scripts/train.py (in-process) refuses a trainer=ddp sweep under the local launcher from its
    command-line check, before Hydra starts (its main is never called) and before any job."""
    from hmm2torch.experiments import cli

    def hydra_main():
        raise AssertionError("Hydra started: the sweep was not refused from the command line")

    monkeypatch.setattr(cli, "_train", hydra_main)
    monkeypatch.setenv("HMM2_OUTPUT_ROOT", str(tmp_path / "outputs"))
    monkeypatch.chdir(tmp_path)
    sweep = ["-m", "train_experiment=quick", "model.n_states=2,3", f"hydra.sweep.dir={tmp_path / 'sweep'}"]
    for launcher in (["hydra/launcher=local"], []):  # the local launcher, Hydra's basic one
        monkeypatch.setattr(sys, "argv", ["train.py", *sweep, "trainer=ddp", *launcher])
        with pytest.raises(SystemExit) as refused:
            runpy.run_path(os.path.join(ROOT, "scripts", "train.py"), run_name="__main__")
        assert str(refused.value.code).startswith("train: "), refused.value.code
        assert "hydra/launcher=slurm trainer=slurm" in str(refused.value.code), refused.value.code
    assert not (tmp_path / "sweep").exists() and not (tmp_path / "outputs").exists()  # no job was started
    # where the group choices alone do not decide (a trainer key overridden), the sweep's own check does
    monkeypatch.setattr(sys, "argv", ["train.py", *sweep, "trainer=ddp", "trainer.devices=1"])
    with pytest.raises(AssertionError, match="Hydra started"):
        runpy.run_path(os.path.join(ROOT, "scripts", "train.py"), run_name="__main__")


def test_the_sweep_callback_refuses_what_the_command_line_check_leaves():
    """The Hydra callback every sweep of the train root runs before its first job
    (``hydra.callbacks.launcher_check``) exits with the refusal for a DDP trainer set key by key."""
    from hydra.utils import instantiate

    cfg = _compose(["trainer.strategy=ddp", "trainer.devices=2", "hydra/launcher=local"])
    callback = instantiate(cfg.hydra.callbacks.launcher_check)
    with pytest.raises(SystemExit) as refused:
        callback.on_multirun_start(cfg)
    assert str(refused.value.code).startswith("train: ") and "hydra/launcher=slurm trainer=slurm" in str(
        refused.value.code
    )
    callback.on_multirun_start(_compose(["hydra/launcher=local"]))  # one process per job: it runs


TINY = [
    "train_experiment=quick",
    "trainer.enable_progress_bar=false",
    "logger=none",
    "trainer.max_epochs=3",
    "training.tol=0",
    "data.batch_size=3",
]


@pytest.mark.slow
def test_srun_launch_of_the_train_job_with_trainer_slurm_equals_one_process(tmp_path):
    """scripts/train.py trainer=slurm cluster.tasks_per_node=2, started twice with the variables
    srun sets for 2 tasks on one node, writes the models of one process. Slow: the default suite
    keeps DDP exactness in ``test_ddp_training.py::test_every_module_under_ddp_equals_one_process``
    and the cluster settings in ``test_one_cluster_setting_drives_launcher_and_trainer``."""
    import torch

    def env(**extra):
        return worker_env(master=False, HMM2_OUTPUT_ROOT=str(tmp_path / "outputs"), **extra)

    script = os.path.join(ROOT, "scripts", "train.py")
    one = subprocess.run(
        [sys.executable, script, *TINY, f"hydra.run.dir={tmp_path / 'one'}"],
        cwd=tmp_path,
        env=env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert one.returncode == 0, one.stderr[-3000:]
    port = str(free_port())
    slurm = dict(
        SLURM_JOB_ID="4243",
        SLURM_JOB_NAME="hmm2-train",
        SLURM_NTASKS="2",
        SLURM_NTASKS_PER_NODE="2",
        SLURM_NNODES="1",
        SLURM_NODELIST="localhost",
        SLURM_NODEID="0",
        MASTER_ADDR="127.0.0.1",
        MASTER_PORT=port,
    )
    cmd = [
        sys.executable,
        script,
        *TINY,
        "trainer=slurm",
        "cluster.tasks_per_node=2",
        f"hydra.run.dir={tmp_path / 'srun'}",
    ]
    procs = [
        subprocess.Popen(
            cmd,
            cwd=tmp_path,
            env=env(**slurm, SLURM_PROCID=str(r), SLURM_LOCALID=str(r)),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for r in range(2)
    ]
    try:
        errs = [p.communicate(timeout=300)[1] for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    assert all(p.returncode == 0 for p in procs), "\n".join(e[-3000:] for e in errs)
    a = torch.load(tmp_path / "one" / "models.pt", weights_only=False)["state_dicts"]
    b = torch.load(tmp_path / "srun" / "models.pt", weights_only=False)
    assert b["config"]["trainer"]["devices"] == 2 and b["config"]["trainer"]["num_nodes"] == 1
    for sa, sb in zip(a, b["state_dicts"]):
        for k in sa:
            torch.testing.assert_close(sb[k], sa[k], rtol=1e-10, atol=1e-10, msg=k)


@pytest.mark.slow
@pytest.mark.parametrize("training", ["em", "gradient"])
def test_train_job_with_unequal_shards_and_batch_counts_equals_one_process(tmp_path, training):
    """15 sequences on 2 processes: shards of 8 and 7, 2 and 1 batches of 7 (the second process
    ends with an empty batch); one process with batches of 14 sees the same global batches.
    Slow: the default suite keeps unequal shards under DDP in
    ``test_ddp_training.py::test_every_module_under_ddp_equals_one_process``.
    Gradient training by SGD: Adam's first steps from the EM-initialised (stationary) point
    divide gradients of round-off size by their own magnitude, which turns a 1e-16 difference in
    summation order into a 1e-3 one in the parameters."""
    import torch

    env = dict(os.environ, HMM2_OUTPUT_ROOT=str(tmp_path / "outputs"), PYTHONPATH=ROOT, OMP_NUM_THREADS="1")
    tiny = [o for o in TINY if training == "em" or not o.startswith("training.")]
    base = [*tiny, "data.n_classes=3", "data.n_train=5", "data.n_val=0", f"training={training}", "trainer.max_epochs=2"]
    base += ["training.optimizer=sgd"] if training == "gradient" else []
    models = {}
    for name, extra in (("one", ["data.batch_size=14"]), ("ddp", ["trainer=ddp", "data.batch_size=7"])):
        r = subprocess.run(
            [
                sys.executable,
                os.path.join(ROOT, "scripts", "train.py"),
                *base,
                *extra,
                f"hydra.run.dir={tmp_path / name}",
            ],
            cwd=tmp_path,
            env=env,
            capture_output=True,
            text=True,
            timeout=400,
        )
        assert r.returncode == 0, r.stderr[-3000:]
        models[name] = torch.load(tmp_path / name / "models.pt", weights_only=False)["state_dicts"]
    tol = 1e-10 if training == "em" else 1e-6
    for a, b in zip(models["one"], models["ddp"]):
        for k in a:
            torch.testing.assert_close(b[k], a[k], rtol=tol, atol=tol, msg=k)
