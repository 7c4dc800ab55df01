"""Batching, precision, long sequences, sparse = dense, and the Fisher identity."""

import copy

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from hmm2torch import HMM2
from hmm2torch.inference import forward
from oracles import random_model

BACKENDS = ["torch", "numba"]


@settings(max_examples=15, deadline=None)
@given(
    lengths=st.lists(st.integers(1, 12), min_size=1, max_size=5),
    end=st.sampled_from(["free", "final", "exit"]),
    topo=st.sampled_from(["ergodic", "left_right"]),
    seed=st.integers(0, 10_000),
)
def test_batched_equals_one_by_one(lengths, end, topo, seed):
    rng = np.random.default_rng(seed)
    model = random_model(rng, 3, topology=topo, end=end)
    T = max(lengths)
    x = torch.tensor(rng.normal(0, 1.5, (len(lengths), T, 2)))
    lens = torch.tensor(lengths)
    for backend in BACKENDS:
        ll = model.log_likelihood(x, lens, backend=backend).detach()
        post = model.posteriors(x, lens, backend=backend)
        vit = model.viterbi(x, lens, backend=backend)
        for b, L in enumerate(lengths):
            xb = x[b : b + 1, :L]
            assert torch.allclose(
                ll[b], model.log_likelihood(xb, backend=backend).detach(), atol=1e-10, equal_nan=False
            ) or (ll[b] == float("-inf"))
            pb = model.posteriors(xb, backend=backend)
            assert torch.allclose(post.state_posteriors[b, :L], pb.state_posteriors[0], atol=1e-10)
            assert torch.allclose(post.triple_counts[b], pb.triple_counts[0], atol=1e-10)
            assert vit.states[b, :L].tolist() == model.viterbi(xb, backend=backend).states[0].tolist()


@pytest.mark.parametrize("topo", ["ergodic", "left_right"])
def test_sparse_equals_dense(topo):
    rng = np.random.default_rng(4)
    dense = random_model(rng, 6, topology=topo, sparse=False)
    sparse = HMM2.from_params(dense.start_probs, dense.trans1, dense.trans2, dense.emission, sparse=True)
    assert sparse.structure.n_triples < dense.structure.n_triples or topo == "ergodic"
    x = torch.tensor(rng.normal(0, 1.5, (3, 30, 2)))
    lens = torch.tensor([30, 7, 2])
    for backend in BACKENDS:
        a, b = dense.posteriors(x, lens, backend=backend), sparse.posteriors(x, lens, backend=backend)
        torch.testing.assert_close(a.log_lik, b.log_lik, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(a.state_posteriors, b.state_posteriors, rtol=0, atol=1e-10)
        torch.testing.assert_close(a.trans2_counts, b.trans2_counts, rtol=0, atol=1e-10)
        torch.testing.assert_close(a.pair_posteriors_dense(), b.pair_posteriors_dense(), rtol=0, atol=1e-10)
        assert torch.equal(
            dense.viterbi(x, lens, backend=backend).states, sparse.viterbi(x, lens, backend=backend).states
        )


def test_left_right_sparse_cost_is_the_allowed_triples():
    model = random_model(np.random.default_rng(0), 8, topology="left_right")
    assert not model.structure.dense
    assert model.structure.n_triples <= 8 * 4  # two moves from each of <= 2N pairs
    assert model.structure.n_pairs <= 2 * 8


@pytest.mark.parametrize("backend", BACKENDS)
def test_float32_close_to_float64(backend):
    rng = np.random.default_rng(6)
    m64 = random_model(rng, 4, n_features=3, end="final", topology="left_right")
    m32 = copy.deepcopy(m64).to(torch.float32)
    x = torch.tensor(rng.normal(0, 1.5, (4, 60, 3)))
    lens = torch.tensor([60, 40, 13, 3])
    ll64 = m64.log_likelihood(x, lens, backend=backend).detach()
    ll32 = m32.log_likelihood(x.float(), lens, backend=backend).detach()
    assert ll32.dtype == torch.float32
    torch.testing.assert_close(ll32.double(), ll64, rtol=1e-5, atol=1e-3)
    p64, p32 = m64.posteriors(x, lens, backend=backend), m32.posteriors(x.float(), lens, backend=backend)
    torch.testing.assert_close(p32.state_posteriors.double(), p64.state_posteriors, rtol=0, atol=2e-3)
    assert torch.equal(
        m32.viterbi(x.float(), lens, backend=backend).states, m64.viterbi(x, lens, backend=backend).states
    )


def _long_sequence_check(backend, T):
    rng = np.random.default_rng(8)
    model = random_model(rng, 3, topology="left_right", skip=True, end="free", dtype=torch.float32)
    x = torch.tensor(rng.normal(0, 2.0, (1, T, 2)), dtype=torch.float32)
    ll = model.log_likelihood(x, backend=backend).detach()
    assert torch.isfinite(ll).all() and ll.item() < -T
    post = model.posteriors(x, backend=backend)
    assert torch.isfinite(post.state_posteriors).all()
    sums = post.state_posteriors[0].double().sum(-1)
    assert float((sums - 1).abs().max()) < 1e-4
    vit = model.viterbi(x, backend=backend)
    assert (vit.states >= 0).all() and torch.isfinite(vit.log_prob).all()
    assert float(vit.log_prob) <= float(ll) + 1e-3 * abs(float(ll))


def test_very_long_sequence_numba():
    _long_sequence_check("numba", 100_000)


@pytest.mark.slow
def test_very_long_sequence_torch():
    _long_sequence_check("torch", 100_000)


@pytest.mark.parametrize("end", ["free", "final", "exit"])
@pytest.mark.parametrize("topo", ["ergodic", "left_right"])
def test_fisher_identity_gradient_equals_expected_counts(end, topo):
    """d log p(x) / d log a = expected counts: ties the autograd path to the EM path."""
    rng = np.random.default_rng(9)
    model = random_model(rng, 3, topology=topo, end=end)
    x = torch.tensor(rng.normal(0, 1.5, (3, 9, 2)))
    lens = torch.tensor([9, 4, 1])
    with torch.no_grad():
        p = model.log_params()
        log_obs = model.emission.log_prob(x)
    leaves = {
        k: getattr(p, k).detach().clone().requires_grad_()
        for k in ("log_start", "log_trans1", "log_trans2", "log_end1", "log_end2")
    }
    obs = log_obs.clone().requires_grad_()
    ll = forward(p._replace(**leaves), obs, lens, backend="torch").log_lik.sum()
    ll.backward()
    post = model.posteriors(x, lens)
    torch.testing.assert_close(leaves["log_trans2"].grad, post.triple_counts.sum(0), atol=1e-10, rtol=0)
    torch.testing.assert_close(leaves["log_trans1"].grad, post.trans1_counts.sum(0), atol=1e-10, rtol=0)
    torch.testing.assert_close(leaves["log_start"].grad, post.start_counts.sum(0), atol=1e-10, rtol=0)
    torch.testing.assert_close(leaves["log_end1"].grad, post.end1_counts.sum(0), atol=1e-10, rtol=0)
    torch.testing.assert_close(leaves["log_end2"].grad, post.end2_counts.sum(0), atol=1e-10, rtol=0)
    torch.testing.assert_close(obs.grad, post.state_posteriors, atol=1e-10, rtol=0)


def test_gradient_through_model_parameters_is_finite_with_structural_zeros():
    rng = np.random.default_rng(10)
    model = random_model(rng, 4, topology="left_right", end="final", dtype=torch.float32)
    x = torch.randn(2, 20, 2)
    loss = -model.log_likelihood(x).sum()
    loss.backward()
    for name, prm in model.named_parameters():
        assert prm.grad is not None and torch.isfinite(prm.grad).all(), name


def test_duration_pmf_matches_sampled_durations():
    rng = np.random.default_rng(12)
    model = random_model(rng, 3, topology="left_right")
    states = model.sample_states(6000, 60, generator=torch.Generator().manual_seed(1)).numpy()
    for j, prev in ((0, "start"), (1, 0)):
        pmf = model.duration_pmf(j, 59, prev_state=None).double().numpy()
        counts = np.zeros(60)
        for path in states:
            idx = np.flatnonzero(path == j)
            if idx.size == 0 or idx[-1] == len(path) - 1:
                continue  # visit not finished inside the sequence
            counts[idx.size] += 1
        emp = counts / counts.sum()
        n_max = 15  # compare where the visit is short enough not to be cut by the length
        assert np.abs(emp[:n_max] - pmf[:n_max] / pmf[:n_max].sum() * emp[:n_max].sum()).max() < 0.02
        assert pmf[0] == 0 and abs(pmf.sum() - 1) < 1e-6 or pmf.sum() <= 1


def test_sampled_transition_frequencies_match_trans2():
    rng = np.random.default_rng(13)
    model = random_model(rng, 2)
    states = model.sample_states(4000, 30, generator=torch.Generator().manual_seed(2)).numpy()
    t2 = model.trans2.double().numpy()
    counts = np.zeros((2, 2, 2))
    for path in states:
        np.add.at(counts, (path[:-2], path[1:-1], path[2:]), 1)
    freq = counts / counts.sum(-1, keepdims=True)
    assert np.abs(freq - t2).max() < 0.02
    first = np.bincount(states[:, 0], minlength=2) / len(states)
    assert np.abs(first - model.start_probs.double().numpy()).max() < 0.03


def test_sample_emissions_match_the_model():
    rng = np.random.default_rng(14)
    model = random_model(rng, 2, n_features=2, n_components=2, covariance_type="full")
    x, states = model.sample(3000, 5, generator=torch.Generator().manual_seed(3))
    assert x.shape == (3000, 5, 2) and states.shape == (3000, 5)
    xs = x.reshape(-1, 2)[states.reshape(-1) == 0].double()
    em = model.emission
    w, mu, cov = em.weights[0].double(), em.means[0].double(), em.covariances[0].double()
    mean = (w[:, None] * mu).sum(0)
    second = (w[:, None, None] * (cov + mu[:, :, None] * mu[:, None, :])).sum(0)
    torch.testing.assert_close(xs.mean(0), mean.detach(), atol=0.08, rtol=0)
    emp2 = (xs[:, :, None] * xs[:, None, :]).mean(0)
    torch.testing.assert_close(emp2, second.detach(), atol=0.25, rtol=0.05)


cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


@pytest.mark.gpu
@cuda
def test_cuda_matches_cpu():
    rng = np.random.default_rng(15)
    for topo in ("ergodic", "left_right"):
        model = random_model(rng, 4, topology=topo, end="final", dtype=torch.float32)
        x = torch.tensor(rng.normal(0, 1.5, (5, 50, 2)), dtype=torch.float32)
        lens = torch.tensor([50, 49, 10, 2, 1])
        ref_ll = model.log_likelihood(x, lens, backend="numba")
        ref_post = model.posteriors(x, lens)
        ref_vit = model.viterbi(x, lens)
        gm = model.to("cuda")
        xg = x.cuda()
        ll = gm.log_likelihood(xg, lens.cuda()).detach().cpu()
        torch.testing.assert_close(ll, ref_ll, rtol=1e-4, atol=1e-3)
        post = gm.posteriors(xg, lens)
        torch.testing.assert_close(post.state_posteriors.cpu(), ref_post.state_posteriors, atol=1e-3, rtol=0)
        assert torch.equal(gm.viterbi(xg, lens).states.cpu(), ref_vit.states)
        xs, states = gm.sample(3, 10, generator=torch.Generator().manual_seed(0))
        assert xs.is_cuda and states.is_cuda and xs.shape == (3, 10, 2)


@pytest.mark.parametrize("topo,end", [("ergodic", "free"), ("left_right", "final"), ("ergodic", "exit")])
def test_lane_kernels_across_chunks_equal_the_torch_recursion(topo, end):
    """More sequences than one SIMD chunk, mixed lengths (1, 2, ...), an impossible one."""
    rng = np.random.default_rng(21)
    model = random_model(rng, 4, topology=topo, end=end)
    B, T = 70, 23
    x = torch.tensor(rng.normal(0, 1.5, (B, T, 2)))
    lens = torch.tensor(rng.integers(1, T + 1, B))
    lens[:3] = torch.tensor([1, 2, T])
    ll_n = model.log_likelihood(x, lens, backend="numba")
    ll_t = model.log_likelihood(x, lens, backend="torch").detach()
    post = model.posteriors(x, lens, backend="numba")
    finite = torch.isfinite(ll_t)
    assert torch.equal(finite, torch.isfinite(ll_n))
    torch.testing.assert_close(ll_n[finite], ll_t[finite], rtol=1e-12, atol=1e-9)
    torch.testing.assert_close(post.log_lik[finite], ll_t[finite], rtol=1e-12, atol=1e-9)
    v_n, v_t = model.viterbi(x, lens, backend="numba"), model.viterbi(x, lens, backend="torch")
    assert torch.equal(v_n.states, v_t.states)
    torch.testing.assert_close(v_n.log_prob[finite], v_t.log_prob[finite], rtol=1e-12, atol=1e-9)
