"""Every experiment config composes with the root config of the script that runs it
(conf/train.yaml for scripts/train.py, conf/recognize.yaml for scripts/recognize.py), and every
node with a _target_ points into hmm2torch."""

import os

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

CONF = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "conf"))
EXPERIMENTS = sorted(f[:-5] for f in os.listdir(os.path.join(CONF, "experiment")) if f.endswith(".yaml"))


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


@pytest.mark.parametrize("exp", EXPERIMENTS)
def test_experiment_composes_with_its_root(exp):
    composed = []
    for root in ("train", "recognize"):
        with initialize_config_dir(config_dir=CONF, version_base="1.3"):
            try:
                cfg = compose(root, overrides=[f"experiment={exp}"])
            except Exception:
                continue
        composed.append(root)
        for path, target in _targets(OmegaConf.to_container(cfg, resolve=False)):
            assert str(target).startswith("hmm2torch."), (root, path, target)
    assert composed, f"experiment={exp} composes with neither conf/train.yaml nor conf/recognize.yaml"
