"""A small demonstration: build a left-right HMM2, sample from it, decode the samples with
Viterbi and report how often the decoded states agree with the true ones."""

from __future__ import annotations

import time
from typing import NamedTuple

import torch

from ..emissions import GaussianMixture
from ..model import HMM2
from ..topology import Topology


class DemoResult(NamedTuple):
    agreement: float  # share of frames whose decoded state is the true one
    log_lik_per_frame: float
    frames: int
    seconds: float  # forward + Viterbi of the batch, after a warm-up call on it (kernel compilation not counted)


def left_right_demo_model(
    n_states: int = 5,
    n_features: int = 3,
    enter_stay: float = 0.6,
    stay: float = 0.85,
    separation: float = 2.5,
    dtype: torch.dtype = torch.float32,
) -> HMM2:
    """A left-right HMM2 whose states have the paper's two-parameter durations: staying a
    second frame with ``enter_stay`` (a_ijj) and each further one with ``stay`` (a_jjj)."""
    N, D = n_states, n_features
    topo = Topology.left_right(N)
    trans2 = torch.zeros(N, N, N, dtype=torch.float64)
    for i in range(N):
        for j in (i, i + 1):
            if j >= N:
                continue
            if j == N - 1:
                trans2[i, j, j] = 1.0
                continue
            p_stay = stay if i == j else enter_stay
            trans2[i, j, j], trans2[i, j, j + 1] = p_stay, 1 - p_stay
    trans1 = torch.zeros(N, N, dtype=torch.float64)
    for j in range(N):
        if j == N - 1:
            trans1[j, j] = 1.0
        else:
            trans1[j, j], trans1[j, j + 1] = enter_stay, 1 - enter_stay
    start = topo.start_mask.double()
    g = torch.Generator().manual_seed(0)
    means = torch.randn(N, 1, D, generator=g, dtype=torch.float64) * separation
    emission = GaussianMixture.from_params(torch.ones(N, 1), means, torch.ones(N, 1, D), dtype=dtype)
    return HMM2.from_params(start, trans1, trans2, emission, end="free")


def run_demo(n_sequences: int = 64, length: int = 80, seed: int = 0) -> DemoResult:
    model = left_right_demo_model()
    gen = torch.Generator().manual_seed(seed)
    x, states = model.sample(n_sequences, length, generator=gen)
    lengths = torch.randint(length // 2, length + 1, (n_sequences,), generator=gen)
    with torch.no_grad():
        # warm-up on the same batch: the kernel variants its size picks (the lane kernels, serial or
        # parallel) compile (or load from numba's cache) here, not on the clock
        model.log_likelihood(x, lengths)
        model.viterbi(x, lengths)
        t0 = time.perf_counter()
        ll = model.log_likelihood(x, lengths)
        decoded = model.viterbi(x, lengths).states
        seconds = time.perf_counter() - t0
    valid = torch.arange(length)[None, :] < lengths[:, None]
    agreement = float((decoded == states)[valid].double().mean())
    frames = int(lengths.sum())
    return DemoResult(agreement, float(ll.sum()) / frames, frames, seconds)


def main() -> None:
    r = run_demo()
    print("hmm2torch demo: 5-state left-right HMM2, 3-D Gaussians")
    print(f"  sampled {r.frames} frames in 64 sequences of mixed length")
    print(f"  log-likelihood per frame: {r.log_lik_per_frame:.3f}")
    print(f"  Viterbi agreement with the true states: {100 * r.agreement:.1f}%")
    print(
        f"  forward + Viterbi took {r.seconds * 1e3:.1f} ms (after an untimed warm-up call on the same batch, which compiles the kernels)"
    )


if __name__ == "__main__":
    main()
