import os
import sys

import pytest
import torch

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)


def random_model(N=3, D=2, M=1, covariance_type="diag", topology="ergodic", end="free", seed=0, spread=2.0):
    """An HMM2 with random (Dirichlet) transitions on its topology and random mixtures."""
    from hmm2torch import GaussianMixture
    from hmm2torch.training.build import build_model

    g = torch.Generator().manual_seed(seed)
    means = spread * torch.randn(N, M, D, generator=g, dtype=torch.float64)
    var = 0.3 + torch.rand(N, M, D, generator=g, dtype=torch.float64)
    if covariance_type == "full":
        A = 0.3 * torch.randn(N, M, D, D, generator=g, dtype=torch.float64)
        cov = A @ A.transpose(-1, -2) + torch.diag_embed(var)
    elif covariance_type == "diag":
        cov = var
    else:
        cov = var.mean(-1)
    w = torch.distributions.Dirichlet(torch.full((M,), 3.0, dtype=torch.float64)).sample((N,))
    em = GaussianMixture.from_params(w, means, cov, covariance_type=covariance_type, dtype=torch.float64)
    model = build_model(em, N, topology=topology, end=end)
    tp = {"start_probs": model.start_probs, "trans1": model.trans1, "trans2": model.trans2}
    new = {}
    for k, v in tp.items():
        allowed = (v > 0).double()
        r = torch.rand(v.shape, generator=g, dtype=torch.float64) + 0.2
        c = allowed * r
        new[k] = c / c.sum(-1, keepdim=True).clamp_min(1e-300)
    if end == "exit":
        e1, e2 = model.exit1.double(), torch.nan_to_num(model.exit2.double(), nan=0.0)
        new["trans1"] = new["trans1"] * (1 - e1)[:, None]
        new["trans2"] = new["trans2"] * (1 - e2)[..., None]
    model.set_params(**new)
    return model


def sample(model, n=20, min_len=8, max_len=20, seed=0):
    from hmm2torch.training.data import sample_padded

    return sample_padded(model, n, min_len, max_len, seed=seed)


@pytest.fixture
def rm():
    return random_model


def params_of(model):
    return {k: v.detach().double().clone() for k, v in model.state_dict().items() if v.is_floating_point()}
