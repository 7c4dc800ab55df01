"""The E-step recursion of several models in one lane kernel call
(``kernels_many.expected_counts_many``, what ``fit_many`` runs for the models of one pair
structure) gives exactly each model's own ``inference.expected_counts``, and ``fit_many`` over
models of several structures (grouped by structure) equals fitting each model on its own:
statistics and parameters after two iterations, float64, ragged lengths."""

import copy

import numpy as np
import pytest
import torch

from hmm2torch import inference, kernels_many
from hmm2torch.training import e_step, fit, fit_many

from conftest import random_model, sample
from test_fit_many_batched import assert_same_history

pytestmark = pytest.mark.skipif(not kernels_many.kernels.HAVE_NUMBA, reason="numba kernels")


def _batches(models, sizes, lengths, dtype=torch.float64):
    out = []
    for c, (m, n, (lo, hi)) in enumerate(zip(models, sizes, lengths)):
        x, ln = sample(m, n=n, min_len=lo, max_len=hi, seed=7 + c)
        with torch.no_grad():
            out.append((m.emission.score(x).log_prob.to(dtype), ln))
    return out


@pytest.mark.parametrize("dtype", (torch.float64, torch.float32))
def test_expected_counts_many_equals_each_model_alone(dtype):
    """Three models of one structure, batches of different sizes (one chunk, several chunks,
    partly filled ones), lengths and padded widths, one-frame sequences and an impossible one
    (-inf densities); the impossible one gets log-likelihood -inf and no statistics."""
    torch.manual_seed(0)
    models = [random_model(3, 2, 2, "full", "ergodic", seed=s) for s in range(3)]
    batches = _batches(models, (12, 45, 70), ((5, 20), (1, 30), (2, 9)), dtype)
    lo, ln = batches[1]
    lo = lo.clone()
    lo[3, 0] = float("-inf")  # no state can emit sequence 3's first frame
    batches[1] = (lo, ln)
    with torch.no_grad():
        many = kernels_many.expected_counts_many(
            [m.log_params() for m in models], [b[0] for b in batches], [b[1] for b in batches]
        )
        for c, (m, (lo, ln), got) in enumerate(zip(models, batches, many)):
            ref = inference.expected_counts(m.log_params(), lo, ln)
            for name, a, b in zip(ref._fields[:-1], got[:-1], ref[:-1]):
                assert a.dtype == b.dtype and a.shape == b.shape, (c, name)
                torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12, equal_nan=True, msg=f"model {c} {name}")
    assert many[1].log_lik[3] == float("-inf") and bool(torch.isfinite(many[1].log_lik[4:]).all())
    assert bool((batches[1][1] == 1).any())  # one-frame sequences were in the batch


def test_expected_counts_many_refuses_what_it_cannot_serve():
    torch.manual_seed(1)
    ergodic = random_model(3, 2, 1, "diag", "ergodic", seed=1)
    left_right = random_model(3, 2, 1, "diag", "left_right", seed=2)
    (lo, ln), (lo2, ln2) = _batches([ergodic, left_right], (10, 10), ((4, 8), (4, 8)))
    with torch.no_grad():
        with pytest.raises(ValueError, match="params\\[1\\]: expected the pair structure"):
            kernels_many.expected_counts_many([ergodic.log_params(), left_right.log_params()], [lo, lo2], [ln, ln2])
        with pytest.raises(ValueError, match="log_obs\\[1\\]: expected a CPU batch"):
            kernels_many.expected_counts_many([ergodic.log_params()] * 2, [lo, lo[:3]], [ln, ln[:3]])
        with pytest.raises(ValueError, match="params: expected one or more"):
            kernels_many.expected_counts_many([], [], [])


def _structures():
    """Two ergodic 3-state models, two left-right 4-state ones (with explicit exits) and one
    ergodic 3-state model with the other covariance type: three structure groups."""
    specs = [
        (3, "full", "ergodic", "free"),
        (4, "full", "left_right", "exit"),
        (3, "full", "ergodic", "free"),
        (4, "diag", "left_right", "exit"),
        (3, "diag", "ergodic", "free"),
    ]
    return [random_model(N, 3, 2, ct, topo, end=end, seed=20 + c) for c, (N, ct, topo, end) in enumerate(specs)]


@pytest.mark.parametrize("normalization, algorithm", (("second_order", "baum_welch"), ("first_order", "viterbi")))
def test_fit_many_of_several_structures_equals_each_fit(normalization, algorithm):
    """Also the transitions' M-step batched over the models of one structure and end mode
    (with the Viterbi default pseudo-counts and the first-order normalisation)."""
    torch.manual_seed(3)
    together = _structures()
    alone = copy.deepcopy(together)
    data = [sample(m, n=40 + 3 * c, min_len=4, max_len=25, seed=50 + c) for c, m in enumerate(together)]
    options = dict(init="none", n_iter=2, tol=0.0, batch_size=36, min_component_occupancy=1.0)
    options.update(normalization=normalization, algorithm=algorithm)
    results = fit_many(together, [x for x, _ in data], [ln for _, ln in data], **options)
    for c, (model, (x, ln)) in enumerate(zip(alone, data)):
        ref = fit(model, x, ln, **options)
        np.testing.assert_allclose(results[c].log_likelihoods, ref.log_likelihoods, rtol=1e-10)
        for key, value in model.state_dict().items():
            torch.testing.assert_close(together[c].state_dict()[key], value, rtol=1e-10, atol=1e-10, msg=key)
        assert_same_history(results[c].history, ref.history)
        got, want = e_step(together[c], x, ln, algorithm), e_step(model, x, ln, algorithm)
        for name in ("start", "trans1", "trans2", "end1", "end2", "log_lik", "n_frames", "n_seqs"):
            torch.testing.assert_close(getattr(got, name), getattr(want, name), rtol=1e-10, atol=1e-10, msg=name)
        for name, value in want.emission.items():
            torch.testing.assert_close(got.emission[name], value, rtol=1e-10, atol=1e-10, msg=name)


def test_fit_many_runs_each_structure_in_one_recursion_call(monkeypatch):
    calls = []
    real = kernels_many.expected_counts_many

    def spy(params, *args, **kw):
        calls.append(len(params))
        return real(params, *args, **kw)

    monkeypatch.setattr(kernels_many, "expected_counts_many", spy)
    torch.manual_seed(4)
    models = _structures()
    data = [sample(m, n=20, min_len=4, max_len=12, seed=70 + c) for c, m in enumerate(models)]
    fit_many(models, [x for x, _ in data], [ln for _, ln in data], init="none", n_iter=2, tol=0.0)
    # per E-step (the first + 2 iterations): the ergodic 3-state group (3 models) and the
    # left-right 4-state group (2 models)
    assert sorted(calls) == sorted([3, 2] * 3)


def test_accumulate_many_equals_each_mixture_alone():
    """The moments of several mixtures in one kernel call (the shapes grouped: full and
    diagonal, one and two components; a lone shape and scores without responsibilities take
    the mixture's own ``accumulate``) equal each mixture's own statistics."""
    from hmm2torch.emissions.gaussian import accumulate_many

    torch.manual_seed(5)
    specs = [(3, 2, "full"), (3, 2, "full"), (3, 1, "diag"), (3, 1, "diag"), (3, 2, "full"), (2, 2, "spherical")]
    models = [random_model(N, 3, M, ct, seed=30 + c) for c, (N, M, ct) in enumerate(specs)]
    gen = torch.Generator().manual_seed(6)
    frames = [torch.randn(4100 + 500 * c, 3, generator=gen, dtype=torch.float64) for c in range(len(models))]
    weights = [torch.rand(x.shape[0], m.n_states, generator=gen, dtype=torch.float64) for x, m in zip(frames, models)]
    with torch.no_grad():
        scores = [m.emission.score(x) for m, x in zip(models, frames)]
    scores[4] = None  # the mixture scores its frames itself
    together = [m.emission.init_stats() for m in models]
    accumulate_many([m.emission for m in models], together, frames, weights, scores)
    for c, (m, x, w, sc) in enumerate(zip(models, frames, weights, scores)):
        alone = m.emission.init_stats()
        m.emission.accumulate(alone, x, w, sc)
        for key, value in alone.items():
            torch.testing.assert_close(together[c][key], value, rtol=1e-12, atol=1e-12, msg=f"mixture {c} {key}")
            assert bool(value.abs().sum() > 0)
    with pytest.raises(ValueError, match="mixtures: expected as many"):
        accumulate_many([models[0].emission], together, frames, weights, scores)
