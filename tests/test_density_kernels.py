"""The fused mixture densities (hmm2torch.density_kernels) against torch's: the log-densities of
GaussianMixture.log_prob's torch path and the responsibilities the E-step forms from the same
component log-densities (softmax over components in float64)."""

import math
import zlib

import numpy as np
import pytest
import torch

from hmm2torch import GaussianMixture, density_kernels, numba_jit
from hmm2torch.density_kernels import fused_available, mixture_log_densities
from oracles import random_mixture


def torch_components(em: GaussianMixture, x: torch.Tensor) -> torch.Tensor:
    """Component log-densities (log weight included) (..., N, M) on torch's autograd path."""
    with torch.enable_grad():
        return em.component_log_prob(x.detach().clone().requires_grad_(True)).detach()


def torch_reference(em: GaussianMixture, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(log b_n(x) (..., N) as log_prob, responsibilities (..., N, M) as the E-step)."""
    comp = torch_components(em, x)
    return torch.logsumexp(comp, -1), torch.softmax(comp.double(), -1)


def covariance_kwargs(em: GaussianMixture, raw: bool) -> dict:
    """The mixture's covariances in one of the two forms the entry takes."""
    if em.covariance_type == "full":
        return {"cholesky_log_diag": em.scale_tril_raw} if raw else {"scale_tril": em.scale_tril().detach()}
    return {"log_variances": em.log_var} if raw else {"variances": em.covariances.detach()}


def fused(em: GaussianMixture, x: torch.Tensor, raw: bool = False, **kw):
    log_weights = em.weight_logits if raw else em.log_weights.detach()
    return mixture_log_densities(x, log_weights, em.means, responsibilities=True, **covariance_kwargs(em, raw), **kw)


def assert_close(lp, resp, ref_lp, ref_resp, tol_lp, tol_resp):
    scale = ref_lp.double().abs().clamp(min=1.0)
    err_lp = float(((lp.double() - ref_lp.double()).abs() / scale).max()) if lp.numel() else 0.0
    err_resp = float((resp - ref_resp).abs().max()) if resp.numel() else 0.0
    assert err_lp < tol_lp, f"log-densities differ by {err_lp:.2e}"
    assert err_resp < tol_resp, f"responsibilities differ by {err_resp:.2e}"


def rng_for(*key) -> np.random.Generator:
    return np.random.default_rng(zlib.crc32(repr(key).encode()))


@pytest.mark.parametrize("M", (1, 3))
@pytest.mark.parametrize("D", (1, 2, 3, 8, 16, 33, 64))
@pytest.mark.parametrize("ctype", ("full", "diag", "spherical"))
def test_float64_equals_torch(ctype, D, M):
    rng = rng_for(ctype, D, M)
    em = random_mixture(rng, 3, M, D, ctype, torch.float64)
    # frames off the block size, a few far from every mean
    x = torch.tensor(rng.normal(0, 2, (2, 75, D)))
    x[0, :3] *= 40
    ref_lp, ref_resp = torch_reference(em, x)
    with torch.no_grad():
        lp, resp = fused(em, x, raw=D % 2 == 1)
    assert lp.dtype == torch.float64 and lp.shape == (2, 75, 3) and resp.shape == (2, 75, 3, M)
    assert_close(lp, resp, ref_lp, ref_resp, 1e-10, 1e-10)
    np.testing.assert_allclose(resp.sum(-1).numpy(), 1.0, atol=1e-12)


@pytest.mark.parametrize(
    "ctype,D,M", [("full", 3, 3), ("full", 16, 2), ("full", 33, 1), ("diag", 8, 3), ("spherical", 5, 2)]
)
def test_float32_frames(ctype, D, M):
    """float32 parameters and frames: the fused result is as close to the float64 densities
    of the same (rounded) parameters as float32 arithmetic allows."""
    rng = rng_for("f32", ctype, D, M)
    em = random_mixture(rng, 4, M, D, ctype, torch.float32)
    x = torch.tensor(rng.normal(0, 2, (3, 101, D)), dtype=torch.float32)
    x[1, :4] *= 30
    ref_lp, ref_resp = torch_reference(em.double(), x.double())
    em32 = em.float()
    with torch.no_grad():
        lp, resp = fused(em32, x, raw=M == 2)
    assert lp.dtype == torch.float32 and resp.dtype == torch.float64
    assert_close(lp, resp, ref_lp, ref_resp, 2e-5, 2e-4)


@pytest.mark.parametrize("ctype", ("full", "diag"))
def test_ragged_lengths_skip_padding(ctype):
    """Frames past each sequence's length are never read (NaN there changes nothing) and get
    0 in both outputs; the others equal torch's densities."""
    rng = rng_for("ragged", ctype)
    D, M = 5, 2
    em = random_mixture(rng, 4, M, D, ctype, torch.float64)
    lengths = torch.tensor([70, 1, 0, 133])
    x = torch.tensor(rng.normal(0, 2, (4, 133, D)))
    valid = torch.arange(133)[None, :] < lengths[:, None]
    ref_lp, ref_resp = torch_reference(em, x)
    x[~valid] = float("nan")
    with torch.no_grad():
        lp, resp = fused(em, x, lengths=lengths)
    assert_close(lp[valid], resp[valid], ref_lp[valid], ref_resp[valid], 1e-10, 1e-10)
    assert bool((lp[~valid] == 0).all()) and bool((resp[~valid] == 0).all())


def test_zero_padded_batch_without_lengths():
    """The model's padded batches (zeros past the lengths) evaluate everywhere, like torch."""
    rng = rng_for("zeros")
    em = random_mixture(rng, 3, 2, 4, "full", torch.float64)
    x = torch.tensor(rng.normal(0, 2, (3, 40, 4)))
    x[0, 10:] = 0.0
    x[2, 1:] = 0.0
    ref_lp, ref_resp = torch_reference(em, x)
    with torch.no_grad():
        lp, resp = fused(em, x)
    assert_close(lp, resp, ref_lp, ref_resp, 1e-10, 1e-10)


@pytest.mark.parametrize("ctype", ("full", "diag", "spherical"))
def test_degenerate_weights_and_far_frames(ctype):
    """A component of weight 0 (GaussianMixture stores log 0 as -1e30) and one given as -inf
    get responsibility 0 (the others' weights renormalised); a state whose every weight is
    -inf has log-density -inf and responsibilities 0 (torch's softmax gives NaN there);
    frames so far out that the components differ by more than the exponential's range stay
    exact."""
    rng = rng_for("degenerate", ctype)
    N, M, D = 3, 3, 4
    em = random_mixture(rng, N, M, D, ctype, torch.float64)
    w = em.weights.detach().clone()
    w[0, 1] = 0.0
    w = w / w.sum(-1, keepdim=True)
    em.set_params(weights=w)
    x = torch.tensor(rng.normal(0, 2, (90, D)))
    x[:10] *= 1e3
    ref_lp, ref_resp = torch_reference(em, x)
    with torch.no_grad():
        lp, resp = fused(em, x)
    assert_close(lp, resp, ref_lp, ref_resp, 1e-10, 1e-10)
    assert bool((resp[:, 0, 1] == 0).all())
    log_w = em.log_weights.detach().clone()
    log_w[1, 2] = -math.inf
    log_w[2] = -math.inf
    with torch.no_grad():
        lp, resp = mixture_log_densities(x, log_w, em.means, responsibilities=True, **covariance_kwargs(em, raw=False))
    # the entry normalises the weights: state 1's two others now share all of it
    ref = torch_components(em, x)[:, :2] - em.log_weights.detach()[:2] + torch.log_softmax(log_w[:2], -1)
    assert bool(torch.isneginf(lp[:, 2]).all()) and bool((resp[:, 2] == 0).all())
    assert bool((resp[:, 1, 2] == 0).all())
    assert_close(lp[:, :2], resp[:, :2], torch.logsumexp(ref, -1), torch.softmax(ref, -1), 1e-10, 1e-10)


def test_identical_components_split_evenly():
    """Two copies of one Gaussian share each frame in proportion to their weights."""
    D = 6
    rng = rng_for("tie")
    A = rng.normal(0, 0.4, (D, D))
    cov = np.broadcast_to(A @ A.T + 0.5 * np.eye(D), (2, 2, D, D)).copy()
    mu = np.broadcast_to(rng.normal(0, 1, D), (2, 2, D)).copy()
    em = GaussianMixture.from_params(np.array([[0.25, 0.75], [0.5, 0.5]]), mu, cov, dtype=torch.float64)
    x = torch.tensor(rng.normal(0, 3, (70, D)))
    with torch.no_grad():
        lp, resp = fused(em, x)
    np.testing.assert_allclose(resp[:, 0].numpy(), np.broadcast_to([0.25, 0.75], (70, 2)), atol=1e-14)
    np.testing.assert_allclose(lp[:, 0].numpy(), lp[:, 1].numpy(), rtol=1e-14)


@pytest.mark.parametrize("ctype", ("full", "diag"))
def test_parallel_kernel_equals_serial_twin(ctype, monkeypatch):
    """Several groups of blocks, the parallel kernel forced (no serial threshold)."""
    rng = rng_for("parallel", ctype)
    em = random_mixture(rng, 3, 2, 7, ctype, torch.float64)
    x = torch.tensor(rng.normal(0, 2, (2 * density_kernels.BLOCK * density_kernels.GROUP + 37, 7)))
    with torch.no_grad():
        serial = fused(em, x)
        monkeypatch.setattr(numba_jit, "SERIAL_WORK", 0)
        monkeypatch.setattr(density_kernels, "cores_busy", lambda: False)
        parallel = fused(em, x)
    ref_lp, ref_resp = torch_reference(em, x)
    assert_close(parallel[0], parallel[1], ref_lp, ref_resp, 1e-10, 1e-10)
    assert torch.equal(serial[0], parallel[0]) and torch.equal(serial[1], parallel[1])


def test_without_responsibilities_and_empty():
    rng = rng_for("plain")
    em = random_mixture(rng, 2, 3, 4, "full", torch.float64)
    x = torch.tensor(rng.normal(0, 2, (33, 4)))
    with torch.no_grad():
        lp, resp = mixture_log_densities(x, em.log_weights, em.means, scale_tril=em.scale_tril())
        empty, _ = mixture_log_densities(x[:0], em.log_weights, em.means, scale_tril=em.scale_tril())
    assert resp is None and empty.shape == (0, 2)
    np.testing.assert_allclose(lp.numpy(), torch_reference(em, x)[0].numpy(), rtol=1e-12)


def test_exp_and_log_helpers_against_numpy():
    """The vectorisable exponential (d <= 0) and log (s >= 1 or 0) to a few ulp."""
    d = np.concatenate([-np.geomspace(1e-12, 707.9, 4000), [0.0, -1e-300, -707.99]])
    got = np.array([density_kernels._exp_nonpos(v) for v in d])
    np.testing.assert_allclose(got, np.exp(d), rtol=4e-16 * 4)
    assert density_kernels._exp_nonpos(-709.0) == 0.0 and density_kernels._exp_nonpos(-math.inf) == 0.0
    s = np.concatenate([1.0 + np.geomspace(1e-15, 1e4, 4000), [1.0, 2.0, math.sqrt(2.0), 1e300]])
    got = np.array([density_kernels._log_sum(v) for v in s])
    np.testing.assert_allclose(got, np.log(s), rtol=1e-15, atol=3e-16)
    assert density_kernels._log_sum(0.0) == -math.inf


def test_availability_follows_gradient():
    """Served without gradient only: the parameters require it, so under grad mode torch's
    autograd densities are needed."""
    em = random_mixture(rng_for("avail"), 2, 1, 3, "diag", torch.float64)
    x = torch.zeros(4, 3, dtype=torch.float64)
    with torch.no_grad():
        assert fused_available(x, em.means) == numba_jit.HAVE_NUMBA
    with torch.enable_grad():
        assert not fused_available(x, em.means)
        assert fused_available(x, em.means.detach()) == numba_jit.HAVE_NUMBA


def test_bad_arguments():
    rng = rng_for("bad")
    em = random_mixture(rng, 2, 2, 3, "full", torch.float64)
    x = torch.zeros(5, 3, dtype=torch.float64)
    lw, mu, L = em.log_weights.detach(), em.means.detach(), em.scale_tril().detach()
    with pytest.raises(ValueError, match="give exactly one"):
        mixture_log_densities(x, lw, mu)
    with pytest.raises(ValueError, match="give exactly one"):
        mixture_log_densities(x, lw, mu, scale_tril=L, variances=torch.ones(2, 2))
    with pytest.raises(ValueError, match="means"):
        mixture_log_densities(x, lw, mu[:, :, :2], scale_tril=L)
    with pytest.raises(ValueError, match="scale_tril"):
        mixture_log_densities(x, lw, mu, scale_tril=L[..., :2])
    with pytest.raises(ValueError, match="scale_tril"):
        mixture_log_densities(x, lw, mu, scale_tril=-L)
    with pytest.raises(ValueError, match="variances"):
        mixture_log_densities(x, lw, mu, variances=-torch.ones(2, 2, 3))
    with pytest.raises(ValueError, match="frames"):
        mixture_log_densities(x.half(), lw, mu, scale_tril=L)
    with pytest.raises(ValueError, match="lengths"):
        mixture_log_densities(x, lw, mu, scale_tril=L, lengths=torch.tensor([5]))
