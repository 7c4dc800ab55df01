"""Random HMM2 models and data for the inference benchmark (numpy only).

A benchmark model is a second-order HMM with ``N`` states, one full-covariance
Gaussian per state and one of two topologies:

* ``left_right``: the chain starts in state 0 and moves ``j -> j`` or
  ``j -> j + 1`` (no skip); the last state only loops. The second-order
  distribution ``trans2[i, j, :]`` has the same support ``{j, j + 1}`` for
  every history ``i``, but its values depend on ``i`` (a genuine HMM2).
* ``ergodic``: every start, first-step transition and triple is allowed.

Conventions follow ``docs/design.md``: ``start[i] = P(q_1 = i)``,
``trans1[j, k] = P(q_2 = k | q_1 = j)``,
``trans2[i, j, k] = P(q_t = k | q_{t-1} = j, q_{t-2} = i)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..constants import LOG_2PI

STRUCTURES = ("left_right", "ergodic")


@dataclass
class BenchModel:
    """Parameters of a random HMM2 with one full Gaussian per state (float64)."""

    structure: str
    start: np.ndarray  # (N,)
    trans1: np.ndarray  # (N, N)
    trans2: np.ndarray  # (N, N, N)
    means: np.ndarray  # (N, D)
    covs: np.ndarray  # (N, D, D), full, well conditioned

    @property
    def n_states(self) -> int:
        return int(self.start.shape[0])

    @property
    def dim(self) -> int:
        return int(self.means.shape[1])

    def masks(self):
        """Boolean support masks ``(start, trans1, trans2)``."""
        return self.start > 0, self.trans1 > 0, self.trans2 > 0

    def n_triples(self, reachable_only: bool = True) -> int:
        """Number of allowed triples ``(i, j, k)`` (after reachable pairs ``(i, j)``)."""
        t2 = self.trans2 > 0
        if not reachable_only:
            return int(t2.sum())
        pairs = reachable_pairs(self.start, self.trans1, self.trans2)
        return int(sum(t2[i, j].sum() for i, j in pairs))

    def log_obs(self, x: np.ndarray) -> np.ndarray:
        """Per-state emission log densities ``(..., T, N)`` of ``x (..., T, D)`` (float64)."""
        return gaussian_logpdf(np.asarray(x, dtype=np.float64), self.means, self.covs)


def _dirichlet_rows(rng: np.random.Generator, mask: np.ndarray, concentration: float):
    """Random rows (last axis) summing to 1 on ``mask``, zero elsewhere."""
    g = rng.gamma(concentration, 1.0, size=mask.shape) * mask
    s = g.sum(axis=-1, keepdims=True)
    if np.any(s <= 0):
        raise ValueError("every row of the mask needs at least one allowed entry")
    return g / s


def topology_masks(n_states: int, structure: str):
    """Support masks ``(start (N,), trans1 (N,N), trans2 (N,N,N))`` of a topology."""
    n = int(n_states)
    if n < 1:
        raise ValueError(f"n_states must be >= 1, got {n_states}")
    if structure == "ergodic":
        return (np.ones(n, bool), np.ones((n, n), bool), np.ones((n, n, n), bool))
    if structure == "left_right":
        start = np.zeros(n, bool)
        start[0] = True
        step = np.zeros((n, n), bool)
        for j in range(n):
            step[j, j] = True
            if j + 1 < n:
                step[j, j + 1] = True
        trans2 = np.broadcast_to(step[None, :, :], (n, n, n)).copy()
        return start, step, trans2
    raise ValueError(f"structure must be one of {STRUCTURES}, got {structure!r}")


def random_gaussians(rng: np.random.Generator, n_states: int, dim: int, separation: float = 1.5):
    """Means ``(N, D)`` and well-conditioned full covariances ``(N, D, D)``.

    Covariances are ``Q diag(s) Q^T`` with a random rotation ``Q`` and
    eigenvalues ``s`` in ``[0.5, 2]`` (condition number <= 4).
    """
    means = rng.normal(0.0, separation, size=(n_states, dim))
    covs = np.empty((n_states, dim, dim))
    for i in range(n_states):
        q, r = np.linalg.qr(rng.normal(size=(dim, dim)))
        q = q * np.sign(np.diag(r))[None, :]
        s = rng.uniform(0.5, 2.0, size=dim)
        c = (q * s[None, :]) @ q.T
        covs[i] = 0.5 * (c + c.T)
    return means, covs


def random_hmm2(
    n_states: int, dim: int, structure: str = "ergodic", seed: int = 0, self_loop: float = 4.0
) -> BenchModel:
    """A random HMM2 with ``N`` states, ``D``-dimensional full Gaussians.

    ``self_loop`` (left-right only) biases ``trans1`` and ``trans2`` towards
    staying, so sampled sequences visit the whole chain over a few hundred
    frames instead of rushing to the last state.
    """
    rng = np.random.default_rng(seed)
    m_start, m1, m2 = topology_masks(n_states, structure)
    start = _dirichlet_rows(rng, m_start, 1.0)
    trans1 = _dirichlet_rows(rng, m1, 1.0)
    trans2 = _dirichlet_rows(rng, m2, 1.0)
    if structure == "left_right" and n_states > 1:
        # mix with a "stay" bias, keeping the support
        stay1 = np.eye(n_states)
        trans1 = trans1 + self_loop * stay1 * m1
        trans1 /= trans1.sum(axis=-1, keepdims=True)
        stay2 = np.broadcast_to(np.eye(n_states)[None], m2.shape)
        trans2 = trans2 + self_loop * stay2 * m2
        trans2 /= trans2.sum(axis=-1, keepdims=True)
    means, covs = random_gaussians(rng, n_states, dim)
    return BenchModel(structure=structure, start=start, trans1=trans1, trans2=trans2, means=means, covs=covs)


def _draw(rng: np.random.Generator, probs: np.ndarray) -> np.ndarray:
    """One categorical draw per row of ``probs (B, N)``."""
    c = np.cumsum(probs, axis=-1)
    u = rng.random(probs.shape[0]) * c[:, -1]
    return np.minimum((c < u[:, None]).sum(axis=-1), probs.shape[-1] - 1)


def sample_states(model: BenchModel, batch: int, length: int, rng: np.random.Generator) -> np.ndarray:
    """State sequences ``(B, T)`` (int64) drawn from the HMM2 chain."""
    b, t_len = int(batch), int(length)
    q = np.zeros((b, t_len), dtype=np.int64)
    if t_len == 0:
        return q
    q[:, 0] = _draw(rng, np.broadcast_to(model.start, (b, model.n_states)))
    if t_len > 1:
        q[:, 1] = _draw(rng, model.trans1[q[:, 0]])
    for t in range(2, t_len):
        q[:, t] = _draw(rng, model.trans2[q[:, t - 2], q[:, t - 1]])
    return q


def sample(
    model: BenchModel,
    batch: int,
    length: int,
    seed: int = 0,
    mixed_lengths: bool = False,
    min_length: int | None = None,
):
    """Sample a padded batch from ``model``.

    Returns ``x (B, T, D) float32``, ``lengths (B,) int64`` and
    ``states (B, T) int64`` (``-1`` at padding). With ``mixed_lengths`` the
    lengths are uniform in ``[min_length, T]`` (default ``T // 2``) with the
    first sequence of full length; padded frames are zeros (finite).
    """
    rng = np.random.default_rng(seed)
    b, t_len = int(batch), int(length)
    states = sample_states(model, b, t_len, rng)
    chol = np.linalg.cholesky(model.covs)  # (N, D, D)
    z = rng.standard_normal((b, t_len, model.dim))
    x = model.means[states] + np.einsum("btij,btj->bti", chol[states], z)
    lengths = np.full(b, t_len, dtype=np.int64)
    if mixed_lengths and b > 0:
        lo = max(1, t_len // 2 if min_length is None else int(min_length))
        lengths = rng.integers(lo, t_len + 1, size=b).astype(np.int64)
        lengths[0] = t_len
        pad = np.arange(t_len)[None, :] >= lengths[:, None]
        x[pad] = 0.0
        states[pad] = -1
    return x.astype(np.float32), lengths, states


def gaussian_logpdf(x: np.ndarray, means: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """Full-covariance Gaussian log densities ``(..., N)`` of ``x (..., D)``."""
    x = np.asarray(x, dtype=np.float64)
    chol = np.linalg.cholesky(covs)  # (N, D, D)
    log_det = 2.0 * np.log(np.diagonal(chol, axis1=-2, axis2=-1)).sum(-1)  # (N,)
    # precision factor U = L^{-T}: maha = || (x - mu) @ L^{-T} ||^2
    eye = np.eye(means.shape[1])
    inv_l = np.linalg.solve(chol, np.broadcast_to(eye, chol.shape))  # L^{-1}
    diff = x[..., None, :] - means  # (..., N, D)
    y = np.einsum("...nd,ned->...ne", diff, inv_l)
    maha = (y * y).sum(-1)
    return -0.5 * (maha + log_det + means.shape[1] * LOG_2PI)


def reachable_pairs(start: np.ndarray, trans1: np.ndarray, trans2: np.ndarray):
    """Sorted list of state pairs ``(i, j)`` reachable from the start.

    ``(i, j)`` is reachable if ``start[i] > 0`` and ``trans1[i, j] > 0``, or
    if ``(h, i)`` is reachable and ``trans2[h, i, j] > 0``.
    """
    n = start.shape[0]
    seen = set()
    frontier = [(i, j) for i in range(n) if start[i] > 0 for j in range(n) if trans1[i, j] > 0]
    seen.update(frontier)
    while frontier:
        nxt = []
        for i, j in frontier:
            for k in np.flatnonzero(trans2[i, j] > 0):
                p = (j, int(k))
                if p not in seen:
                    seen.add(p)
                    nxt.append(p)
        frontier = nxt
    return sorted((int(i), int(j)) for i, j in seen)
