"""The end-to-end experiment on a tiny simulated indoor corpus (Hydra config composition)."""

import os
import re

import pytest
from hydra import compose, initialize_config_dir
from hmm2torch.experiments import CONFIG_DIR

CONF = CONFIG_DIR


@pytest.mark.parametrize(
    "exp, extra",
    [
        ("indoor", ["corpus.n_train=6", "corpus.n_test=2"]),
        ("indoor", ["corpus.n_train=6", "corpus.n_test=2", "recognition=indoor_per_side"]),
        # four of its eight states (its two components kept): the same job on a quarter of the state pairs
        ("rover_8", ["corpus.n_train=10", "corpus.n_test=4", "validation.folds=null", "hmm.n_states=4"]),
    ],
)
def test_experiment_end_to_end(tmp_path, capsys, exp, extra):
    from hmm2torch.experiments.recognize import run

    with initialize_config_dir(config_dir=os.path.abspath(CONF), version_base="1.3"):
        cfg = compose(
            "recognize",
            overrides=[
                f"experiment={exp}",
                "em.n_iter=2",
                "em.embedded_iter=1",
                "recognition.penalty_sweep=[0.0,-10.0]",
            ]
            + extra,
        )
    from omegaconf import OmegaConf, open_dict

    with open_dict(cfg):
        cfg.output_dir = str(tmp_path)
    OmegaConf.resolve(cfg)
    res = run(cfg)
    out = capsys.readouterr().out
    assert "rows: recognised, columns: true" in out and "paper" in out and "Inserted" in out
    assert (tmp_path / "checkpoint.pt").exists() and (tmp_path / "tables" / f"{exp}.json").exists()
    assert any(p.startswith("events") for p in os.listdir(tmp_path / "tensorboard"))
    t = res.table.totals
    assert t["seen"] > 0 and t["recognized"] + t["substituted"] + t["deleted"] == t["seen"]


@pytest.mark.parametrize("node, key", [("hmm", "n_state"), ("em", "n_iters"), ("recognition", "tolerence")])
def test_a_misspelt_model_or_em_key_is_refused_by_name(tmp_path, node, key):
    from hydra.errors import ConfigCompositionException
    from omegaconf import OmegaConf, open_dict

    from hmm2torch.experiments.recognize import run

    with initialize_config_dir(config_dir=os.path.abspath(CONF), version_base="1.3"):
        with pytest.raises(ConfigCompositionException, match=key):  # by Hydra, at composition
            compose("recognize", overrides=["experiment=indoor", f"{node}.{key}=3"])
        cfg = compose("recognize", overrides=["experiment=indoor", f"+{node}.{key}=3"])  # forced in: by the job
    with open_dict(cfg):
        cfg.output_dir = str(tmp_path)
    OmegaConf.resolve(cfg)
    with pytest.raises(ValueError, match=key):
        run(cfg)
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize(
    "override, key", [("em.n_iter=many", "em.n_iter"), ("validation.only=perhaps", "validation.only")]
)
def test_a_value_of_the_wrong_type_is_refused_by_name(override, key):
    from hydra.errors import ConfigCompositionException

    with initialize_config_dir(config_dir=os.path.abspath(CONF), version_base="1.3"):
        with pytest.raises(ConfigCompositionException, match=re.escape(key)):
            compose("recognize", overrides=["experiment=indoor", override])


def test_every_default_lives_in_the_schema_once():
    """recognize.yaml holds no value of its own: the composed defaults are the dataclasses'."""
    from omegaconf import OmegaConf

    from hmm2torch.experiments.config import RecognizeConfig

    with initialize_config_dir(config_dir=os.path.abspath(CONF), version_base="1.3"):
        cfg = compose("recognize", overrides=["experiment=indoor"])
    schema = OmegaConf.structured(RecognizeConfig)
    for key in ("hmm", "em", "decode", "validation", "study"):
        assert OmegaConf.to_container(cfg[key]) == OmegaConf.to_container(schema[key]), key
    assert cfg.em.n_iter == RecognizeConfig().em.n_iter
