"""The train root (conf/train.yaml, scripts/train.py): typed Hydra composition, train(cfg),
TensorBoard read back, checkpoints per EM iteration, killed and resumed runs, callbacks, Lightning
EM equality with fit, DDP, sweeps, --help and the refusal of other entry points' groups."""

import os
import runpy
import subprocess
import sys

import lightning as L
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from omegaconf import DictConfig, OmegaConf, open_dict

from hmm2torch.experiments import CONFIG_DIR
from hmm2torch.experiments.train import (
    TRAIN_GROUPS,
    check_root_keys,
    foreign_override_message,
    register_configs,
)

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
CONF = CONFIG_DIR
GROUPS = ("data", "model", "emission", "training", "trainer", "logger", "callbacks")

register_configs()


def _compose(overrides=(), hydra=False):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose("train", overrides=list(overrides), return_hydra_config=hydra)


def _options(group):
    return sorted(f[:-5] for f in os.listdir(os.path.join(CONF, group)) if f.endswith(".yaml"))


def _targets(node):
    if isinstance(node, DictConfig):
        node = OmegaConf.to_container(node, resolve=False)
    if isinstance(node, dict):
        for k, v in node.items():
            if k == "_target_":
                yield v
            else:
                yield from _targets(v)


@pytest.mark.parametrize("group", GROUPS + ("train_experiment",))
def test_every_group_option_composes(group):
    for opt in _options(group):
        over = [f"{group}={opt}"] + (["data.path=x.npz"] if opt == "arrays" else [])
        cfg = _compose(over)
        targets = list(_targets(cfg))
        assert targets and all(str(t).startswith("hmm2torch.") for t in targets), targets
        for g in ("data", "model", "emission", "training", "trainer", "logger"):
            assert str(cfg[g]._target_).startswith("hmm2torch."), (g, cfg[g])


def test_defaults_come_from_the_signatures():
    from hmm2torch.training.em import EMConfig

    cfg = _compose()
    em = EMConfig()
    for key in ("tol", "variance_floor", "min_occupancy", "dead_components", "init_iter"):
        assert cfg.training[key] == getattr(em, key), key
    assert cfg.trainer.max_epochs == 20 and cfg.callbacks.checkpoint.save_top_k == -1


def test_unknown_or_misplaced_keys_fail_naming_the_key():
    with pytest.raises(ConfigCompositionException, match="bogus"):
        _compose(["training.bogus=1"])
    with pytest.raises(ConfigCompositionException, match="n_train"):
        _compose(["data=arrays", "data.path=x.npz", "data.n_train=3"])
    with pytest.raises(ConfigCompositionException, match="seed"):
        _compose(["training.seed=abc"])  # typed: an int
    cfg = _compose(["+em.n_iter=3"])  # '+' opens the struct ...
    with pytest.raises(ValueError, match="^em: not an option of scripts/train.py"):
        check_root_keys(cfg)  # ... the job refuses the key


def test_other_entry_points_groups_are_refused_by_name():
    msg = foreign_override_message(["trainer.max_epochs=2", "experiment=indoor"], CONF)
    assert msg.startswith("scripts/train.py: 'experiment=indoor' selects a recognition experiment")
    assert "train_experiment=NAME" in msg and "quick" in msg
    msg = foreign_override_message(["+corpus=rover"], CONF)
    assert "'+corpus=rover' sets 'corpus', a config group of another entry point" in msg
    assert foreign_override_message(["train_experiment=quick", "-m", "model.n_states=2,3"], CONF) is None


@pytest.mark.parametrize("launcher", ["local", "slurm"])
def test_launcher_configs_compose(launcher):
    cfg = _compose([f"hydra/launcher={launcher}"], hydra=True)
    assert "Launcher" in cfg.hydra.launcher._target_


def test_sweep_experiment_composes():
    cfg = _compose(["train_experiment=sweep"], hydra=True)
    assert set(cfg.hydra.sweeper.params) == {"model.n_states", "emission.n_components"}
    assert "joblib" in cfg.hydra.launcher._target_.lower()


def _tiny(tmp_path, extra=()):
    cfg = _compose(["train_experiment=quick", "trainer.enable_progress_bar=false", *extra])
    with open_dict(cfg):
        cfg.paths.output_dir = str(tmp_path)
        cfg.paths.output_root = str(tmp_path)
    return cfg


def _read_tensorboard(run_dir):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir / "tensorboard"), size_guidance={"scalars": 0, "images": 0})
    acc.Reload()
    steps = {t: [e.step for e in acc.Scalars(t)] for t in acc.Tags()["scalars"]}
    images = {t: [e.step for e in acc.Images(t)] for t in acc.Tags()["images"]}
    return acc, steps, images


def test_train_cfg_tiny_run_tensorboard_and_checkpoints(tmp_path):
    from tensorboard.plugins.hparams import plugin_data_pb2

    from hmm2torch.experiments.train import train

    metrics = train(_tiny(tmp_path, ["training.tol=0"]))
    assert metrics["final/iterations"] == 3
    assert torch.isfinite(torch.tensor(metrics["final/train/loglik_per_frame"]))
    assert sorted(os.listdir(tmp_path / "checkpoints")) == ["iter001.ckpt", "iter002.ckpt", "iter003.ckpt", "last.ckpt"]
    assert (tmp_path / "models.pt").exists()
    acc, steps, images = _read_tensorboard(tmp_path)
    per_iter = {t for t in steps if t != "hp_metric"}
    expected = {"train/loglik_per_frame", "train/loglik", "val/loglik_per_frame"} | {
        f"{kind}/{c}"
        for c in ("class0", "class1")
        for kind in (
            "train/loglik",
            "train/loglik_per_frame",
            "val/loglik_per_frame",
            "train/safeguards/floored_variances",
            "train/safeguards/non_updated_states",
            "train/safeguards/non_updated_rows",
            "train/safeguards/reseeded_components",
        )
    }
    assert per_iter == expected, per_iter ^ expected
    for t in per_iter:  # step = EM iteration
        assert steps[t] == [1, 2, 3], (t, steps[t])
    assert steps["hp_metric"] == [3]
    assert images == {"durations/class0": [3], "durations/class1": [3]}
    content = acc.PluginTagToContent("hparams")
    assert "_hparams_/experiment" not in content  # TensorBoard builds the columns from the sessions
    start = plugin_data_pb2.HParamsPluginData.FromString(content["_hparams_/session_start_info"])
    assert start.session_start_info.hparams["model.n_states"].number_value == 3


def test_train_gradient_mmi_tiny_run(tmp_path):
    from hmm2torch.experiments.train import train

    metrics = train(_tiny(tmp_path, ["training=mmi", "trainer.max_epochs=4"]))
    assert "final/train/class_posterior" in metrics


class KillAtEpoch(L.Callback):
    """Raises at the start of epoch ``epoch`` (0-based), i.e. after ``epoch`` EM iterations."""

    def __init__(self, epoch: int):
        self.epoch = epoch

    def on_train_epoch_start(self, trainer, pl_module):
        if trainer.current_epoch == self.epoch:
            raise RuntimeError(f"killed before EM iteration {self.epoch + 1}")


def _lightning_em(tmp_path, epochs, ckpt=None, tol=0.0, callbacks=()):
    from hmm2torch.training.build import build_emission, build_model
    from hmm2torch.training.data import SimulatedDataModule
    from hmm2torch.training.lightning import EMModule, build_trainer

    dm = SimulatedDataModule(
        n_classes=2,
        n_states=3,
        dim=2,
        n_components=2,
        n_train=10,
        n_val=0,
        min_length=10,
        max_length=20,
        batch_size=4,
        seed=5,
    )
    models = [build_model(build_emission(3, 2, 2, "full", seed=c), 3) for c in range(2)]
    mod = EMModule(models, tol=tol, seed=0)
    tr = build_trainer(
        max_epochs=epochs,
        enable_progress_bar=False,
        default_root_dir=str(tmp_path),
        checkpoint_dir=str(tmp_path / "ckpt"),
        callbacks=list(callbacks),
    )
    tr.fit(mod, datamodule=dm, ckpt_path=ckpt)
    return dm, mod


def _assert_same_models(a, b, tol=1e-12):
    for ma, mb in zip(a.models, b.models):
        for (k, va), vb in zip(ma.state_dict().items(), mb.state_dict().values()):
            torch.testing.assert_close(va, vb, rtol=tol, atol=tol, msg=k)


def test_lightning_em_equals_fit(tmp_path):
    from hmm2torch.training import fit_many
    from hmm2torch.training.build import build_emission, build_model

    dm, mod = _lightning_em(tmp_path, 4)
    assert mod.trainer.global_step == 4  # one step per EM iteration
    models = [build_model(build_emission(3, 2, 2, "full", seed=c), 3) for c in range(2)]
    xs, ls = zip(*[dm.class_data(c) for c in range(2)])
    fit_many(models, list(xs), list(ls), n_iter=4, tol=0.0, seed=0)
    for a, b in zip(models, mod.models):
        for (k, va), vb in zip(a.state_dict().items(), b.state_dict().values()):
            torch.testing.assert_close(va, vb, rtol=1e-9, atol=1e-9, msg=k)


def test_resume_from_checkpoint_matches_uninterrupted(tmp_path):
    _, full = _lightning_em(tmp_path / "a", 5)
    _lightning_em(tmp_path / "b", 2)
    _, resumed = _lightning_em(tmp_path / "b", 5, ckpt=str(tmp_path / "b" / "ckpt" / "last.ckpt"))
    assert len(resumed.history[0]) == 5
    _assert_same_models(full, resumed)


def test_killed_run_keeps_one_checkpoint_per_iteration_and_resumes_from_any(tmp_path):
    _, full = _lightning_em(tmp_path / "full", 4)
    killed = tmp_path / "killed"
    with pytest.raises(RuntimeError, match="before EM iteration 3"):
        _lightning_em(killed, 4, callbacks=[KillAtEpoch(2)])
    assert sorted(os.listdir(killed / "ckpt")) == ["iter001.ckpt", "iter002.ckpt", "last.ckpt"]
    for name in ("iter001.ckpt", "iter002.ckpt"):
        _, resumed = _lightning_em(tmp_path / f"from_{name}", 4, ckpt=str(killed / "ckpt" / name))
        assert [r["iteration"] for r in resumed.history[0]] == [1, 2, 3, 4]
        assert resumed.trainer.global_step == 4
        _assert_same_models(full, resumed)


@pytest.mark.parametrize(
    "kw, files",
    [
        ({"save_top_k": 1}, ["iter004.ckpt", "last.ckpt"]),
        ({"every_n_epochs": 2}, ["iter002.ckpt", "iter004.ckpt", "last.ckpt"]),
        ({"save_top_k": 0}, ["last.ckpt"]),
    ],
)
def test_checkpoint_callback_options(tmp_path, kw, files):
    from hmm2torch.training.lightning import build_checkpoint

    _lightning_em(tmp_path, 4, callbacks=[build_checkpoint(str(tmp_path / "top"), **kw)])
    assert sorted(os.listdir(tmp_path / "top")) == files
    assert not (tmp_path / "ckpt").exists()  # it replaced the default one


def test_early_stopping_on_the_per_frame_gain(tmp_path):
    from hmm2torch.training.lightning import build_early_stopping

    # a gain of 10 nats per frame is never reached: the second iteration stops the run
    _, mod = _lightning_em(tmp_path, 6, callbacks=[build_early_stopping(min_delta=10.0)])
    assert len(mod.history[0]) == 2
    _, mod = _lightning_em(tmp_path / "b", 6, callbacks=[build_early_stopping(min_delta=0.0, patience=3)])
    assert len(mod.history[0]) == 6
    with pytest.raises(ValueError, match="patience"):
        build_early_stopping(patience=0)


def test_early_stopping_config(tmp_path):
    from hmm2torch.experiments.train import train

    metrics = train(
        _tiny(
            tmp_path,
            [
                "callbacks=early_stopping",
                "trainer.max_epochs=8",
                "training.tol=0",
                "callbacks.early_stopping.min_delta=10",
                "callbacks.early_stopping.patience=1",
            ],
        )
    )
    assert metrics["final/iterations"] == 2


def _run_script(args, cwd, timeout=120):
    env = dict(os.environ, HMM2_OUTPUT_ROOT=str(cwd / "outputs"), PYTHONPATH=ROOT)
    return subprocess.run(
        [sys.executable, os.path.join(ROOT, "scripts", "train.py"), *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


TINY = [
    "train_experiment=quick",
    "trainer.enable_progress_bar=false",
    "logger=none",
    "trainer.max_epochs=3",
    "training.tol=0",
    "data.batch_size=3",
]


@pytest.mark.slow  # the same cli.train: its --help groups are checked in-process by tests/test_job_help.py
def test_script_help_lists_only_training_groups(tmp_path):
    r = _run_script(["--help"], tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    groups = r.stdout.split("== Configuration groups ==")[1].split("== Config ==")[0]
    listed = [line.split(":")[0] for line in groups.splitlines() if ": " in line]
    assert listed == list(TRAIN_GROUPS), listed
    assert "corpus" not in r.stdout and "recognition" not in r.stdout


def test_script_refuses_a_recognition_experiment(tmp_path, monkeypatch):
    """scripts/train.py in-process: the refusal is its exit message (status 1)."""
    monkeypatch.setenv("HMM2_OUTPUT_ROOT", str(tmp_path / "outputs"))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "argv", ["train.py", "experiment=indoor"])
    with pytest.raises(SystemExit) as refused:
        runpy.run_path(os.path.join(ROOT, "scripts", "train.py"), run_name="__main__")
    assert isinstance(refused.value.code, str)  # printed to stderr with exit status 1
    assert "'experiment=indoor' selects a recognition experiment" in refused.value.code
    assert not (tmp_path / "outputs").exists()


def test_script_logs_each_line_once(tmp_path):
    run_dir = tmp_path / "run"
    r = _run_script([*TINY, "training.variance_floor=0.9", f"hydra.run.dir={run_dir}"], tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    out = r.stdout + r.stderr
    assert out.count("`Trainer.fit` stopped") == 0, out[-3000:]  # Lightning's INFO lines are off in the job
    assert out.count("kernels ready") == 1 and out.count("final metrics") == 1, out[-3000:]  # each line once
    floored = [line for line in out.splitlines() if "variance(s) floored" in line]
    assert len(floored) == 2 and all(" in 3 of 3 iterations" in line for line in floored), floored
    assert f"outputs in {run_dir}" in out
    assert sorted(os.listdir(run_dir / "checkpoints")) == ["iter001.ckpt", "iter002.ckpt", "iter003.ckpt", "last.ckpt"]


@pytest.mark.slow
def test_ddp_two_processes_equal_one_process(tmp_path):
    """Slow: the default suite keeps DDP exactness in
    ``tests/test_ddp_training.py::test_every_module_under_ddp_equals_one_process``."""
    outs = {}
    for name, extra in (("one", []), ("ddp", ["trainer=ddp"])):
        run_dir = tmp_path / name
        r = _run_script([*TINY, *extra, f"hydra.run.dir={run_dir}"], tmp_path)
        assert r.returncode == 0, r.stderr[-3000:]
        outs[name] = torch.load(run_dir / "models.pt", weights_only=False)
    for a, b in zip(outs["one"]["state_dicts"], outs["ddp"]["state_dicts"]):
        for k in a:
            torch.testing.assert_close(a[k], b[k], rtol=1e-9, atol=1e-9, msg=k)


@pytest.mark.slow  # test_a_sweep_with_a_long_override_list_runs_every_job runs a two-job sweep through this launcher
def test_multirun_sweep_with_joblib_launcher(tmp_path):
    sweep = tmp_path / "sweep"
    r = _run_script(
        [
            "-m",
            *TINY,
            "trainer.max_epochs=2",
            "model.n_states=2,3",
            "emission.n_components=1,2",
            "hydra/launcher=local",
            f"hydra.sweep.dir={sweep}",
        ],
        tmp_path,
        timeout=240,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    done = sorted(p.parent.name.split("_")[0] for p in sweep.glob("*/models.pt"))  # <job>_<overrides>
    assert done == ["0", "1", "2", "3"]
    assert all("model.n_states=" in p.parent.name for p in sweep.glob("*/models.pt"))
    shapes = set()
    for p in sweep.glob("*/models.pt"):
        sd = torch.load(p, weights_only=False)["state_dicts"][0]
        shapes.add(tuple(sd["emission.weight_logits"].shape))
    assert shapes == {(2, 1), (2, 2), (3, 1), (3, 2)}


def test_sweep_job_folder_names_stay_below_the_file_system_limit():
    from hmm2torch.experiments.cli import SWEEP_NAME_BYTES, sweep_job_dirname

    assert sweep_job_dirname(3, "model.n_states=2") == "3_model.n_states=2"  # short names as Hydra's
    assert sweep_job_dirname(0, "") == "0_"
    long_a = ",".join(f"training.key_{i}=value_é{i}" for i in range(40))
    long_b = long_a.replace("value_é39", "value_é38")
    a, b = sweep_job_dirname(7, long_a), sweep_job_dirname(7, long_b)
    assert len(a.encode()) <= SWEEP_NAME_BYTES and len(b.encode()) <= SWEEP_NAME_BYTES
    assert a != b and a.startswith("7_training.key_0=value_é0,")  # same start, the hash tells them apart
    assert a == sweep_job_dirname(7, long_a)


def test_a_sweep_with_a_long_override_list_runs_every_job(tmp_path):
    """Hydra's ``<job>_<overrides>`` folder of a long override list is longer than 255 bytes;
    the jobs run and write into shortened, distinct folders."""
    sweep = tmp_path / "sweep"
    long_overrides = [
        "data.n_train=8",
        "data.n_val=2",
        "data.min_length=10",
        "data.max_length=12",
        "data.separation=3.0",
        "model.topology=left_right",
        "emission.covariance_type=diag",
        "training.variance_floor=0.01",
        "training.min_variance=0.000001",
        "training.min_occupancy=1.0",
        "training.min_component_occupancy=0.5",
        "trainer.log_every_n_steps=1",
        "trainer.max_epochs=1",
    ]
    args = ["-m", *TINY, *long_overrides, "model.n_states=2,3", "hydra/launcher=local", f"hydra.sweep.dir={sweep}"]
    assert len(",".join(a for a in args[1:-2])) > 255
    r = _run_script(args, tmp_path, timeout=240)
    assert r.returncode == 0, r.stderr[-3000:]
    done = sorted(p.parent.name for p in sweep.glob("*/models.pt"))
    assert len(done) == 2 and done[0].startswith("0_") and done[1].startswith("1_"), done
    assert all(len(name.encode()) <= 200 and "~" in name for name in done), done
