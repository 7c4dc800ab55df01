"""Pair expansion of an HMM2 and the peer runners of the inference benchmark.

Pair expansion
--------------
An HMM2 is exactly a first-order HMM over state pairs. Because the first
frame has a single state, the expansion carries two kinds of states:

* first-frame states ``(., i)`` for ``t = 1``: start probability ``start[i]``,
  emission of state ``i``;
* pair states ``(i, j)``: emission of state ``j``.

Transitions: ``(., i) -> (i, j)`` with ``trans1[i, j]`` and
``(i, j) -> (j, k)`` with ``trans2[i, j, k]``. Restricted to the states
reachable from the start, this is the smallest first-order model a user could
build by hand; its log-likelihood (free end) equals the HMM2's exactly and its
Viterbi path, read through :attr:`PairExpansion.emit`, is the HMM2's.

Peers
-----
Every peer gets the expanded model, with the emission log densities computed
for the ``N`` HMM2 states only and gathered to the expanded states (pairs
``(i, j)`` share state ``j``'s Gaussian), inside the timed call. Each runner
exposes ``forward()``, ``posteriors()`` and ``viterbi()`` (or ``None`` for an
operation the peer lacks) on the data given to :meth:`prepare`.

Runners: :class:`HmmlearnPeer` (``implementation="log"`` / ``"scaling"``),
:class:`PomegranatePeer` (1.x ``DenseHMM``), :class:`DynamaxPeer` (raw
``hmm_filter`` / ``hmm_smoother`` / ``hmm_posterior_mode``, ``jit`` +
``vmap`` over the batch).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..constants import LOG_2PI
from .models import BenchModel, gaussian_logpdf, reachable_pairs


# --------------------------------------------------------------------------- expansion


@dataclass
class PairExpansion:
    """A first-order HMM equivalent to an HMM2.

    ``prev[s]`` is the previous HMM2 state of expanded state ``s`` (``-1`` for
    a first-frame state), ``emit[s]`` its current HMM2 state (whose Gaussian
    it emits with). ``startprob (S,)`` and ``transmat (S, S)`` are row-stochastic.
    """

    prev: np.ndarray  # (S,) int64
    emit: np.ndarray  # (S,) int64
    startprob: np.ndarray  # (S,)
    transmat: np.ndarray  # (S, S)
    n_hmm2_states: int

    @property
    def n_states(self) -> int:
        return int(self.emit.shape[0])

    @property
    def n_first(self) -> int:
        return int((self.prev < 0).sum())

    @property
    def nnz(self) -> int:
        """Nonzero transitions of the expanded first-order matrix."""
        return int(np.count_nonzero(self.transmat))

    def labels(self):
        return [(int(p) if p >= 0 else None, int(e)) for p, e in zip(self.prev, self.emit)]

    def state_log_obs(self, log_obs: np.ndarray) -> np.ndarray:
        """Gather HMM2 emission log densities ``(..., N)`` to expanded states ``(..., S)``."""
        return np.asarray(log_obs)[..., self.emit]

    def to_hmm2_states(self, path: np.ndarray) -> np.ndarray:
        """Map an expanded state path to HMM2 states (negative entries stay)."""
        path = np.asarray(path)
        out = np.where(path >= 0, self.emit[np.maximum(path, 0)], path)
        return out


def expand_pairs(start: np.ndarray, trans1: np.ndarray, trans2: np.ndarray, restrict: bool = True) -> PairExpansion:
    """Exact first-order pair expansion of an HMM2 (free end).

    With ``restrict`` only the first-frame states with ``start[i] > 0`` and the
    pairs reachable from them are kept; otherwise all ``N + N*N`` states are.
    """
    start = np.asarray(start, dtype=np.float64)
    trans1 = np.asarray(trans1, dtype=np.float64)
    trans2 = np.asarray(trans2, dtype=np.float64)
    n = start.shape[0]
    if trans1.shape != (n, n) or trans2.shape != (n, n, n):
        raise ValueError(f"expected trans1 ({n},{n}) and trans2 ({n},{n},{n}), got {trans1.shape} and {trans2.shape}")
    if restrict:
        firsts = [int(i) for i in np.flatnonzero(start > 0)]
        pairs = reachable_pairs(start, trans1, trans2)
    else:
        firsts = list(range(n))
        pairs = [(i, j) for i in range(n) for j in range(n)]
    prev = np.array([-1] * len(firsts) + [i for i, _ in pairs], dtype=np.int64)
    emit = np.array(firsts + [j for _, j in pairs], dtype=np.int64)
    s = len(prev)
    index = {(i, j): len(firsts) + a for a, (i, j) in enumerate(pairs)}
    startprob = np.zeros(s)
    transmat = np.zeros((s, s))
    for a, i in enumerate(firsts):
        startprob[a] = start[i]
        for j in range(n):
            if trans1[i, j] > 0:
                transmat[a, index[(i, j)]] = trans1[i, j]
    for (i, j), a in index.items():
        for k in range(n):
            if trans2[i, j, k] > 0:
                # (j, k) is reachable whenever (i, j) is, so it is always indexed
                transmat[a, index[(j, k)]] = trans2[i, j, k]
    # unreachable pair rows in an unrestricted expansion can be all zero when
    # trans2 rows are (they never carry mass); make them valid distributions
    dead = transmat.sum(axis=1) <= 0
    transmat[dead, np.flatnonzero(dead)] = 1.0
    return PairExpansion(prev=prev, emit=emit, startprob=startprob, transmat=transmat, n_hmm2_states=n)


def expand_model(model: BenchModel, restrict: bool = True) -> PairExpansion:
    return expand_pairs(model.start, model.trans1, model.trans2, restrict=restrict)


# --------------------------------------------------------------------------- references


def _logsumexp(a: np.ndarray, axis: int) -> np.ndarray:
    m = np.max(a, axis=axis, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    with np.errstate(divide="ignore"):
        out = np.log(np.sum(np.exp(a - m), axis=axis, keepdims=True)) + m
    return np.squeeze(out, axis=axis)


def first_order_log_likelihood(startprob: np.ndarray, transmat: np.ndarray, log_obs: np.ndarray) -> float:
    """Log-space forward of a first-order HMM, free end; ``log_obs (T, S)``."""
    with np.errstate(divide="ignore"):
        ls, lt = np.log(startprob), np.log(transmat)
    alpha = ls + log_obs[0]
    for t in range(1, log_obs.shape[0]):
        alpha = _logsumexp(alpha[:, None] + lt, axis=0) + log_obs[t]
    return float(_logsumexp(alpha, axis=0))


def first_order_viterbi(startprob: np.ndarray, transmat: np.ndarray, log_obs: np.ndarray):
    """Viterbi of a first-order HMM, free end: ``(log_prob, path (T,))``."""
    with np.errstate(divide="ignore"):
        ls, lt = np.log(startprob), np.log(transmat)
    t_len = log_obs.shape[0]
    delta = ls + log_obs[0]
    back = np.zeros((t_len, log_obs.shape[1]), dtype=np.int64)
    for t in range(1, t_len):
        s = delta[:, None] + lt
        back[t] = np.argmax(s, axis=0)
        delta = s[back[t], np.arange(s.shape[1])] + log_obs[t]
    path = np.zeros(t_len, dtype=np.int64)
    path[-1] = int(np.argmax(delta))
    for t in range(t_len - 1, 0, -1):
        path[t - 1] = back[t, path[t]]
    return float(delta[path[-1]]), path


def expanded_log_likelihood(exp: PairExpansion, log_obs: np.ndarray) -> float:
    """HMM2 log-likelihood through the expansion; ``log_obs (T, N)`` per HMM2 state."""
    return first_order_log_likelihood(exp.startprob, exp.transmat, exp.state_log_obs(log_obs))


def expanded_viterbi(exp: PairExpansion, log_obs: np.ndarray):
    """HMM2 Viterbi ``(log_prob, states (T,))`` through the expansion."""
    lp, path = first_order_viterbi(exp.startprob, exp.transmat, exp.state_log_obs(log_obs))
    return lp, exp.to_hmm2_states(path)


# --------------------------------------------------------------------------- peers


def _precision_factor(means: np.ndarray, covs: np.ndarray):
    """``U (N, D, D)`` with ``maha = ||(x - mu) @ U||^2`` and ``const (N,)``."""
    chol = np.linalg.cholesky(covs)
    inv_l = np.linalg.solve(chol, np.broadcast_to(np.eye(means.shape[1]), chol.shape))
    u = np.transpose(inv_l, (0, 2, 1))  # L^{-T}
    log_det = 2.0 * np.log(np.diagonal(chol, axis1=-2, axis2=-1)).sum(-1)
    const = -0.5 * (log_det + means.shape[1] * LOG_2PI)
    return u, const


class Peer:
    """Base class of a peer runner (operations return numpy results or None)."""

    name = "peer"
    #: whether the peer is batched (its throughput depends on the batch size)
    batched = True

    def __init__(self):
        self.model = None
        self.exp = None

    @classmethod
    def available(cls):
        """``None`` if usable, else a short reason (import error)."""
        return None

    def prepare(self, model: BenchModel, exp: PairExpansion, x: np.ndarray, lengths: np.ndarray):
        raise NotImplementedError

    def forward(self):
        """Per-sequence log-likelihoods ``(B,)`` (or their total)."""
        return None

    def posteriors(self):
        """State posteriors on the expanded states."""
        return None

    def viterbi(self):
        """Expanded state paths ``(B, T)`` (or concatenated)."""
        return None


# ---- hmmlearn


class HmmlearnPeer(Peer):
    """hmmlearn ``GaussianHMM(covariance_type="full")`` on the expansion.

    Emission log densities are computed for the ``N`` HMM2 Gaussians with
    hmmlearn's own ``log_multivariate_normal_density`` and gathered to the
    expanded states (a subclass overriding ``_compute_log_likelihood``).
    hmmlearn loops over sequences in Python, so its throughput does not depend
    on the batch size.
    """

    batched = False

    def __init__(self, implementation: str = "log"):
        super().__init__()
        self.implementation = implementation
        self.name = f"hmmlearn ({implementation})"

    @classmethod
    def available(cls):
        try:
            import hmmlearn.hmm  # noqa: F401
        except Exception as e:  # pragma: no cover - depends on the env
            return f"{type(e).__name__}: {e}"
        return None

    def prepare(self, model, exp, x, lengths):
        from hmmlearn import hmm
        from hmmlearn.stats import log_multivariate_normal_density

        emit = exp.emit
        means_n, covs_n = model.means.copy(), model.covs.copy()

        class PairGaussianHMM(hmm.GaussianHMM):
            def _compute_log_likelihood(self, X):
                return log_multivariate_normal_density(X, means_n, covs_n, "full")[:, emit]

        s = exp.n_states
        m = PairGaussianHMM(
            n_components=s, covariance_type="full", implementation=self.implementation, init_params="", params=""
        )
        m.startprob_ = exp.startprob.copy()
        m.transmat_ = exp.transmat.copy()
        m.means_ = model.means[emit].copy()
        m.covars_ = model.covs[emit].copy()
        m.n_features = model.dim
        self.hmm = m
        lengths = np.asarray(lengths, dtype=np.int64)
        self.lengths = lengths
        self.X = np.concatenate([x[b, : lengths[b]] for b in range(x.shape[0])], axis=0)
        self.model, self.exp = model, exp
        return self

    def forward(self):
        return np.asarray([self.hmm.score(self.X, self.lengths)])

    def posteriors(self):
        return self.hmm.score_samples(self.X, self.lengths)[1]

    def viterbi(self):
        return self.hmm.decode(self.X, self.lengths, algorithm="viterbi")[1]


# ---- pomegranate


class PomegranatePeer(Peer):
    """pomegranate 1.x ``DenseHMM`` with ``Normal(covariance_type="full")``.

    The ``N`` HMM2 Gaussians are pomegranate ``Normal`` objects; their log
    densities are gathered to the expanded states and passed as
    ``emissions=`` (this is what ``log_probability`` does internally, minus
    the ``S / N``-fold duplicated Gaussian evaluations). End probabilities are
    1 (free end). ``forward_backward`` builds a ``(B, T-1, S, S)`` tensor, so
    posteriors run in chunks of sequences that keep it under ``chunk_bytes``.
    pomegranate takes one common length per batch (all benchmark lengths are
    equal).
    """

    name = "pomegranate DenseHMM"

    def __init__(self, chunk_bytes: float = 256e6):
        super().__init__()
        self.chunk_bytes = float(chunk_bytes)

    @classmethod
    def available(cls):
        try:
            import pomegranate  # noqa: F401
            from pomegranate.hmm import DenseHMM  # noqa: F401
            from pomegranate.distributions import Normal  # noqa: F401
        except Exception as e:  # pragma: no cover
            return f"{type(e).__name__}: {e}"
        return None

    def prepare(self, model, exp, x, lengths):
        import torch
        from pomegranate.distributions import Normal
        from pomegranate.hmm import DenseHMM

        lengths = np.asarray(lengths)
        if not np.all(lengths == x.shape[1]):
            raise ValueError("pomegranate runner needs equal lengths")
        f32 = torch.float32
        self.dists = [
            Normal(
                means=torch.tensor(model.means[i], dtype=f32),
                covs=torch.tensor(model.covs[i], dtype=f32),
                covariance_type="full",
            )
            for i in range(model.n_states)
        ]
        nodes = [self.dists[int(e)] for e in exp.emit]
        # distinct objects for DenseHMM bookkeeping (index()-based lookups);
        # emissions are supplied explicitly, so these are never evaluated
        nodes = [
            Normal(means=d.means.detach().clone(), covs=d.covs.detach().clone(), covariance_type="full") for d in nodes
        ]
        self.hmm = DenseHMM(
            distributions=nodes,
            edges=torch.tensor(exp.transmat, dtype=f32),
            starts=torch.tensor(exp.startprob / exp.startprob.sum(), dtype=f32),
            ends=torch.ones(exp.n_states, dtype=f32),
        )
        self.emit = torch.as_tensor(exp.emit)
        self.X = torch.as_tensor(np.ascontiguousarray(x, dtype=np.float32))
        self.model, self.exp = model, exp
        b, t = x.shape[:2]
        per_seq = max(1, t - 1) * exp.n_states**2 * 4
        self.chunk = int(max(1, min(b, self.chunk_bytes // per_seq)))
        return self

    def _emissions(self, X):
        import torch

        b, t, d = X.shape
        flat = X.reshape(-1, d)
        e = torch.stack([dist.log_probability(flat) for dist in self.dists], dim=-1)
        return e.reshape(b, t, -1)[..., self.emit].contiguous()

    def forward(self):
        import torch

        with torch.no_grad():
            e = self._emissions(self.X)
            f = self.hmm.forward(emissions=e)
            return torch.logsumexp(f[:, -1] + self.hmm.ends, dim=1).numpy()

    def posteriors(self):
        import torch

        out = []
        with torch.no_grad():
            for s in range(0, self.X.shape[0], self.chunk):
                e = self._emissions(self.X[s : s + self.chunk])
                _, r, _, _, _ = self.hmm.forward_backward(emissions=e)
                out.append(torch.exp(r))
        return torch.cat(out).numpy()

    def viterbi(self):
        import torch

        with torch.no_grad():
            e = self._emissions(self.X)
            return self.hmm.viterbi(emissions=e).numpy()


# ---- dynamax


class DynamaxPeer(Peer):
    """dynamax raw inference functions, ``jax.jit(jax.vmap(...))`` over the batch.

    The ``(T, S)`` emission log-likelihoods (``N`` full Gaussians, gathered to
    the expanded states) are computed inside the jitted function. Compilation
    happens in the benchmark's warm-up call; results are blocked on.
    """

    name = "dynamax (jit+vmap)"

    @classmethod
    def available(cls):
        try:
            import jax  # noqa: F401
            from dynamax.hidden_markov_model import inference  # noqa: F401
        except Exception as e:  # pragma: no cover
            return f"{type(e).__name__}: {e}"
        return None

    def prepare(self, model, exp, x, lengths):
        import jax
        import jax.numpy as jnp
        from dynamax.hidden_markov_model.inference import hmm_filter, hmm_posterior_mode, hmm_smoother

        lengths = np.asarray(lengths)
        if not np.all(lengths == x.shape[1]):
            raise ValueError("dynamax runner needs equal lengths")
        u, const = _precision_factor(model.means, model.covs)
        means = jnp.asarray(model.means, dtype=jnp.float32)
        u = jnp.asarray(u, dtype=jnp.float32)
        const = jnp.asarray(const, dtype=jnp.float32)
        emit = jnp.asarray(exp.emit)
        init = jnp.asarray(exp.startprob, dtype=jnp.float32)
        trans = jnp.asarray(exp.transmat, dtype=jnp.float32)

        def loglik(xs):  # (T, D) -> (T, S)
            y = jnp.einsum("td,nde->tne", xs, u) - jnp.einsum("nd,nde->ne", means, u)
            ll = const - 0.5 * jnp.sum(y * y, axis=-1)
            return ll[:, emit]

        def fwd(xs):
            return hmm_filter(init, trans, loglik(xs)).marginal_loglik

        # hmm_smoother is jitted with compute_trans_probs traced (a Python ``if`` on it
        # fails under jit); call the undecorated function inside our own jit instead
        smoother = getattr(hmm_smoother, "__wrapped__", hmm_smoother)

        def post(xs):
            return smoother(init, trans, loglik(xs), compute_trans_probs=False).smoothed_probs

        def vit(xs):
            return hmm_posterior_mode(init, trans, loglik(xs))

        self._fwd = jax.jit(jax.vmap(fwd))
        self._post = jax.jit(jax.vmap(post))
        self._vit = jax.jit(jax.vmap(vit))
        self.X = jax.device_put(jnp.asarray(x, dtype=jnp.float32))
        self.model, self.exp = model, exp
        return self

    def forward(self):
        return np.asarray(self._fwd(self.X).block_until_ready())

    def posteriors(self):
        return np.asarray(self._post(self.X).block_until_ready())

    def viterbi(self):
        return np.asarray(self._vit(self.X).block_until_ready())


PEERS = {
    "hmmlearn-log": lambda: HmmlearnPeer("log"),
    "hmmlearn-scaling": lambda: HmmlearnPeer("scaling"),
    "pomegranate": PomegranatePeer,
    "dynamax": DynamaxPeer,
}


def peer_available(key: str):
    cls = {
        "hmmlearn-log": HmmlearnPeer,
        "hmmlearn-scaling": HmmlearnPeer,
        "pomegranate": PomegranatePeer,
        "dynamax": DynamaxPeer,
    }[key]
    return cls.available()


def reference_log_likelihoods(
    model: BenchModel, x: np.ndarray, lengths: np.ndarray, exp: PairExpansion | None = None
) -> np.ndarray:
    """Float64 per-sequence log-likelihoods through the expansion (slow; checks only)."""
    exp = expand_model(model) if exp is None else exp
    lo = gaussian_logpdf(x, model.means, model.covs)
    return np.array([expanded_log_likelihood(exp, lo[b, : lengths[b]]) for b in range(x.shape[0])])
