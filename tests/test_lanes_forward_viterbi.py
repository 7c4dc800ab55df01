"""The lane forward (``kernels.forward_log_lanes``) and lane Viterbi (``kernels.viterbi_lanes``),
which lay out each chunk of LANES sequences from log_obs (B, T, N) themselves, against
brute-force enumeration (tiny models) and the torch recursion (float64, 1e-10): ragged lengths
(one- and two-frame sequences, chunks shorter than the batch), -inf emissions inside a sequence,
every ending, float32 input, and the serial twins equal to the parallel kernels."""

import zlib

import numpy as np
import pytest
import torch

from hmm2torch import inference as inf
from hmm2torch import kernels

from oracles import STRUCTURE_CASES, brute_force, case_model, one_frame_chunk_lengths, ragged_batch, random_model


def _lanes_forward(p, lo, lengths, serial=False):
    """(log_lik (B,), lossy (B,)) of the lane forward kernel, in the batch's order."""
    tb = inf._tables(p)
    order, lens = inf._length_order(lengths)
    lossy = np.zeros(lens.shape[0], dtype=np.bool_)
    kernel = kernels.forward_log_lanes.serial if serial else kernels.forward_log_lanes
    ll_sorted = kernel(
        lo.numpy(),
        lens,
        order.numpy().astype(np.int64),
        *tb.lane_space(),
        tb.growth,
        kernels.LAYOUT_TINY,
        lossy,
    )
    B = lengths.shape[0]
    ll, flagged = np.empty(B), np.zeros(B, dtype=np.bool_)
    ll[order.numpy()], flagged[order.numpy()] = ll_sorted[:B], lossy[:B]
    return ll, flagged


def _lanes_viterbi(p, lo, lengths, serial=False):
    """(states (B, T), scores (B,)) of the lane Viterbi kernel."""
    tb = inf._tables(p)
    order, lens = inf._length_order(lengths)
    B, T, _ = lo.shape
    states = np.full((B, T), -1, dtype=np.int64)
    kernel = kernels.viterbi_lanes.serial if serial else kernels.viterbi_lanes
    score = kernel(lo.numpy(), lens, order.numpy().astype(np.int64), *tb.log_space(), states)
    return states, score


def _path_score(model, lo, states, length):
    """Joint log-probability of one state path under the model (lo (T, N) its log-densities)."""
    with torch.no_grad():
        p = model.log_params()
        l2 = model.structure.dense_triples(p.log_trans2.double()).clone()
        if not model.structure.dense:  # missing triples are -inf, not 0
            mask = model.structure.dense_triples(torch.ones_like(p.log_trans2.double())) > 0
            l2 = torch.where(mask, l2, torch.tensor(float("-inf"), dtype=torch.float64))
    s = [int(v) for v in states[:length]]
    v = float(p.log_start[s[0]]) + float(lo[0, s[0]])
    if length == 1:
        return v + float(p.log_end1[s[0]])
    v += float(p.log_trans1[s[0], s[1]]) + float(lo[1, s[1]])
    for t in range(2, length):
        v += float(l2[s[t - 2], s[t - 1], s[t]]) + float(lo[t, s[t]])
    return v + float(p.log_end2[s[length - 2], s[length - 1]])


@pytest.mark.parametrize("topo,end,sparse", STRUCTURE_CASES)
def test_lanes_forward_and_viterbi_brute_force(topo, end, sparse):
    rng = np.random.default_rng(zlib.crc32(repr(("lanes-fv", topo, end, sparse)).encode()))
    model = case_model(rng, topo, end, sparse)
    B, T = 12, 6
    x, lengths = ragged_batch(rng, B, T)
    with torch.no_grad():
        p, lo = model.log_params(), model.emission.log_prob(x)
    ll, lossy = _lanes_forward(p, lo, lengths)
    assert not lossy.any()
    states, score = _lanes_viterbi(p, lo, lengths)
    for b in range(B):
        L = int(lengths[b])
        ref = brute_force(model, x[b, :L])
        np.testing.assert_allclose(ll[b], float(ref["log_lik"]), rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(score[b], float(ref["best_score"]), rtol=1e-10, atol=1e-10)
        if np.isfinite(score[b]):
            assert (states[b, :L] >= 0).all() and (states[b, L:] == -1).all()
            np.testing.assert_allclose(_path_score(model, lo[b], states[b], L), score[b], rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("topology", ["left_right", "ergodic"])
@pytest.mark.parametrize("end", ["free", "exit"])
def test_lanes_ragged_batch_with_impossible_frames_equals_torch(topology, end):
    """Sorted by length the first chunk holds only one-frame sequences, the others a mixture
    up to T; one sequence has an impossible state inside it, one a frame that only one state
    explains: log-likelihoods and Viterbi scores equal the torch recursion's, the serial twins
    the parallel kernels, and the public API dispatches to the same results."""
    rng = np.random.default_rng(zlib.crc32(repr(("lanes-ragged", topology, end)).encode()))
    model = random_model(rng, 4, n_features=2, topology=topology, end=end)
    B, T = 75, 50
    x, _ = model.sample(B, T, generator=torch.Generator().manual_seed(5))
    lengths = one_frame_chunk_lengths(rng, B, T, kernels.LANES)
    with torch.no_grad():
        p, lo = model.log_params(), model.emission.log_prob(x).clone()
    longest = int(torch.argmax(lengths))
    lo[longest, 3, 0] = float("-inf")
    second = int(torch.argsort(lengths)[-2])
    lo[second, 2, 1:] = float("-inf")
    with torch.no_grad():
        ref_ll = inf.forward(p, lo, lengths, backend="torch").log_lik
        ref_vit = inf.viterbi(p, lo, lengths, backend="torch")
    ll, lossy = _lanes_forward(p, lo, lengths)
    ok = ~lossy
    assert ok.sum() >= B - 2
    np.testing.assert_allclose(ll[ok], ref_ll.numpy()[ok], rtol=1e-10, atol=1e-10)
    ll_s, lossy_s = _lanes_forward(p, lo, lengths, serial=True)
    np.testing.assert_array_equal(ll_s, ll)
    np.testing.assert_array_equal(lossy_s, lossy)
    api = inf.forward(p, lo, lengths, backend="numba").log_lik
    np.testing.assert_allclose(api.numpy(), ref_ll.numpy(), rtol=1e-10, atol=1e-10)

    states, score = _lanes_viterbi(p, lo, lengths)
    np.testing.assert_allclose(score, ref_vit.log_prob.numpy(), rtol=1e-10, atol=1e-10)
    states_s, score_s = _lanes_viterbi(p, lo, lengths, serial=True)
    np.testing.assert_array_equal(states_s, states)
    np.testing.assert_array_equal(score_s, score)
    for b in range(B):
        L = int(lengths[b])
        if np.isfinite(score[b]):
            np.testing.assert_allclose(_path_score(model, lo[b], states[b], L), score[b], rtol=1e-10, atol=1e-10)
    api_vit = inf.viterbi(p, lo, lengths, backend="numba")
    np.testing.assert_array_equal(api_vit.log_prob.numpy(), score)
    finite = np.isfinite(score)
    np.testing.assert_array_equal(api_vit.states.numpy()[finite], states[finite])
    assert (api_vit.states.numpy()[~finite] == -1).all()


def test_lanes_float32_input_equals_float64():
    """float32 log-densities: the kernels read them as they are and compute in float64, so the
    results equal the kernels on the same values cast to float64."""
    rng = np.random.default_rng(17)
    model = random_model(rng, 5, n_features=3, topology="left_right", end="final")
    B, T = 40, 80
    x, _ = model.sample(B, T, generator=torch.Generator().manual_seed(2))
    lengths = torch.tensor(rng.integers(1, T + 1, B))
    with torch.no_grad():
        p, lo = model.log_params(), model.emission.log_prob(x)
    lo32 = lo.float()
    ll32, lossy32 = _lanes_forward(p, lo32, lengths)
    ll64, lossy64 = _lanes_forward(p, lo32.double(), lengths)
    np.testing.assert_array_equal(lossy32, lossy64)
    np.testing.assert_array_equal(ll32, ll64)
    st32, sc32 = _lanes_viterbi(p, lo32, lengths)
    st64, sc64 = _lanes_viterbi(p, lo32.double(), lengths)
    np.testing.assert_array_equal(sc32, sc64)
    np.testing.assert_array_equal(st32, st64)
