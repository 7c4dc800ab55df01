"""The lane forward-backward's own layout of the emissions (``kernels._lanes_layout``, one chunk
at a time inside ``posteriors_lanes``) against the explicit chunk-major copy and numpy's exp, and
the kernel on batches whose chunks stop short of the padded length, against the torch
recursion (float64)."""

import numpy as np
import pytest
import torch

from hmm2torch import inference as inf
from hmm2torch import kernels

from oracles import one_frame_chunk_lengths, random_model


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_layout_equals_the_chunk_major_copy_and_numpys_exp(dtype):
    rng = np.random.default_rng(3)
    B, T, N, W = 45, 7, 4, kernels.LANES
    lo = rng.normal(-20.0, 30.0, (B, T, N)).astype(dtype)
    lo[0, 2, 1] = -np.inf  # one state impossible
    lo[1, 3, :] = -np.inf  # every state impossible: shift 0, ratios 0
    lo[2, 4, 0] = lo[2, 4, 1] - 800.0  # a ratio below exp(-708): 0
    order = rng.permutation(B).astype(np.int64)
    for b0 in (0, W):  # a full chunk and one with padding lanes
        n_t = 5
        lo_c, pr_c, sh_c = np.empty((n_t, N, W)), np.empty((n_t, N, W)), np.empty((n_t, W))
        kernels._lanes_layout(lo, order, b0, lo_c, pr_c, sh_c)
        for l in range(W):
            if b0 + l >= B:
                assert (lo_c[:, :, l] == 0).all() and (sh_c[:, l] == 0).all() and (pr_c[:, :, l] == 1).all()
                continue
            x = lo[order[b0 + l], :n_t].astype(np.float64)
            m = x.max(1)
            m = np.where(np.isfinite(m), m, 0.0)
            np.testing.assert_array_equal(lo_c[:, :, l], x)
            np.testing.assert_array_equal(sh_c[:, l], m)
            ref = np.exp(x - m[:, None])
            ref[ref <= kernels.LAYOUT_TINY] = 0.0
            np.testing.assert_allclose(pr_c[:, :, l], ref, rtol=1e-14, atol=0)
            assert np.isfinite(pr_c[:, :, l]).all()


@pytest.mark.parametrize("end", ["free", "exit"])
def test_chunks_shorter_than_the_batch_equal_torch(end):
    """Sorted by length, the first chunk holds only one-frame sequences (its layout covers two
    frames), the second a mixture up to T; -inf emissions inside sequences: the lane kernel's
    posteriors and counts equal the torch recursion's (float64, 1e-10)."""
    rng = np.random.default_rng(11)
    model = random_model(rng, 4, n_features=2, topology="left_right", end=end)
    B, T = 50, 60
    x, _ = model.sample(B, T, generator=torch.Generator().manual_seed(4))
    lengths = one_frame_chunk_lengths(rng, B, T, kernels.LANES)
    with torch.no_grad():
        p, lo = model.log_params(), model.emission.log_prob(x).clone()
    long_ = int(torch.argmax(lengths))
    lo[long_, 3, 0] = float("-inf")
    fb = inf._lanes_fb(inf._tables(p), lo, lengths, keep_pairs=True)
    assert not fb.redone.any()
    ref = inf._torch_posteriors(p, lo, lengths)
    np.testing.assert_allclose(fb.log_lik, ref.log_lik.numpy(), rtol=1e-12)
    np.testing.assert_allclose(fb.gamma, ref.state_posteriors.numpy(), atol=1e-10)
    np.testing.assert_allclose(fb.pairs, ref.pair_posteriors.numpy(), atol=1e-10)
    np.testing.assert_allclose(fb.tri, ref.triple_counts.numpy(), atol=1e-10)
    assert float(fb.gamma[long_, 3, 0]) == 0.0
