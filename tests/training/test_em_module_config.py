"""EMModule holds one EMConfig: given whole or built from the options by name."""

import dataclasses

import pytest
import torch

from hmm2torch import GaussianMixture
from hmm2torch.training.build import build_model
from hmm2torch.training.em import EMConfig
from hmm2torch.training.lightning import LIGHTNING_EM_OPTIONS, EMModule


def _models():
    return [build_model(GaussianMixture(2, 1, 2, "diag", dtype=torch.float64), 2)]


def test_em_module_holds_the_config_it_is_given_or_builds_it_from_the_options():
    config = EMConfig(tol=0.5, algorithm="viterbi", seed=3)
    assert EMModule(_models(), config=config).config is config
    by_name = EMModule(_models(), tol=0.5, algorithm="viterbi", seed=3).config
    assert by_name == config and by_name.transition_pseudocount == 0.1  # Viterbi's own default
    assert EMModule(_models()).config == EMConfig()
    run = {f.name for f in dataclasses.fields(EMConfig)} - {"n_iter", "batch_size", "mixture_schedule", "split_every"}
    assert set(LIGHTNING_EM_OPTIONS) == run


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"n_iter": 3}, "n_iter: not an option of EM training through Lightning"),
        ({"tolerance": 1e-3}, "tolerance: not an option"),
        ({"config": EMConfig(), "tol": 1e-3}, "config: give the EM options either as config or by name"),
        ({"config": EMConfig(mixture_schedule=[1, 2])}, "config: mixture_schedule is not run"),
        ({"config": {"tol": 1e-3}}, "config: expected an EMConfig"),
        ({"tol": -1.0}, "tol"),
    ],
)
def test_em_module_refuses_options_it_does_not_run(kwargs, message):
    with pytest.raises(ValueError, match=message):
        EMModule(_models(), **kwargs)
