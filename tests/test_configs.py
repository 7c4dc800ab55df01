"""Each entry point composes its own experiments: conf/experiment/ with conf/recognize.yaml
(scripts/recognize.py), conf/train_experiment/ with conf/train.yaml (scripts/train.py); the train
root refuses the recognition experiments by name; every node with a _target_ points into
hmm2torch."""

import os

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from hmm2torch.experiments import CONFIG_DIR
from hmm2torch.experiments.train import foreign_override_message, register_configs

CONF = CONFIG_DIR


def _options(group):
    return sorted(f[:-5] for f in os.listdir(os.path.join(CONF, group)) if f.endswith(".yaml"))


def _targets(node, path=""):
    if isinstance(node, dict):
        for k, v in node.items():
            if k == "_target_":
                yield path, v
            else:
                yield from _targets(v, f"{path}.{k}")
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _targets(v, f"{path}[{i}]")


def _compose(root, overrides):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose(root, overrides=overrides)


def _assert_targets_in_hmm2torch(cfg, root):
    targets = list(_targets(OmegaConf.to_container(cfg, resolve=False)))
    for path, target in targets:
        assert str(target).startswith("hmm2torch."), (root, path, target)
    return targets


@pytest.mark.parametrize("exp", _options("experiment"))
def test_recognition_experiment_composes_with_recognize_root(exp):
    cfg = _compose("recognize", [f"experiment={exp}"])
    assert isinstance(cfg.name, str) and cfg.name
    assert _assert_targets_in_hmm2torch(cfg, "recognize")


@pytest.mark.parametrize("exp", _options("experiment"))
def test_train_root_refuses_recognition_experiments_by_name(exp):
    msg = foreign_override_message([f"experiment={exp}"], CONF)
    assert msg is not None and f"'experiment={exp}' selects a recognition experiment" in msg


@pytest.mark.parametrize("exp", _options("train_experiment"))
def test_train_experiment_composes_with_train_root(exp):
    register_configs()
    cfg = _compose("train", [f"train_experiment={exp}"])
    assert cfg.task_name == "train"
    targets = dict(_assert_targets_in_hmm2torch(cfg, "train"))
    assert targets[".training"].startswith("hmm2torch.training.lightning.")
    assert foreign_override_message([f"train_experiment={exp}"], CONF) is None


@pytest.mark.parametrize("exp", _options("train_experiment"))
def test_recognize_root_refuses_training_experiments_by_name(exp):
    from hydra.errors import MissingConfigException

    with pytest.raises(MissingConfigException, match=f"experiment/{exp}"):
        _compose("recognize", [f"experiment={exp}"])
