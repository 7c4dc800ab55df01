"""The differentiable log-likelihood (``inference.FusedLogLikelihood``) against autograd
through the torch recursion and against brute-force path enumeration."""

import zlib

import numpy as np
import pytest
import torch

from hmm2torch import inference
from hmm2torch.validation import NonFiniteError
from oracles import brute_force, random_model

CASES = [
    (topo, end, sparse)
    for topo in ("ergodic", "left_right", "left_right_skip")
    for end in ("free", "final", "exit")
    for sparse in (False, True)
]


def _model(rng, topo, end, sparse, N=3):
    skip = topo == "left_right_skip"
    return random_model(
        rng, N, n_features=2, topology="left_right" if skip else topo, skip=skip, end=end, sparse=sparse
    )


def _grads(model, log_obs_leaf, lengths, weights, kernel):
    """Summed weighted log-likelihood over the finite sequences and its gradients with
    respect to log_obs and every transition logit. kernel: 'torch-autograd' (the oracle) or a
    kernel of the Function."""
    model.zero_grad(set_to_none=True)
    lo = log_obs_leaf.detach().clone().requires_grad_(True)
    params = model.log_params()
    if kernel == "torch-autograd":
        ll = inference.log_likelihood(params, lo, lengths, backend="torch")
    else:
        ll = inference._differentiable_log_likelihood(params, lo, lengths, kernel=kernel)
        assert type(ll.grad_fn).__name__ == "FusedLogLikelihoodBackward"
    finite = torch.isfinite(ll.detach())
    (ll[finite] * weights[finite]).sum().backward()
    out = {"log_obs": lo.grad}
    for name, p in model.named_parameters():
        if not name.startswith("emission.") and p.grad is not None:
            out[name] = p.grad.clone()
    return ll.detach(), out


def _assert_same(got, ref):
    assert set(got) == set(ref)
    for k in ref:
        assert not torch.isnan(got[k]).any(), k
        scale = float(ref[k].abs().max()) + 1e-300
        torch.testing.assert_close(got[k], ref[k], rtol=1e-8, atol=1e-10 * scale, msg=k)


@pytest.mark.parametrize("topo,end,sparse", CASES)
def test_gradients_equal_autograd_and_brute_force(topo, end, sparse):
    """Exact kernel (B < 8) and lane kernel (B = 12) paths, ragged lengths with one-frame and
    impossible sequences: the gradients equal autograd through the recursion (float64,
    relative 1e-8) and d log p / d log_obs equals the brute-force state posteriors."""
    rng = np.random.default_rng(zlib.crc32(repr(("grad", topo, end, sparse)).encode()))
    model = _model(rng, topo, end, sparse)
    T = 6
    for lengths in (torch.tensor([6, 1, 2, 5]), torch.tensor([6, 1, 2, 5, 3, 6, 4, 1, 2, 6, 5, 3])):
        B = lengths.shape[0]
        x = torch.tensor(rng.normal(0, 1.5, (B, T, 2)))
        with torch.no_grad():
            log_obs = model.emission.log_prob(x)
        weights = torch.tensor(rng.uniform(0.5, 2.0, B))
        ll_ref, ref = _grads(model, log_obs, lengths, weights, "torch-autograd")
        for kernel in ("numba", "torch"):
            ll, got = _grads(model, log_obs, lengths, weights, kernel)
            finite = torch.isfinite(ll_ref)
            assert torch.equal(finite, torch.isfinite(ll))
            torch.testing.assert_close(ll[finite], ll_ref[finite], rtol=1e-12, atol=1e-10)
            _assert_same(got, ref)
        for b in range(min(B, 4)):
            L = int(lengths[b])
            bf = brute_force(model, x[b, :L])
            if np.isfinite(bf["log_lik"]):
                np.testing.assert_allclose(got["log_obs"][b, :L] / weights[b], bf["gamma"], atol=1e-9)
            else:
                assert float(got["log_obs"][b].abs().sum()) == 0
            assert float(got["log_obs"][b, L:].abs().sum()) == 0


@pytest.mark.parametrize("kernel", ["numba", "torch"])
@pytest.mark.parametrize("topo", ["ergodic", "left_right"])
def test_gradcheck_on_tiny_models(kernel, topo):
    """Finite differences of the Function in every input, on raw (unnormalised) log weights of
    a dense and a sparse structure, ragged lengths with a one-frame sequence."""
    rng = np.random.default_rng(3)
    model = _model(rng, topo, "exit", sparse=topo != "ergodic", N=2 if topo == "ergodic" else 3)
    s = model.structure
    N, K = s.n_states, s.n_triples

    def leaf(*shape):
        return torch.tensor(rng.normal(0, 0.5, shape), requires_grad=True)

    inputs = (leaf(3, 4, N), leaf(N), leaf(N, N), leaf(K), leaf(N), leaf(N, N))
    lengths = torch.tensor([4, 1, 3])

    def f(*args):
        return inference.FusedLogLikelihood.apply(*args, lengths, s, kernel)

    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-7, rtol=1e-6)


def test_structural_zeros_and_padding_get_exactly_zero_gradient():
    rng = np.random.default_rng(5)
    model = _model(rng, "left_right", "final", sparse=True, N=4)
    x = torch.tensor(rng.normal(0, 1.5, (10, 8, 2)))
    lengths = torch.tensor([8, 5, 4, 8, 6, 7, 8, 4, 5, 8])
    lo = model.emission.log_prob(x)
    lo.retain_grad()
    ll = inference.log_likelihood(model.log_params(), lo, lengths)
    assert torch.isfinite(ll).all()
    ll.sum().backward()
    pad = torch.arange(8)[None, :] >= lengths[:, None]
    assert float(lo.grad[pad].abs().sum()) == 0
    for p in model.parameters():
        assert p.grad is not None and not torch.isnan(p.grad).any()
    assert float(model.trans2_logits.grad[~model.trans2_mask].abs().sum()) == 0
    assert float(model.trans1_logits.grad[~model.trans1_mask].abs().sum()) == 0
    assert float(model.start_logits.grad[~model.start_mask].abs().sum()) == 0


@pytest.mark.parametrize("kernel", ["numba", "torch"])
def test_impossible_sequence_raises_the_clear_error_unless_weighted_zero(kernel):
    """A final-state left-right chain of 3 states cannot generate 1 frame: its log-likelihood
    is -inf. With a nonzero gradient weight on it the backward raises NonFiniteError (the
    gradient trainers' message); with weight zero (as after a logsumexp over classes) the
    other sequences get their gradient and it gets exactly zero."""
    rng = np.random.default_rng(7)
    model = _model(rng, "left_right", "final", sparse=True)
    x = torch.tensor(rng.normal(0, 1.5, (3, 6, 2)))
    lengths = torch.tensor([6, 1, 5])
    lo = model.emission.log_prob(x).detach().requires_grad_(True)
    ll = inference._differentiable_log_likelihood(model.log_params(), lo, lengths, kernel=kernel)
    assert ll[1] == float("-inf") and torch.isfinite(ll[[0, 2]]).all()
    with pytest.raises(NonFiniteError, match=r"objective became non-finite.*sequence\(s\) \[1\]"):
        ll.sum().backward(retain_graph=True)
    (ll * torch.tensor([1.0, 0.0, 2.0], dtype=ll.dtype)).sum().backward()
    assert float(lo.grad[1].abs().sum()) == 0 and not torch.isnan(lo.grad).any()
    torch.testing.assert_close(lo.grad[0].sum(), torch.tensor(6.0, dtype=lo.dtype))


def test_double_backward_raises_naming_it():
    rng = np.random.default_rng(9)
    model = _model(rng, "ergodic", "free", sparse=False)
    x = torch.tensor(rng.normal(0, 1.5, (2, 5, 2)))
    with pytest.raises(RuntimeError, match="double backward"):
        torch.autograd.grad(model.log_likelihood(x).sum(), model.trans2_logits, create_graph=True)


def test_model_log_likelihood_uses_the_function_and_the_torch_backend_keeps_autograd():
    rng = np.random.default_rng(11)
    model = _model(rng, "ergodic", "exit", sparse=False)
    x = torch.tensor(rng.normal(0, 1.5, (2, 5, 2)))
    assert type(model.log_likelihood(x).grad_fn).__name__ == "FusedLogLikelihoodBackward"
    assert type(model.log_likelihood(x, backend="numba").grad_fn).__name__ == "FusedLogLikelihoodBackward"
    assert "Fused" not in type(model.log_likelihood(x, backend="torch").grad_fn).__name__
    with torch.no_grad():
        assert model.log_likelihood(x).grad_fn is None


def test_composite_recognition_network():
    """A free grammar over two exit models compiled into one HMM2: gradients through the
    Function equal autograd through the recursion on the composite."""
    from hmm2torch.recognition import compile_network, parse_grammar

    rng = np.random.default_rng(13)
    models = {n: random_model(rng, 3, topology="left_right", end="exit") for n in ("a", "b")}
    net = compile_network(parse_grammar("(a | b)+", models=["a", "b"]), models, entry_penalty=-0.5)
    model = net.model
    x = torch.tensor(rng.normal(0, 1.5, (9, 12, 2)))
    lengths = torch.tensor([12, 7, 3, 12, 9, 5, 12, 2, 10])
    with torch.no_grad():
        log_obs = model.emission.log_prob(x)
    weights = torch.tensor(rng.uniform(0.5, 2.0, 9))
    ll_ref, ref = _grads(model, log_obs, lengths, weights, "torch-autograd")
    assert torch.isfinite(ll_ref).sum() >= 6
    for kernel in ("numba", "torch"):
        ll, got = _grads(model, log_obs, lengths, weights, kernel)
        _assert_same(got, ref)


def test_numba_and_torch_kernels_agree_across_lane_chunks():
    """More sequences than one lane chunk, float32: the two kernels of the Function agree."""
    rng = np.random.default_rng(17)
    model = random_model(rng, 4, topology="ergodic", end="exit", dtype=torch.float32)
    x = torch.tensor(rng.normal(0, 1.5, (70, 30, 2)), dtype=torch.float32)
    lengths = torch.tensor(rng.integers(1, 31, 70))
    with torch.no_grad():
        log_obs = model.emission.log_prob(x)
    weights = torch.ones(70, dtype=torch.float32)
    ll_n, g_n = _grads(model, log_obs, lengths, weights, "numba")
    ll_t, g_t = _grads(model, log_obs, lengths, weights, "torch")
    torch.testing.assert_close(ll_n, ll_t, rtol=1e-5, atol=1e-3)
    for k in g_t:
        torch.testing.assert_close(g_n[k], g_t[k], rtol=1e-4, atol=1e-3, msg=k)


@pytest.mark.parametrize("end", ["free", "exit"])
def test_torch_kernel_keeps_every_tensor_on_the_meta_device(end):
    """Shape-only run: a host copy or .item() of a meta tensor would raise."""
    from hmm2torch.training.build import build_emission, build_model

    model = build_model(build_emission(4, 3, 1, "full"), 4, topology="ergodic", end=end).to("meta")
    log_obs = torch.empty(5, 7, 4, dtype=model.dtype, device="meta", requires_grad=True)
    lengths = torch.empty(5, dtype=torch.long, device="meta")
    ll = inference.log_likelihood(model.log_params(), log_obs, lengths)
    assert ll.device.type == "meta" and type(ll.grad_fn).__name__ == "FusedLogLikelihoodBackward"
    ll.sum().backward()
    assert log_obs.grad.device.type == "meta" and log_obs.grad.shape == log_obs.shape
    for name in ("start_logits", "trans1_logits", "trans2_logits"):
        assert getattr(model, name).grad.device.type == "meta"


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_gradients_match_cpu():
    rng = np.random.default_rng(19)
    model = random_model(rng, 4, topology="left_right", end="exit", dtype=torch.float64)
    x = torch.tensor(rng.normal(0, 1.5, (12, 40, 2)))
    lengths = torch.tensor(rng.integers(2, 41, 12))
    grads = []
    for dev in ("cpu", "cuda"):
        m = model.to(dev)
        m.zero_grad(set_to_none=True)
        ll = m.log_likelihood(x.to(dev), lengths.to(dev))
        assert ll.device.type == dev
        ll[torch.isfinite(ll)].sum().backward()
        grads.append({n: p.grad.detach().cpu() for n, p in m.named_parameters() if p.grad is not None})
    assert set(grads[0]) == set(grads[1])
    for k in grads[0]:
        torch.testing.assert_close(grads[1][k], grads[0][k], rtol=1e-8, atol=1e-9, msg=k)
