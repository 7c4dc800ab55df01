"""Bad input to the model and to training: one test per case; every failure is a ValueError
naming the argument, and a fit that fails leaves the model exactly as it was."""

from __future__ import annotations

import pytest
import torch

from hmm2torch import HMM2, GaussianMixture
from hmm2torch.training import fit
from hmm2torch.training.build import build_emission, build_model
from hmm2torch.training.gradient import fit_gradient


def _snapshot(model):
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def _assert_unchanged(model, snap):
    state = model.state_dict()
    assert state.keys() == snap.keys()
    for k, v in state.items():
        assert torch.equal(v, snap[k]), k


def _exit_model():
    """3-state left-right model with explicit exits, exit only out of the last state."""
    em = GaussianMixture.from_params(
        torch.ones(3, 1), torch.arange(3.0).reshape(3, 1, 1) * 3, torch.ones(3, 1, 1), dtype=torch.float64
    )
    t1 = torch.tensor([[0.5, 0.5, 0.0], [0.0, 0.5, 0.5], [0.0, 0.0, 0.5]])
    t2 = torch.zeros(3, 3, 3)
    for i in range(3):
        t2[i, 0, :2] = 0.5
        t2[i, 1, 1:] = 0.5
        t2[i, 2, 2] = 0.5
    exit1 = torch.tensor([0.0, 0.0, 0.5])
    exit2 = torch.zeros(3, 3)
    exit2[:, 2] = 0.5
    return HMM2.from_params(torch.tensor([1.0, 0, 0]), t1, t2, em, end="exit", exit1=exit1, exit2=exit2)


def _exit_data(n=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    T = 9
    x = torch.cat([torch.full((n, 3, 1), 0.0), torch.full((n, 3, 1), 3.0), torch.full((n, 3, 1), 6.0)], 1).double()
    return x + 0.3 * torch.randn(x.shape, generator=g, dtype=torch.float64), torch.full((n,), T)


def test_zero_exit_probabilities_are_structural_zeros():
    m = _exit_model()
    assert m.exit1.tolist()[:2] == [0.0, 0.0]
    # a one-frame sequence can only exit from state 0, whose exit is a structural zero
    x = torch.zeros(1, 1, 1, dtype=torch.float64)
    assert float(m.log_likelihood(x)) == float("-inf")
    vit = m.viterbi(x)
    assert vit.states.tolist() == [[-1]] and float(vit.log_prob) == float("-inf")
    # an exit out of state 1 is a structural zero too: a path ending in state 1 is impossible
    x2 = torch.tensor([[[0.0], [3.0]]], dtype=torch.float64)
    assert float(m.log_likelihood(x2)) == float("-inf")


@pytest.mark.parametrize("algorithm", ["baum_welch", "viterbi"])
def test_em_keeps_zero_exits_zero(algorithm):
    m = _exit_model()
    x, ln = _exit_data()
    fit(m, x, ln, algorithm=algorithm, n_iter=3, tol=0.0, init="none")
    assert m.exit1[:2].tolist() == [0.0, 0.0]
    assert bool((m.exit2[:, :2] == 0).all())
    assert float(m.exit1[2]) > 0


def test_gradient_training_keeps_zero_exits_zero():
    m = _exit_model()
    x, ln = _exit_data()
    fit_gradient([m], x, ln, n_steps=5, lr=0.1)
    assert m.exit1[:2].tolist() == [0.0, 0.0]
    assert bool((m.exit2[:, :2] == 0).all())


def test_fit_without_usable_sequence_raises_and_leaves_the_model():
    m = build_model(build_emission(5, 2, 1, "diag"), 5, topology="left_right", end="final")
    snap = _snapshot(m)
    x = torch.randn(3, 4, 2, dtype=torch.float64)
    with pytest.raises(
        ValueError,
        match=r"x: no usable sequence.*shorter than the model's "
        r"shortest path of 5 frames",
    ):
        m.fit(x, torch.tensor([4, 3, 2]), n_iter=2)
    _assert_unchanged(m, snap)


def test_fit_of_one_frame_on_an_exit_model_raises():
    m = build_model(build_emission(3, 1, 1, "diag"), 3, topology="left_right", end="exit")
    snap = _snapshot(m)
    with pytest.raises(ValueError, match="no usable sequence"):
        m.fit(torch.zeros(1, 1, 1, dtype=torch.float64), torch.tensor([1]), n_iter=2)
    _assert_unchanged(m, snap)


def test_constant_feature_without_any_floor_is_refused_before_the_fit():
    m = build_model(build_emission(2, 2, 1, "full"), 2, topology="ergodic")
    snap = _snapshot(m)
    x = torch.randn(4, 10, 2, dtype=torch.float64)
    x[..., 0] = 1.0
    with pytest.raises(ValueError, match=r"x: feature\(s\) \[0\] are constant"):
        m.fit(x, n_iter=2, variance_floor=0.0, min_variance=0.0)
    _assert_unchanged(m, snap)


def test_a_fit_that_fails_midway_restores_the_model():
    m = build_model(build_emission(2, 2, 2, "diag"), 2, topology="ergodic")
    snap = _snapshot(m)
    x = torch.randn(6, 12, 2, dtype=torch.float64)

    def stop(it, ll, report):
        if it == 2:
            raise RuntimeError("stop here")

    with pytest.raises(RuntimeError, match="stop here"):
        m.fit(x, n_iter=4, tol=0.0, callback=stop, mixture_schedule=[2, 3], split_every=1)
    assert m.emission.n_components == 2
    _assert_unchanged(m, snap)


def test_unknown_covariance_type_is_named():
    with pytest.raises(ValueError, match="covariance_type: unknown 'banana'"):
        GaussianMixture.from_params(
            torch.ones(2, 1), torch.zeros(2, 1, 3), torch.ones(2, 1, 3), covariance_type="banana"
        )


@pytest.mark.parametrize("method", ["log_likelihood", "posteriors", "viterbi"])
def test_overflowing_densities_raise_instead_of_a_silent_minus_inf(method):
    em = GaussianMixture.from_params(torch.ones(3, 1), torch.zeros(3, 1, 2), torch.ones(3, 1, 2), dtype=torch.float32)
    m = HMM2.from_params(torch.full((3,), 1 / 3), torch.full((3, 3), 1 / 3), torch.full((3, 3, 3), 1 / 3), em)
    x = torch.full((1, 20, 2), 1e30, dtype=torch.float32)
    with pytest.raises(ValueError, match="x: the emission log-densities overflow at sequence 0"):
        getattr(m, method)(x)


def test_no_usable_sequence_names_the_model_being_trained():
    from hmm2torch.training.em import fit, fit_many

    x = torch.randn(3, 4, 2, dtype=torch.float64)
    m = build_model(build_emission(5, 2, 1, "diag"), 5, topology="left_right", end="final")
    with pytest.raises(ValueError, match=r"^x: no usable sequence for 'door': all 3 are shorter"):
        fit(m, x, torch.tensor([4, 3, 2]), name="door", n_iter=2)
    ok = build_model(build_emission(2, 2, 1, "diag"), 2, topology="left_right", end="final")
    with pytest.raises(ValueError, match=r"^xs\[1\]: no usable sequence for 'corridor'"):
        fit_many(
            [ok, m], [x, x], [torch.tensor([4, 4, 4]), torch.tensor([4, 3, 2])], names=["wall", "corridor"], n_iter=2
        )
    with pytest.raises(ValueError, match=r"^x: no usable sequence: all 3"):  # no name given: none invented
        fit(m, x, torch.tensor([4, 3, 2]), n_iter=2)
