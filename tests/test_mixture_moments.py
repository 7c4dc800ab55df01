"""The one-pass statistics kernel (``density_kernels.mixture_moments``) against explicit float64
sums, its parallel kernel against its serial twin, and the thread policy that picks one."""

import numpy as np
import pytest
import torch

from hmm2torch import density_kernels, numba_jit

pytestmark = pytest.mark.skipif(not density_kernels.HAVE_NUMBA, reason="numba not installed")


def explicit(x, g, resp, center, full):
    """(s0, s1, s2) by numpy in float64: weights g[f, n] resp[f, n, m] of y = x - center."""
    y = x.astype(np.float64) - center.astype(np.float64)
    w = g.astype(np.float64) if resp is None else (g[:, :, None] * resp).reshape(x.shape[0], -1)
    s2 = np.einsum("fk,fd,fe->kde", w, y, y) if full else np.einsum("fk,fd->kd", w, y * y)[..., None]
    return w.sum(0), w.T @ y, s2


def run(kernel, x, g, resp, center, full, n_parts):
    N, D = g.shape[1], x.shape[1]
    K = N * (1 if resp is None else resp.shape[2])
    s0, s1, s2 = np.zeros(K), np.zeros((K, D)), np.zeros((K, D, D if full else 1))
    r = np.zeros((0, N, 1)) if resp is None else resp
    kernel(x, center, g, r, n_parts, full, s0, s1, s2)
    return s0, s1, s2


@pytest.mark.parametrize("full", [True, False])
@pytest.mark.parametrize("M", [1, 3])
@pytest.mark.parametrize("parallel", [False, True])
def test_statistics_equal_explicit_sums(full, M, parallel):
    """float64, relative 1e-10: centred frames, weights of both signs, zero rows (padding) and a
    state without weight, frames not a multiple of the block, several parts."""
    rng = np.random.default_rng(7 + M + 2 * full)
    F, N, D = 1500, 4, 6
    x = rng.normal(2.0, 1.5, (F, D))
    g = rng.normal(0, 1, (F, N))
    g[1200:] = 0.0
    g[:, 2] = 0.0
    resp = rng.dirichlet(np.ones(M), (F, N)) if M > 1 else None
    center = rng.normal(0, 1, D)
    kernel = density_kernels.mixture_moments if parallel else density_kernels.mixture_moments.serial
    got = run(kernel, x, g, resp, center, full, 4)
    for a, b in zip(got, explicit(x, g, resp, center, full)):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-10 * np.abs(b).max())
    assert np.all(got[0].reshape(N, M)[2] == 0.0)


def test_serial_and_parallel_agree_to_rounding():
    """The same blocks and parts: the parallel kernel and its serial twin agree to rounding (the
    compiler may split the block sums over SIMD lanes differently in the two)."""
    rng = np.random.default_rng(11)
    F, N, M, D = 2100, 3, 2, 7
    x = rng.normal(0, 1, (F, D))
    g = rng.random((F, N))
    resp = rng.dirichlet(np.ones(M), (F, N))
    zero = np.zeros(D)
    a = run(density_kernels.mixture_moments, x, g, resp, zero, True, 3)
    b = run(density_kernels.mixture_moments.serial, x, g, resp, zero, True, 3)
    for u, v in zip(a, b):
        np.testing.assert_allclose(u, v, rtol=1e-13, atol=1e-13 * np.abs(v).max())


def test_float32_frames_sum_in_float64():
    """float32 frames and weights, arithmetic in float32 per block: close to the float64 sums."""
    rng = np.random.default_rng(13)
    x = rng.normal(0, 1, (3000, 6)).astype(np.float32)
    g = rng.random((3000, 2)).astype(np.float32)
    center = x.mean(0)
    got = density_kernels.mixture_statistics(x, g, None, True, center)
    for a, b in zip(got, explicit(x, g, None, center, True)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5 * np.abs(b).max())


def test_thread_policy_takes_the_serial_twin_when_cores_are_busy(monkeypatch):
    kernel = density_kernels.mixture_moments
    monkeypatch.setattr(numba_jit, "num_threads", lambda: 2)
    monkeypatch.setattr(density_kernels, "cores_busy", lambda: False)
    assert density_kernels.launch_robust(kernel, 1e9, 4) is kernel
    assert density_kernels.launch_robust(kernel, 1e9, 4, parallel_work=1e10) is kernel.serial
    assert density_kernels.launch_robust(kernel, 10.0, 4) is kernel.serial
    monkeypatch.setattr(density_kernels, "cores_busy", lambda: True)
    assert density_kernels.launch_robust(kernel, 1e9, 4) is kernel.serial


def test_cores_busy_reads_the_load_average(monkeypatch):
    monkeypatch.setattr(density_kernels, "_CPU_COUNT", 2)
    monkeypatch.setattr(numba_jit, "num_threads", lambda: 2)
    monkeypatch.setattr(density_kernels.os, "getloadavg", lambda: (1.0, 0.0, 0.0))
    assert not density_kernels.cores_busy()
    monkeypatch.setattr(density_kernels.os, "getloadavg", lambda: (3.0, 0.0, 0.0))
    assert density_kernels.cores_busy()


def test_summed_loglik_gradient_is_the_posteriors_without_a_copy():
    """An incoming gradient of ones returns the saved posteriors themselves (exact); other
    weights scale each sequence's."""
    from hmm2torch.inference import _scaled_posteriors

    gamma = torch.rand(3, 4, 2)
    assert _scaled_posteriors(gamma, torch.ones(3)) is gamma
    g = torch.tensor([0.5, -2.0, 0.0])
    torch.testing.assert_close(_scaled_posteriors(gamma, g), gamma * g[:, None, None], rtol=0, atol=0)
