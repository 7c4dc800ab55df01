"""HMM2.log_params through one autograd node (inference.NormalisedLogParams, the CPU gradient
path) against the torch ops it replaces: values and gradients of every logit for every ending,
topology and sparsity, gradcheck, zero gradient on disallowed entries."""

import itertools

import pytest
import torch

from hmm2torch.training.build import build_emission, build_model


def _model(end, topology, skip, sparse, seed=0):
    m = build_model(build_emission(4, 2, seed=seed), 4, topology=topology, skip=skip, end=end).double()
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in m.parameters(recurse=False):
            p.add_(torch.randn(p.shape, generator=g, dtype=p.dtype))
        if sparse:  # a disallowed triple and (for exit) a disallowed exit
            m.trans2_mask[0] = False
            if end == "exit":
                m.exit2_mask[-1] = False
    return m


CASES = list(itertools.product(["exit", "final", "free"], ["left_right", "ergodic"], [False, True], [False, True]))


@pytest.mark.parametrize("end,topology,skip,sparse", CASES)
def test_fused_log_params_equal_the_torch_ops_and_their_gradients(end, topology, skip, sparse):
    m = _model(end, topology, skip, sparse)
    logits = list(m.parameters(recurse=False))
    fused = m.log_params()
    ref = m._torch_log_params(m.structure_on(m.device))
    assert fused.log_trans2.grad_fn is not None and type(fused.log_trans2.grad_fn).__name__.startswith("Normalised")
    g = torch.Generator().manual_seed(7)
    weights = [torch.randn(t.shape, generator=g, dtype=torch.float64) for t in ref[:5]]
    grads = []
    for p in (fused, ref):
        for name, a, b in zip(p._fields[:5], p[:5], ref[:5]):
            assert a.shape == b.shape, name
            assert torch.equal(torch.isfinite(a), torch.isfinite(b)), name
            torch.testing.assert_close(a[torch.isfinite(a)], b[torch.isfinite(b)], rtol=1e-12, atol=1e-12, msg=name)
        loss = sum(
            (torch.where(torch.isfinite(t), t, 0.0) * w).sum() for t, w in zip(p[:5], weights) if t.requires_grad
        )
        grads.append(torch.autograd.grad(loss, logits, allow_unused=True, materialize_grads=True))
    for p, a, b in zip(logits, *grads):
        assert not torch.isnan(a).any()
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
    # disallowed entries get exactly zero
    assert float(grads[0][0][~m.start_mask].abs().sum()) == 0.0
    assert float(grads[0][1][~m.trans1_mask].abs().sum()) == 0.0
    assert float(grads[0][2][~m.trans2_mask].abs().sum()) == 0.0


@pytest.mark.parametrize("end", ["exit", "final"])
def test_fused_log_params_pass_gradcheck(end):
    from hmm2torch import inference

    m = _model(end, "ergodic", False, True, seed=3)
    ex = end == "exit"
    masks = (m.start_mask, m.trans1_mask, m.trans2_mask, *(m._exit_allowed() if ex else (None, None)))
    plan = inference.log_params_plan(m.structure, end, masks, m.final_mask if end == "final" else None)

    def fn(*logits):
        out = inference.NormalisedLogParams.apply(*logits, *([] if ex else [None, None]), plan)
        return tuple(torch.where(torch.isfinite(t), t, torch.zeros_like(t)) for t in out if t.requires_grad)

    inputs = tuple(p.detach().clone().requires_grad_(True) for p in m.parameters(recurse=False))
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-7)


def test_no_grad_and_frozen_logits_keep_the_torch_ops():
    m = _model("exit", "left_right", False, False)
    with torch.no_grad():
        assert m.log_params().log_start.grad_fn is None
    for p in m.parameters(recurse=False):
        p.requires_grad_(False)
    assert m.log_params().log_trans2.grad_fn is None
