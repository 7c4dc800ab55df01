"""GaussianMixture's densities and the E-step's responsibilities come from the fused kernel
(density_kernels.mixture_log_densities) whenever it applies, and equal the torch path: the
log-densities, forward / posteriors / Viterbi of a whole model and the E-step's statistics,
float64 to 1e-10, every covariance type, ragged lengths with garbage in the padding."""

import zlib

import numpy as np
import pytest
import torch

from hmm2torch import density_kernels, inference, numba_jit
from hmm2torch.emissions.gaussian import GaussianMixture
from hmm2torch.training import e_step
from oracles import random_model

pytestmark = pytest.mark.skipif(not numba_jit.HAVE_NUMBA, reason="the fused kernel needs numba")

CASES = [(ct, M) for ct in ("full", "diag", "spherical") for M in (1, 3)]


def rng_for(*key) -> np.random.Generator:
    return np.random.default_rng(zlib.crc32(repr(key).encode()))


@pytest.fixture
def fused_calls(monkeypatch):
    """Counts the calls of the fused entry (the wrapped function still runs)."""
    calls = []
    real = density_kernels.mixture_log_densities

    def spy(*args, **kw):
        calls.append(kw.get("responsibilities", False))
        return real(*args, **kw)

    monkeypatch.setattr(density_kernels, "mixture_log_densities", spy)
    return calls


def torch_only(monkeypatch) -> None:
    """Every density on the torch path (no CPU kernel of any kind)."""
    monkeypatch.setattr(GaussianMixture, "_use_kernel", lambda self, x: False)


def ragged(rng, B: int, T: int, D: int) -> tuple[torch.Tensor, torch.Tensor]:
    lengths = torch.tensor(rng.integers(3, T + 1, B))
    lengths[0] = T
    x = torch.tensor(rng.normal(0, 2, (B, T, D)))
    pad = torch.arange(T)[None, :] >= lengths[:, None]
    x[pad] = 1e6  # never read: the E-step zeroes the padding, the recursion skips it
    return x, lengths


@pytest.mark.parametrize("ctype,M", CASES)
def test_log_prob_and_score_take_the_fused_kernel(ctype, M, fused_calls, monkeypatch):
    rng = rng_for("score", ctype, M)
    model = random_model(rng, 3, 5, M, ctype)
    em = model.emission
    x = torch.tensor(rng.normal(0, 2, (2, 70, 5)))
    with torch.no_grad():
        lp = em.log_prob(x)
        scores = em.score(x)
    assert fused_calls == [False, M > 1]
    torch_only(monkeypatch)
    with torch.no_grad():
        ref = em.score(x)
        comp = em.component_log_prob(x)
    np.testing.assert_allclose(lp.numpy(), ref.log_prob.numpy(), rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(scores.log_prob.numpy(), ref.log_prob.numpy(), rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(ref.log_prob.numpy(), torch.logsumexp(comp, -1).numpy(), rtol=1e-12, atol=1e-12)
    if M == 1:
        assert scores.within_state is None and ref.within_state is None
    else:
        assert scores.within_state.dtype == torch.float64
        np.testing.assert_allclose(scores.within_state.numpy(), ref.within_state.numpy(), atol=1e-10)
        np.testing.assert_allclose(scores.within_state.sum(-1).numpy(), 1.0, atol=1e-12)


@pytest.mark.parametrize("ctype,M", CASES)
def test_inference_equals_torch_densities(ctype, M, fused_calls, monkeypatch):
    """forward, posteriors and Viterbi of a model on the fused densities equal those on the
    torch densities (ragged lengths, garbage in the padding)."""
    rng = rng_for("inference", ctype, M)
    model = random_model(rng, 3, 4, M, ctype)
    x, lengths = ragged(rng, 5, 23, 4)
    x = torch.where((torch.arange(23)[None, :] < lengths[:, None])[..., None], x, torch.zeros_like(x))

    def run():
        with torch.no_grad():
            log_obs = model.emission.log_prob(x)
            params = model.log_params()
            post = inference.posteriors(params, log_obs, lengths)
            best = inference.viterbi(params, log_obs, lengths)
        return inference.log_likelihood(params, log_obs, lengths), post, best

    ll, post, best = run()
    assert fused_calls
    torch_only(monkeypatch)
    ll_ref, post_ref, best_ref = run()
    np.testing.assert_allclose(ll.numpy(), ll_ref.numpy(), rtol=1e-10)
    got, ref = post.state_posteriors.numpy(), post_ref.state_posteriors.numpy()
    np.testing.assert_allclose(got, ref, atol=1e-10)
    np.testing.assert_allclose(best.log_prob.numpy(), best_ref.log_prob.numpy(), rtol=1e-10)
    assert torch.equal(best.states, best_ref.states)


@pytest.mark.parametrize("algorithm", ("baum_welch", "viterbi"))
@pytest.mark.parametrize("ctype,M", CASES)
def test_e_step_equals_torch_path(ctype, M, algorithm, fused_calls, monkeypatch):
    """The E-step's statistics (occupancies, first and second moments, transitions) with the
    fused densities and responsibilities equal those of the torch path."""
    rng = rng_for("e_step", ctype, M, algorithm)
    model = random_model(rng, 3, 4, M, ctype)
    x, lengths = ragged(rng, 6, 19, 4)
    stats = e_step(model, x, lengths, algorithm=algorithm, batch_size=4)
    assert fused_calls and all(r == (M > 1) for r in fused_calls)
    torch_only(monkeypatch)
    ref = e_step(model, x, lengths, algorithm=algorithm, batch_size=4)
    for key in ("occupancy", "sum_x", "sum_xx"):
        a, b = stats.emission[key].numpy(), ref.emission[key].numpy()
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-10 * max(1.0, np.abs(b).max()), err_msg=key)
    for name in ("start", "trans1", "trans2", "end1", "end2", "log_lik", "n_frames", "n_seqs"):
        np.testing.assert_allclose(getattr(stats, name).numpy(), getattr(ref, name).numpy(), rtol=1e-10, atol=1e-10)


def test_float32_frames_and_the_fallbacks(fused_calls):
    """float32 models take the kernel too (to float32's tolerance); a recorded gradient, a
    half-precision input or non-finite parameters take the torch path (no fused call)."""
    rng = rng_for("fallbacks")
    em = random_model(rng, 3, 6, 2, "full", dtype=torch.float32).emission
    x = torch.tensor(rng.normal(0, 2, (40, 6)), dtype=torch.float32)
    with torch.no_grad():
        lp = em.log_prob(x)
    assert fused_calls == [False] and lp.dtype == torch.float32
    with torch.enable_grad():
        ref = em.log_prob(x.clone().requires_grad_())  # autograd: torch path
        ref.sum().backward()
    assert fused_calls == [False]
    np.testing.assert_allclose(lp.numpy(), ref.detach().numpy(), rtol=1e-5, atol=1e-4)
    with torch.no_grad():
        em.log_prob(x.half().float().to(torch.bfloat16).float())  # float32 again: fused
        assert len(fused_calls) == 2
        em.means[0, 0, 0] = float("nan")
        out = em.log_prob(x)
    assert len(fused_calls) == 2 and torch.isnan(out[:, 0]).all()


@pytest.mark.parametrize("dtype", (torch.float64, torch.float32), ids=("f64", "f32"))
@pytest.mark.parametrize("ctype,M", CASES)
def test_many_mixtures_in_one_call_equal_one_by_one(ctype, M, dtype):
    """mixture_log_densities_many (G mixtures of different N, each on its own frames, one of
    them without frames) gives bit for bit what mixture_log_densities gives per mixture."""
    rng = rng_for("many", ctype, M, str(dtype))
    ems = [random_model(rng, n, 5, M, ctype, dtype=dtype).emission for n in (2, 4, 3)]
    xs = [torch.tensor(rng.normal(0, 2, shape), dtype=dtype) for shape in ((3, 37, 5), (700, 5), (0, 5))]
    key = "cholesky_log_diag" if ctype == "full" else "log_variances"
    covs = [em._covariance_parameter() for em in ems]
    with torch.no_grad():
        together = density_kernels.mixture_log_densities_many(
            xs, [em.weight_logits for em in ems], [em.means for em in ems], responsibilities=True, **{key: covs}
        )
        for em, x, cov, (lp, resp) in zip(ems, xs, covs, together):
            ref_lp, ref_resp = density_kernels.mixture_log_densities(
                x, em.weight_logits, em.means, responsibilities=True, **{key: cov}
            )
            assert lp.shape == ref_lp.shape and resp.shape == ref_resp.shape
            assert torch.equal(lp, ref_lp) and torch.equal(resp, ref_resp)
