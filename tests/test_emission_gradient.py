"""GaussianMixture.log_prob's fused gradient (``hmm2torch.emissions.gaussian_grad``: weighted frame statistics and
closed-form derivatives) against plain autograd of the per-frame densities."""

import numpy as np
import pytest
import torch

from hmm2torch.emissions import gaussian_grad as emission_grad
from oracles import random_mixture


def _grads(em, x, G, fused):
    em.zero_grad(set_to_none=True)
    if fused:
        assert emission_grad.applies(em, x)
        lo = em.log_prob(x)
        assert type(lo.grad_fn).__name__ != "LogsumexpBackward0"
    else:  # plain autograd: the per-component densities, then the mixture's logsumexp
        comp = em.component_log_prob(x)
        lo = torch.logsumexp(comp, -1) if em.n_components > 1 else comp.squeeze(-1)
    (lo * G).sum().backward()
    return lo.detach(), {n: p.grad.clone() for n, p in em.named_parameters()}


@pytest.mark.parametrize("cov", ["full", "diag", "spherical"])
@pytest.mark.parametrize("M", [1, 3])
def test_fused_density_gradient_equals_autograd(cov, M):
    """float64, relative 1e-9, with an incoming gradient of both signs and zero rows (padding);
    more frames than one statistics block (256) and than a block part."""
    rng = np.random.default_rng(23 + M)
    em = random_mixture(rng, 4, M, 3, cov)
    x = torch.tensor(rng.normal(0, 1.5, (6, 700, 3)))
    G = torch.tensor(rng.normal(0, 1, (6, 700, 4)))
    G[:, 650:] = 0.0
    lo_f, g_f = _grads(em, x, G, True)
    lo_a, g_a = _grads(em, x, G, False)
    torch.testing.assert_close(lo_f, lo_a, rtol=1e-12, atol=1e-10)
    assert set(g_f) == set(g_a)
    for k in g_a:
        scale = float(g_a[k].abs().max())
        torch.testing.assert_close(g_f[k], g_a[k], rtol=1e-9, atol=1e-10 * scale, msg=k)


def test_float32_gradient_is_close_and_x_gradient_takes_plain_autograd():
    rng = np.random.default_rng(29)
    em = random_mixture(rng, 3, 2, 4, "full", dtype=torch.float32)
    x = torch.tensor(rng.normal(0, 1.5, (4, 300, 4)), dtype=torch.float32)
    G = torch.ones(4, 300, 3)
    _, g_f = _grads(em, x, G, True)
    _, g_a = _grads(em, x, G, False)
    for k in g_a:
        torch.testing.assert_close(g_f[k], g_a[k], rtol=2e-4, atol=2e-4 * float(g_a[k].abs().max()), msg=k)
    xg = x.clone().requires_grad_(True)
    assert not emission_grad.applies(em, xg)
    em.log_prob(xg).sum().backward()
    assert xg.grad is not None and torch.isfinite(xg.grad).all()


def test_double_backward_raises_naming_it():
    rng = np.random.default_rng(31)
    em = random_mixture(rng, 2, 1, 2, "diag")
    x = torch.tensor(rng.normal(0, 1.5, (2, 5, 2)))
    with pytest.raises(RuntimeError, match="double backward"):
        torch.autograd.grad(em.log_prob(x).sum(), em.means, create_graph=True)
