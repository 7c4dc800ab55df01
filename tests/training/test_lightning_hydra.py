"""Hydra composition, train(cfg), Lightning EM equality with fit, resume, DDP, sweeps."""
import os
import subprocess
import sys

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf, open_dict

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
CONF = os.path.join(ROOT, "conf")
GROUPS = ("data", "model", "emission", "training", "trainer", "logger")


def _compose(overrides=(), hydra=False):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose("train", overrides=list(overrides), return_hydra_config=hydra)


def _options(group):
    return sorted(f[:-5] for f in os.listdir(os.path.join(CONF, group)) if f.endswith(".yaml"))


def _recognition_experiment(opt: str) -> bool:
    """conf/experiment/ also holds the recognition experiments (roots of conf/recognize.yaml,
    run by scripts/recognize.py); they compose there, the rest with conf/train.yaml."""
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        try:
            compose("recognize", overrides=[f"experiment={opt}"])
        except Exception:
            return False
    return True


@pytest.mark.parametrize("group", GROUPS + ("experiment",))
def test_every_group_option_composes(group):
    for opt in _options(group):
        if group == "experiment" and _recognition_experiment(opt):
            continue
        over = [f"{group}={opt}"] + (["data=simulated"] if opt != "arrays" else ["data.path=x"])
        if group == "data":
            over = [f"data={opt}"] + (["data.path=x.npz"] if opt == "arrays" else [])
        cfg = _compose(over)
        for g in GROUPS:
            node = cfg.get(g)
            if node is not None:
                assert str(node._target_).startswith("hmm2torch."), (g, node._target_)


@pytest.mark.parametrize("launcher", ["local", "slurm"])
def test_launcher_configs_compose(launcher):
    cfg = _compose([f"hydra/launcher={launcher}"], hydra=True)
    assert "Launcher" in cfg.hydra.launcher._target_


def test_sweep_experiment_composes():
    cfg = _compose(["experiment=sweep"], hydra=True)
    assert set(cfg.hydra.sweeper.params) == {"model.n_states", "emission.n_components"}
    assert "joblib" in cfg.hydra.launcher._target_.lower()


def _tiny(tmp_path, extra=()):
    cfg = _compose(["experiment=quick", "trainer.enable_progress_bar=false", *extra])
    with open_dict(cfg):
        cfg.paths.output_dir = str(tmp_path)
        cfg.paths.log_dir = str(tmp_path)
    return cfg


def test_train_cfg_tiny_run(tmp_path):
    from hmm2torch.train import train
    metrics = train(_tiny(tmp_path))
    assert metrics["final/iterations"] == 3
    assert torch.isfinite(torch.tensor(metrics["final/loglik_per_frame/total"]))
    assert (tmp_path / "checkpoints" / "last.ckpt").exists()
    assert (tmp_path / "models.pt").exists()
    events = list((tmp_path / "tensorboard").glob("events.out.tfevents*"))
    assert events
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    tags = set()
    for e in events:
        acc = EventAccumulator(str(e))
        acc.Reload()
        tags |= set(acc.Tags()["scalars"]) | set(acc.Tags()["images"])
    for t in ("loglik/class0", "loglik_per_frame/class0", "em/floored_variances/class0",
              "em/non_updated_states/class0", "durations/class0"):
        assert t in tags, (t, tags)


def test_train_gradient_mmi_tiny_run(tmp_path):
    from hmm2torch.train import train
    metrics = train(_tiny(tmp_path, ["training=mmi", "trainer.max_epochs=4"]))
    assert "final/train/class_posterior" in metrics


def _lightning_em(tmp_path, epochs, ckpt=None, tol=0.0):
    import lightning as L
    from hmm2torch.training.build import build_emission, build_model
    from hmm2torch.training.data import SimulatedDataModule
    from hmm2torch.training.lightning import EMModule, build_trainer
    dm = SimulatedDataModule(n_classes=2, n_states=3, dim=2, n_components=2, n_train=10,
                             n_val=0, min_length=10, max_length=20, batch_size=4, seed=5)
    models = [build_model(build_emission(3, 2, 2, "full", seed=c), 3) for c in range(2)]
    mod = EMModule(models, tol=tol, seed=0)
    tr = build_trainer(max_epochs=epochs, enable_progress_bar=False, default_root_dir=str(tmp_path),
                       checkpoint_dir=str(tmp_path / "ckpt"))
    tr.fit(mod, datamodule=dm, ckpt_path=ckpt)
    return dm, mod


def test_lightning_em_equals_fit(tmp_path):
    from hmm2torch.training import fit_many
    from hmm2torch.training.build import build_emission, build_model
    dm, mod = _lightning_em(tmp_path, 4)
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
    for a, b in zip(full.models, resumed.models):
        for (k, va), vb in zip(a.state_dict().items(), b.state_dict().values()):
            torch.testing.assert_close(va, vb, rtol=1e-12, atol=1e-12, msg=k)


def _run_script(args, cwd, timeout=120):
    env = dict(os.environ, PROJECT_ROOT=str(cwd), PYTHONPATH=ROOT)
    return subprocess.run([sys.executable, os.path.join(ROOT, "scripts", "train.py"), *args],
                          cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


TINY = ["experiment=quick", "trainer.enable_progress_bar=false", "logger=none",
        "trainer.max_epochs=3", "training.tol=0", "data.batch_size=3"]


def test_ddp_two_processes_equal_one_process(tmp_path):
    outs = {}
    for name, extra in (("one", []), ("ddp", ["trainer=ddp"])):
        run_dir = tmp_path / name
        r = _run_script([*TINY, *extra, f"hydra.run.dir={run_dir}"], tmp_path)
        assert r.returncode == 0, r.stderr[-3000:]
        outs[name] = torch.load(run_dir / "models.pt", weights_only=False)
    for a, b in zip(outs["one"]["state_dicts"], outs["ddp"]["state_dicts"]):
        for k in a:
            torch.testing.assert_close(a[k], b[k], rtol=1e-9, atol=1e-9, msg=k)


def test_multirun_sweep_with_joblib_launcher(tmp_path):
    sweep = tmp_path / "sweep"
    r = _run_script(["-m", *TINY, "trainer.max_epochs=2", "model.n_states=2,3",
                     "emission.n_components=1,2", "hydra/launcher=local",
                     f"hydra.sweep.dir={sweep}"], tmp_path, timeout=240)
    assert r.returncode == 0, r.stderr[-3000:]
    done = sorted(p.parent.name for p in sweep.glob("*/models.pt"))
    assert done == ["0", "1", "2", "3"]
    shapes = set()
    for p in sweep.glob("*/models.pt"):
        sd = torch.load(p, weights_only=False)["state_dicts"][0]
        shapes.add(tuple(sd["emission.weight_logits"].shape))
    assert shapes == {(2, 1), (2, 2), (3, 1), (3, 2)}
