"""Hard state paths for initialisation and Viterbi training: the uniform segmentation of a
left-right model and the transition counts of given paths, on the model's structure and device.
(Emission initialisation is the emission's own: ``Emission.initialize``; k-means lives in
:mod:`hmm2torch.emissions`.)
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..inference import TransitionProbs
from ..structure import PairStructure


def uniform_segmentation(lengths: Tensor, n_states: int, T: int) -> Tensor:
    """(B, T) state labels, frame t of a sequence of length L in state floor(t N / L); -1 pad."""
    t = torch.arange(T, device=lengths.device)[None, :]
    L = lengths.long()[:, None]
    lab = (t * n_states) // L.clamp_min(1)
    return torch.where(t < L, lab.clamp_max(n_states - 1), torch.full_like(lab, -1))


def counts_from_paths(states: Tensor, lengths: Tensor, structure: PairStructure) -> TransitionProbs:
    """Hard transition counts (float64) of state paths ``states (B, T)`` (-1 at padding; a row
    of -1 is a sequence without a path and counts nothing), on the structure: start (N,),
    trans1 (N, N), trans2 (K,), exit1 (N,) one-frame ends, exit2 (P,) last pairs. Steps that
    are not on the structure are dropped. No host synchronisation."""
    s = structure
    N, P, K = s.n_states, s.n_pairs, s.n_triples
    dev = states.device
    f64 = dict(dtype=torch.float64, device=dev)
    B, T = states.shape
    lengths = lengths.to(dev).long()
    q = states.long().clamp_min(0)
    has_path = states[:, 0] >= 0
    start = torch.zeros(N, **f64).index_add(0, q[:, 0], has_path.double())
    exit1 = torch.zeros(N, **f64).index_add(0, q[:, 0], (has_path & (lengths == 1)).double())
    trans1 = torch.zeros(N * N, **f64)
    exit2 = torch.zeros(P, **f64)
    trans2 = torch.zeros(K, **f64)
    multi = has_path & (lengths >= 2)
    pair_index = s.pair_index.to(dev)
    if T >= 2:
        trans1.index_add_(0, q[:, 0] * N + q[:, 1], multi.double())
        last = (lengths - 1).clamp(min=1)
        q_last = q.gather(1, last[:, None]).squeeze(1)
        q_prev = q.gather(1, (last - 1)[:, None]).squeeze(1)
        p_last = pair_index[q_prev, q_last]
        exit2.index_add_(0, p_last.clamp_min(0), (multi & (p_last >= 0)).double())
    if T >= 3 and K > 0:
        tri = s.triples.to(dev)
        tkey = (tri[:, 0] * N + tri[:, 1]) * N + tri[:, 2]  # sorted
        key = ((q[:, :-2] * N + q[:, 1:-1]) * N + q[:, 2:]).reshape(-1)
        pos = torch.searchsorted(tkey, key).clamp(max=K - 1)
        step_ok = (torch.arange(2, T, device=dev)[None, :] < lengths[:, None]) & has_path[:, None]
        hit = (tkey[pos] == key) & step_ok.reshape(-1)
        trans2.index_add_(0, pos, hit.double())
    return TransitionProbs(start, trans1.reshape(N, N), trans2, exit1, exit2)
