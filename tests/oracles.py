"""Test oracles: random models, brute-force path enumeration, pair-state expansion."""

from __future__ import annotations

import itertools

import numpy as np
import torch

from hmm2torch import HMM2, GaussianMixture, Topology


def random_probs(rng: np.random.Generator, shape, mask=None) -> np.ndarray:
    p = rng.gamma(1.0, size=shape) + 0.05
    if mask is not None:
        p = p * mask
    s = p.sum(-1, keepdims=True)
    return np.divide(p, s, out=np.zeros_like(p), where=s > 0)


def random_mixture(
    rng: np.random.Generator,
    n_states: int,
    n_components: int,
    n_features: int,
    covariance_type: str = "full",
    dtype=torch.float64,
) -> GaussianMixture:
    """Random weights, means and (positive definite) covariances of any covariance type."""
    N, M, D = n_states, n_components, n_features
    weights = random_probs(rng, (N, M))
    means = rng.normal(0, 1.5, (N, M, D))
    if covariance_type == "full":
        A = rng.normal(0, 0.4, (N, M, D, D))
        cov = A @ np.swapaxes(A, -1, -2) + 0.5 * np.eye(D)
    elif covariance_type == "diag":
        cov = rng.uniform(0.3, 1.5, (N, M, D))
    else:
        cov = rng.uniform(0.3, 1.5, (N, M))
    return GaussianMixture.from_params(weights, means, cov, dtype=dtype)


def random_model(
    rng: np.random.Generator,
    n_states: int,
    n_features: int = 2,
    n_components: int = 1,
    covariance_type: str = "full",
    topology: str = "ergodic",
    end: str = "free",
    sparse: bool | None = None,
    dtype=torch.float64,
    skip: bool = False,
) -> HMM2:
    N, D, M = n_states, n_features, n_components
    topo = Topology.resolve(topology, N, skip=skip)
    start = random_probs(rng, (N,), topo.start_mask.numpy())
    t1m = topo.trans1_mask.numpy().astype(float)
    t2m = topo.trans2_mask.numpy().astype(float)
    exit1 = exit2 = None
    if end == "exit":
        final = topo.final_mask.numpy()
        exit1 = np.where(final, rng.uniform(0.1, 0.5, N), 0.0)
        exit2 = np.where(final[None, :], rng.uniform(0.1, 0.5, (N, N)), 0.0)
        trans1 = random_probs(rng, (N, N), t1m) * (1 - exit1)[:, None]
        trans2 = random_probs(rng, (N, N, N), t2m) * (1 - exit2)[:, :, None]
        # rows with no allowed move at all exit for sure
        exit1 = np.where(t1m.sum(1) > 0, exit1, 1.0) * final + 0.0
        exit2 = np.where(t2m.sum(2) > 0, exit2, np.where(final[None, :], 1.0, 0.0))
    else:
        trans1 = random_probs(rng, (N, N), t1m)
        trans2 = random_probs(rng, (N, N, N), t2m)
    em = random_mixture(rng, N, M, D, covariance_type, dtype)
    final_states = None
    return HMM2.from_params(
        start, trans1, trans2, em, end=end, exit1=exit1, exit2=exit2, final_states=final_states, sparse=sparse
    )


# every topology (left-right with skips too) x ending x dense / sparse structure: the small
# models the kernel oracle tests enumerate
STRUCTURE_CASES = [
    (topo, end, sparse)
    for topo in ("ergodic", "left_right", "left_right_skip")
    for end in ("free", "final", "exit")
    for sparse in (False, True)
]


def case_model(rng: np.random.Generator, topo: str, end: str, sparse: bool, N: int = 3, dtype=torch.float64) -> HMM2:
    """``random_model`` of one ``STRUCTURE_CASES`` entry (``"left_right_skip"``: left-right
    with skips), two features."""
    skip = topo == "left_right_skip"
    return random_model(
        rng, N, n_features=2, topology="left_right" if skip else topo, skip=skip, end=end, sparse=sparse, dtype=dtype
    )


def ragged_batch(rng: np.random.Generator, B: int, T: int, n_features: int = 2) -> tuple[torch.Tensor, torch.Tensor]:
    """x (B, T, n_features) normal(0, 1.5) and lengths (B,) uniform in [1, T], the first three
    1, 2 and T (a one-frame, a two-frame and a full sequence in every batch)."""
    x = torch.tensor(rng.normal(0, 1.5, (B, T, n_features)))
    lengths = torch.tensor(rng.integers(1, T + 1, B))
    lengths[:3] = torch.tensor([1, 2, T])
    return x, lengths


def one_frame_chunk_lengths(rng: np.random.Generator, B: int, T: int, n_ones: int) -> torch.Tensor:
    """lengths (B,) in random order: ``n_ones`` one-frame sequences (sorted by length they fill
    a lane chunk of their own), the others uniform in [2, T]."""
    lengths = torch.tensor(np.r_[np.ones(n_ones, np.int64), rng.integers(2, T + 1, B - n_ones)])
    return lengths[torch.from_numpy(rng.permutation(B))]


@torch.no_grad()
def brute_force(model: HMM2, x: torch.Tensor) -> dict:
    """Enumerate every state path of one sequence x (T, D) in float64."""
    T = x.shape[0]
    N = model.n_states
    p = model.log_params()
    ls = p.log_start.double()
    l1 = p.log_trans1.double()
    l2 = model.structure.dense_triples(p.log_trans2.double()).clone()
    if not model.structure.dense:  # missing triples are -inf, not 0
        mask = model.structure.dense_triples(torch.ones_like(p.log_trans2.double())) > 0
        l2 = torch.where(mask, l2, torch.tensor(float("-inf"), dtype=torch.float64))
    e1, e2 = p.log_end1.double(), p.log_end2.double()
    obs = model.emission.log_prob(x[None]).double()[0]
    paths, scores = [], []
    for path in itertools.product(range(N), repeat=T):
        s = ls[path[0]] + obs[0, path[0]]
        if T >= 2:
            s = s + l1[path[0], path[1]] + obs[1, path[1]]
        for t in range(2, T):
            s = s + l2[path[t - 2], path[t - 1], path[t]] + obs[t, path[t]]
        s = s + (e1[path[0]] if T == 1 else e2[path[-2], path[-1]])
        paths.append(path)
        scores.append(float(s))
    scores = np.array(scores)
    ll = np.logaddexp.reduce(scores)
    w = np.exp(scores - ll) if np.isfinite(ll) else np.zeros_like(scores)
    gamma = np.zeros((T, N))
    pair = np.zeros((T, N, N))
    tri = np.zeros((N, N, N))
    for path, wi in zip(paths, w):
        for t in range(T):
            gamma[t, path[t]] += wi
            if t >= 1:
                pair[t, path[t - 1], path[t]] += wi
            if t >= 2:
                tri[path[t - 2], path[t - 1], path[t]] += wi
    best = int(np.argmax(scores))
    return dict(log_lik=ll, gamma=gamma, pair=pair, tri=tri, best_path=list(paths[best]), best_score=scores[best])


@torch.no_grad()
def pair_expansion(model: HMM2):
    """First-order HMM over states (h, j) = (previous, current) plus first-frame states
    (start, j): start probs, transition matrix and the emitting state of each expanded
    state. Returns (startprob (S,), transmat (S, S), emit_state (S,), end (S,))."""
    N = model.n_states
    S = N + N * N
    start = model.start_probs.double().numpy()
    t1 = model.trans1.double().numpy()
    t2 = model.trans2.double().numpy()
    pi = np.zeros(S)
    A = np.zeros((S, S))
    emit = np.zeros(S, dtype=int)
    pi[:N] = start
    emit[:N] = np.arange(N)
    for i in range(N):
        for j in range(N):
            emit[N + i * N + j] = j
            A[i, N + i * N + j] = t1[i, j]
            for k in range(N):
                A[N + i * N + j, N + j * N + k] = t2[i, j, k]
    return pi, A, emit
