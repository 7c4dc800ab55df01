"""Posteriors on any dynamic range: data far from every mean (log-densities of -1e10 ... -1e60
a frame) and log-likelihoods far beyond float range, through every backend."""

import zlib

import numpy as np
import pytest
import torch

from hmm2torch import inference as inf

from oracles import random_model

SCALES = (1.0, 1e3, 1e5, 1e8, 1e30)
BACKENDS = ("numba", "torch")


def _setup(dtype, scale, T=2000, B=10):
    """B >= LANES / 4 sequences, so the numba backend runs its lane kernel."""
    rng = np.random.default_rng(zlib.crc32(repr((str(dtype), scale)).encode()))
    model = random_model(rng, 3, n_features=2, dtype=dtype)
    x = torch.tensor(scale * rng.normal(0, 1, (B, T, 2)), dtype=dtype)
    lengths = torch.tensor([T, T // 2 + 1, 1] + rng.integers(2, T + 1, B - 3).tolist())
    return model, x, lengths


def _densities_overflow(model, x):
    with torch.no_grad():
        return not bool(torch.isfinite(model.emission.log_prob(x)).all())


def _check_sums(gamma, lengths, tol):
    g = gamma.double()
    for b, L in enumerate(lengths.tolist()):
        s = g[b, :L].sum(-1)
        np.testing.assert_allclose(s.numpy(), 1.0, rtol=0, atol=tol)
        assert float(g[b, L:].abs().sum()) == 0


# float32 at 1e30 overflows the densities themselves: test_overflowing_densities_raise
FINITE_CASES = [
    (dt, sc) for dt in (torch.float32, torch.float64) for sc in SCALES if not (dt == torch.float32 and sc == 1e30)
]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype,scale", FINITE_CASES, ids=[f"{str(d)[-7:]}-{s:g}" for d, s in FINITE_CASES])
def test_state_posteriors_sum_to_one(dtype, scale, backend):
    model, x, lengths = _setup(dtype, scale)
    assert not _densities_overflow(model, x)
    post = model.posteriors(x, lengths, backend=backend)
    assert bool(torch.isfinite(post.log_lik).all())
    _check_sums(post.state_posteriors, lengths, 1e-6)
    np.testing.assert_allclose(post.pair_posteriors.double().sum(-1)[0, 1:].numpy(), 1.0, atol=1e-6)
    with torch.no_grad():
        params, lo = model.log_params(), model.emission.log_prob(x)
    ec = inf.expected_counts(params, lo, lengths, backend=backend)
    _check_sums(ec.state_posteriors, lengths, 1e-6)
    L = lengths.double()
    tol = (1e-6 if dtype == torch.float64 else 1e-5) * float(L.sum())  # counts summed in dtype
    B = lengths.shape[0]
    np.testing.assert_allclose(float(ec.start_counts.sum()), B, atol=1e-6)
    np.testing.assert_allclose(float(ec.trans1_counts.sum()), B - 1, atol=1e-6)
    np.testing.assert_allclose(float(ec.end2_counts.sum()), B - 1, atol=1e-6)
    np.testing.assert_allclose(float(ec.end1_counts.sum()), 1.0, atol=1e-6)
    np.testing.assert_allclose(float(ec.triple_counts.sum()), float((L - 2).clamp(min=0).sum()), atol=tol)


@pytest.mark.parametrize("backend", BACKENDS)
def test_overflowing_densities_raise(backend):
    model, x, lengths = _setup(torch.float32, 1e30)
    assert _densities_overflow(model, x)
    with pytest.raises(ValueError, match="x: the emission log-densities overflow"):
        model.posteriors(x, lengths, backend=backend)


def _exact_grid(rng, shape):
    """Small log-densities on a 2^-8 grid: adding a per-frame constant of -2^40 ... -3 * 2^40
    is exact (float64 spacing there is 2^-11)."""
    return torch.tensor(np.round(rng.normal(-3, 2, shape) * 256) / 256, dtype=torch.float64)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("topology", ("ergodic", "left_right"))
def test_posteriors_invariant_to_per_frame_shift(backend, topology):
    """Posteriors do not change when every frame's log-densities move by a constant, however
    large (here -1.1e12 to -3.3e12 a frame, log-likelihoods near -2.6e15): the shifted log_obs is
    exact, so the results must agree to rounding of O(1) numbers."""
    rng = np.random.default_rng(zlib.crc32(topology.encode()))
    model = random_model(rng, 4, topology=topology)
    B, T = 10, 1200
    lo = _exact_grid(rng, (B, T, 4))
    shift = -(2.0**40) * torch.tensor(rng.integers(1, 4, (B, T, 1)), dtype=torch.float64)
    lengths = torch.tensor([T, T, 700, 2, 1, 3, 500, 900, T, 40])
    p = model.log_params()
    with torch.no_grad():
        ref = inf.posteriors(p, lo, lengths, backend="torch")
        post = inf.posteriors(p, lo + shift, lengths, backend=backend)
        ec = inf.expected_counts(p, lo + shift, lengths, backend=backend)
        ec_ref = inf.expected_counts(p, lo, lengths, backend="torch")
    finite = torch.isfinite(ref.log_lik)
    assert bool(finite.any())
    assert bool((torch.isfinite(post.log_lik) == finite).all())
    for name in ("state_posteriors", "pair_posteriors", "triple_counts"):
        np.testing.assert_allclose(getattr(post, name).numpy(), getattr(ref, name).numpy(), atol=1e-9, err_msg=name)
    for name in ("state_posteriors", "start_counts", "trans1_counts", "triple_counts", "end1_counts", "end2_counts"):
        np.testing.assert_allclose(getattr(ec, name).numpy(), getattr(ec_ref, name).numpy(), atol=1e-8, err_msg=name)
    np.testing.assert_allclose(
        post.log_lik[finite].numpy(),
        (ref.log_lik + shift[..., 0].mul(torch.arange(T)[None] < lengths[:, None]).sum(1))[finite].numpy(),
        rtol=1e-14,
    )
