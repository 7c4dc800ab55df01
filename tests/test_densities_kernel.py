"""CPU density kernels (fused full-covariance kernel, BLAS + norm kernel above its dimension
limit, diagonal / spherical kernel) equal the torch path, in float64 and float32."""

import zlib

import numpy as np
import pytest
import torch

from hmm2torch.emissions import gaussian_densities
from oracles import random_mixture


@pytest.mark.parametrize("dtype", (torch.float64, torch.float32), ids=("f64", "f32"))
@pytest.mark.parametrize(
    "ctype,D",
    [("full", 1), ("full", 3), ("full", 8), ("full", 16), ("full", 17), ("full", 40), ("diag", 8), ("spherical", 5)],
)
def test_kernel_equals_torch(ctype, D, dtype):
    rng = np.random.default_rng(zlib.crc32(repr((ctype, D, str(dtype))).encode()))
    em = random_mixture(rng, 4, 3, D, ctype, dtype)
    # frames off the block size, some far from every mean
    x = torch.tensor(rng.normal(0, 3, (3, 301, D)), dtype=dtype)
    x[0, :5] *= 50
    with torch.no_grad():
        assert em._use_kernel(x)
        fast = em.component_log_prob(x)
    ref = em.component_log_prob(x.requires_grad_()).detach()  # grad: the torch path
    assert fast.dtype == dtype
    scale = ref.abs().clamp(min=1.0)
    tol = 1e-10 if dtype == torch.float64 else 1e-4
    np.testing.assert_array_less((fast - ref).abs() / scale, tol)


def test_kernel_dimension_limit_both_paths():
    """Both full-covariance kernel paths are exercised: the fused one up to _LANES_MAX_D,
    BLAS + norm kernel above."""
    assert 16 <= gaussian_densities._LANES_MAX_D < 40
