"""Neural and frozen-classifier emissions: hybrid HMM2s with a discriminative observation model.

A hybrid HMM/ANN system replaces the densities ``b_n(x)`` by *scaled likelihoods*
``log p(q = n | x) - alpha * log p(q = n)``: the network's state posterior divided by the
state prior (estimated from alignments), ``alpha`` in [0, 1] interpolating between posteriors
(0) and scaled likelihoods (1). By Bayes, ``p(x | n) / p(x) = p(n | x) / p(n)``, so decoding
with them is decoding with the likelihoods up to a per-frame constant. ``scale`` (default 1)
multiplies the scores, the weight of the emissions against the transitions and the grammar
(the acoustic scale of hybrid speech recognisers): a large scale makes the Viterbi path follow
the per-frame argmax of the scores wherever the grammar allows it.

* :class:`NeuralEmission` - any ``nn.Module`` mapping a context window of frames
  ``(B, T, W, E)`` (W = left + 1 + right frames of E encoded features) to per-state scores
  ``(B, T, N)``. The input encoding (standardisation, optionally a piecewise-linear encoding
  on training quantiles) is part of the module, so it travels with the model. The window is
  built inside :meth:`NeuralEmission.log_prob` along the time axis, replicating each
  sequence's edge frames; give ``lengths`` (argument or :meth:`NeuralEmission.sequence_lengths`)
  so a padded sequence's window does not read the padding after its last frame (without
  lengths, the last ``right`` frames of a shorter sequence see the padding).
* :class:`MLP`, :class:`TemporalConv` - the built-in networks (``conf/emission/*.yaml``);
  :class:`Ensemble` - several of them averaged in the posterior domain.
* :class:`FrozenClassifierEmission` - any fitted classifier with ``predict_proba``
  (scikit-learn style) as an emission; not trainable by gradient, eager only.
* :class:`EmissionView` / :class:`IndexedEmission` (from :mod:`hmm2torch.emissions.views`) -
  per-label models and composite networks that share one network over all states (the network
  runs once per frame).

Neural emissions are not re-estimated by EM: ``init_stats`` is empty and ``update`` does
nothing, so EM with the network fixed re-estimates transitions and exits only.
"""

from __future__ import annotations

import contextlib
import math
from typing import Any, Iterator, List, Optional, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from .emissions import Emission, EmissionScores, FixedEmission
from .emissions.views import EmissionView, IndexedEmission

__all__ = [
    "NeuralEmission",
    "NeuralScorer",
    "MLP",
    "TemporalConv",
    "Ensemble",
    "FrozenClassifierEmission",
    "ExpertProductEmission",
    "EmissionView",
    "IndexedEmission",
    "build_neural_emission",
    "ring_min_pool",
    "emission_from_config",
    "context_windows",
    "ENCODINGS",
    "BINS",
    "NETWORKS",
    "tree_bin_edges",
]

ENCODINGS = ("standard", "ple", "steps")
BINS = ("quantile", "tree")
_DTYPES = {"float32": torch.float32, "float64": torch.float64}


def _encoded_width(D: int, encoding: str, n_bins: int, missing_indicators: bool) -> int:
    """The network's input width E for D (pooled) features: the standardised frame, then
    ``n_bins`` ramps per feature (``ple``) or ``n_bins - 1`` steps at the interior edges
    (``steps``), then one missing-reading indicator per feature."""
    extra = {"standard": 0, "ple": int(n_bins), "steps": int(n_bins) - 1}[encoding]
    return D * (1 + extra) + (D if missing_indicators else 0)


def _dtype_name(dt: torch.dtype) -> str:
    return {v: k for k, v in _DTYPES.items()}[dt]


def _pos_int(name: str, v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or int(v) < 1:
        raise ValueError(f"{name}: expected a positive integer, got {v!r}")
    return int(v)


def _pos_scale(v: Any) -> float:
    s = float(v)
    if not (math.isfinite(s) and s > 0):
        raise ValueError(f"scale: expected a finite positive number, got {v!r}")
    return s


def _scaled_likelihoods(log_post: Tensor, log_prior: Tensor, alpha: float, scale: float) -> Tensor:
    """``scale * (log p(q | x) - alpha * log p(q))``: log_post (..., N), log_prior (N,)."""
    out = log_post - alpha * log_prior.to(device=log_post.device, dtype=log_post.dtype)
    return out if scale == 1.0 else scale * out


def ring_min_pool(x: Tensor, sizes: List[int]) -> Tensor:
    """Frames of a circular range-sensor array (..., D) -> (..., D * (1 + len(sizes))): the frame,
    then for every odd size k the minimum over the k neighbouring sensors around each sensor
    (wrapping around the ring: the nearest obstacle in each sector)."""
    outs = [x]
    D = x.shape[-1]
    for k in sizes:
        h = k // 2
        idx = (torch.arange(D, device=x.device)[:, None] + torch.arange(-h, h + 1, device=x.device)[None, :]) % D
        shape: List[int] = list(x.shape[:-1]) + [D, k]
        outs.append(x.index_select(-1, idx.reshape(-1)).reshape(shape).amin(-1))
    return torch.cat(outs, -1)


def tree_bin_edges(values: np.ndarray, classes: np.ndarray, n_bins: int, min_leaf: int = 1) -> np.ndarray:
    """Target-aware bin edges of one feature: values (F,) with integer classes (F,) ->
    (n_bins + 1,) ascending edges, the minimum, the thresholds of a best-first Gini tree on this
    feature alone (at most ``n_bins`` leaves of at least ``min_leaf`` values, thresholds halfway
    between neighbouring distinct values), the maximum; a tree with fewer leaves repeats the
    maximum (empty top bins)."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    c = np.asarray(classes).reshape(-1).astype(np.int64)
    if v.shape != c.shape or v.size < 1:
        raise ValueError(f"values: expected as many values as classes (at least one), got {v.shape} and {c.shape}")
    if bool((c < 0).any()):
        raise ValueError("classes: expected non-negative class numbers")
    order = np.argsort(v, kind="stable")
    v, c = v[order], c[order]
    F, K = v.size, int(c.max()) + 1
    cum = np.zeros((F + 1, K))
    np.add.at(cum[1:], (np.arange(F), c), 1.0)
    cum = np.cumsum(cum, 0)
    m = max(1, int(min_leaf))

    def impurity(counts: np.ndarray, n: np.ndarray) -> np.ndarray:  # n times the Gini impurity
        return n - (counts * counts).sum(-1) / np.maximum(n, 1)

    def best_split(a: int, b: int):
        i = np.arange(a + m, b - m + 1)
        i = i[v[i - 1] < v[i]] if i.size else i
        if not i.size:
            return None
        left, right = cum[i] - cum[a], cum[b] - cum[i]
        gain = impurity(cum[b] - cum[a], np.array(b - a)) - impurity(left, i - a) - impurity(right, b - i)
        k = int(np.argmax(gain))
        return (float(gain[k]), int(i[k])) if gain[k] > 1e-12 else None

    leaves, cuts = [(0, F, best_split(0, F))], []
    while len(leaves) < int(n_bins):
        splittable = [k for k, leaf in enumerate(leaves) if leaf[2] is not None]
        if not splittable:
            break
        k = max(splittable, key=lambda j: leaves[j][2][0])
        a, b, (_, i) = leaves.pop(k)
        cuts.append(0.5 * (v[i - 1] + v[i]))
        leaves += [(a, i, best_split(a, i)), (i, b, best_split(i, b))]
    edges = np.concatenate([[v[0]], np.sort(np.asarray(cuts, dtype=np.float64)), [v[-1]]])
    return np.concatenate([edges, np.full(int(n_bins) + 1 - edges.size, v[-1])])


def context_windows(z: Tensor, left: int, right: int, lengths: Optional[Tensor] = None) -> Tensor:
    """z (B, T, E) -> (B, T, left + 1 + right, E): frame t's window t-left .. t+right, edge
    frames replicated; with lengths (B,) the window of sequence b is clamped to its frames
    [0, lengths[b])."""
    B, T, E = z.shape
    W = left + 1 + right
    if W == 1:
        return z.unsqueeze(2)
    offs = torch.arange(-left, right + 1, device=z.device)
    idx = torch.arange(T, device=z.device)[:, None] + offs[None, :]  # (T, W)
    if lengths is None:
        idx = idx.clamp(0, T - 1).unsqueeze(0).expand(B, T, W)
    else:
        hi = (lengths.to(z.device).long() - 1).clamp(min=0)[:, None, None]
        idx = torch.minimum(idx.clamp(min=0).unsqueeze(0), hi).clamp(max=T - 1)  # (B, T, W)
    flat = idx.reshape(B, T * W, 1).expand(B, T * W, E)
    return torch.gather(z, 1, flat).reshape(B, T, W, E)


# ----------------------------------------------------------------------------- networks
class MLP(nn.Module):
    """Multi-layer perceptron over the flattened window: (B, T, W, E) -> (B, T, n_outputs)."""

    def __init__(
        self,
        in_features: int,
        n_outputs: int,
        window: int = 1,
        hidden: int = 256,
        layers: int = 2,
        dropout: float = 0.1,
    ) -> None:
        super().__init__()
        _pos_int("hidden", hidden)
        if isinstance(layers, bool) or not isinstance(layers, int) or layers < 0:
            raise ValueError(f"layers: expected an integer >= 0, got {layers!r}")
        if not 0.0 <= float(dropout) < 1.0:
            raise ValueError(f"dropout: expected a value in [0, 1), got {dropout!r}")
        mods: list[nn.Module] = []
        d = int(in_features) * int(window)
        for _ in range(layers):
            mods += [nn.Linear(d, hidden), nn.ReLU(), nn.Dropout(float(dropout))]
            d = hidden
        mods.append(nn.Linear(d, n_outputs))
        self.net = nn.Sequential(*mods)

    def forward(self, z: Tensor) -> Tensor:
        return self.net(z.flatten(-2))


class TemporalConv(nn.Module):
    """1-D convolution over the context window (time axis), then a linear head:
    (B, T, W, E) -> (B, T, n_outputs)."""

    def __init__(
        self,
        in_features: int,
        n_outputs: int,
        window: int = 5,
        channels: int = 64,
        kernel: int = 3,
        layers: int = 2,
        hidden: int = 128,
        dropout: float = 0.1,
    ) -> None:
        super().__init__()
        _pos_int("channels", channels)
        _pos_int("kernel", kernel)
        _pos_int("layers", layers)
        _pos_int("hidden", hidden)
        if kernel % 2 != 1:
            raise ValueError(f"kernel: expected an odd size, got {kernel}")
        convs: list[nn.Module] = []
        c = int(in_features)
        for _ in range(layers):
            convs += [nn.Conv1d(c, channels, kernel, padding=kernel // 2, padding_mode="replicate"), nn.ReLU()]
            c = channels
        self.convs = nn.Sequential(*convs)
        self.head = nn.Sequential(
            nn.Flatten(1),
            nn.Dropout(float(dropout)),
            nn.Linear(channels * window, hidden),
            nn.ReLU(),
            nn.Dropout(float(dropout)),
            nn.Linear(hidden, n_outputs),
        )

    def forward(self, z: Tensor) -> Tensor:
        B, T, W, E = z.shape
        h = self.convs(z.reshape(B * T, W, E).transpose(1, 2))  # (BT, C, W)
        return self.head(h).reshape(B, T, -1)


class Ensemble(nn.Module):
    """``members`` networks of one built-in type (``member``, its keyword arguments in
    ``member_kwargs``), each initialised from its own draw: (B, T, W, E) -> (B, T, n_outputs)
    log of the members' mean posterior, ``log mean_m softmax(net_m(z))`` (already normalised,
    so the emission's log-softmax leaves it as it is). :meth:`member_scores` gives every
    member's own scores, which frame training fits one cross-entropy each."""

    def __init__(
        self,
        in_features: int,
        n_outputs: int,
        window: int = 1,
        members: int = 3,
        member: str = "mlp",
        **member_kwargs: Any,
    ) -> None:
        super().__init__()
        _pos_int("members", members)
        if member not in _MEMBER_NETWORKS:
            raise ValueError(f"member: unknown network {member!r} (use one of {sorted(_MEMBER_NETWORKS)})")
        self.members = nn.ModuleList(
            [
                _MEMBER_NETWORKS[member](in_features, n_outputs, window=window, **member_kwargs)
                for _ in range(int(members))
            ]
        )

    def member_scores(self, z: Tensor) -> Tensor:
        """(B, T, W, E) -> (M, B, T, n_outputs) raw scores of every member."""
        outs: List[Tensor] = []
        for m in self.members:
            outs.append(m(z))
        return torch.stack(outs)

    def forward(self, z: Tensor) -> Tensor:
        lp = torch.log_softmax(self.member_scores(z), -1)
        return torch.logsumexp(lp, 0) - math.log(len(self.members))


_MEMBER_NETWORKS = {"mlp": MLP, "conv": TemporalConv}
NETWORKS = {"mlp": MLP, "conv": TemporalConv, "ensemble": Ensemble}


# ----------------------------------------------------------------------------- neural emission
class NeuralEmission(FixedEmission):
    """Hybrid emission: ``log_prob(x) = scale * (log_softmax(network(window(encode(x)))) - alpha * log_prior)``.

    network: maps (B, T, W, E) -> (B, T, n_states), W = context[0] + 1 + context[1], E the
    encoded width (:attr:`encoded_features`); network_config: plain data rebuilding the
    network (``{"type": "mlp"|"conv", **kwargs}`` for the built-ins, or ``{"_target_":
    "module.Class", **kwargs}``), needed by :meth:`to_config`. encoding: ``"standard"``
    ((x - mean) / std), ``"ple"`` (standardised frames plus a piecewise-linear encoding on
    ``n_bins`` bins of each feature: training quantiles with ``bins="quantile"``, or with
    ``bins="tree"`` the thresholds of a per-feature classification tree on the training frames'
    state targets, :func:`tree_bin_edges`) or ``"steps"`` (standardised frames plus hard
    threshold indicators ``1[z > edge]`` at the ``n_bins - 1`` interior bin edges of each
    feature, the same edges). dtype: the dtype of the scores (the
    network computes in its own parameters' dtype). ``missing_indicators``: missing readings
    (NaN) are given to the network as its input: a missing standardised value reads 0 (the
    training mean) and one indicator channel per (pooled) feature, 1 where it is missing, is
    appended to the encoding. An approximation (the network sees a fill-in and the mask; nothing
    is integrated out), unlike the Gaussian emissions' exact marginalisation; trained on data with
    gaps, the network learns what a gap means.
    """

    def __init__(
        self,
        network: nn.Module,
        n_states: int,
        n_features: int,
        context: Sequence[int] = (0, 0),
        alpha: float = 1.0,
        encoding: str = "standard",
        n_bins: int = 16,
        dtype: torch.dtype = torch.float64,
        network_config: dict | None = None,
        ring_pool: Sequence[int] = (),
        missing_indicators: bool = False,
        bins: str = "quantile",
        scale: float = 1.0,
    ) -> None:
        super().__init__()
        if bins not in BINS:
            raise ValueError(f"bins: unknown {bins!r} (use one of {BINS})")
        self.bins = bins
        if not isinstance(missing_indicators, bool):
            raise ValueError(f"missing_indicators: expected True or False, got {missing_indicators!r}")
        self.missing_indicators = missing_indicators
        self.n_states = _pos_int("n_states", n_states)
        self.n_features = _pos_int("n_features", n_features)
        if not isinstance(network, nn.Module):
            raise ValueError(f"network: expected an nn.Module, got {type(network).__name__}")
        ctx = list(context) if isinstance(context, (list, tuple)) else [context, context]
        if len(ctx) != 2 or any(isinstance(c, bool) or not isinstance(c, (int, np.integer)) or c < 0 for c in ctx):
            raise ValueError(f"context: expected (left, right) non-negative integers, got {context!r}")
        if encoding not in ENCODINGS:
            raise ValueError(f"encoding: unknown {encoding!r} (use one of {ENCODINGS})")
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype: expected torch.float32 or torch.float64, got {dtype}")
        self.left, self.right = int(ctx[0]), int(ctx[1])
        pools = [int(k) for k in ring_pool]
        if any(k < 1 or k % 2 == 0 for k in pools):
            raise ValueError(f"ring_pool: expected odd positive sizes, got {list(ring_pool)!r}")
        self.ring_pool = pools
        self.encoding = encoding
        self.n_bins = _pos_int("n_bins", n_bins)
        self.alpha = float(alpha)
        if not math.isfinite(self.alpha):
            raise ValueError(f"alpha: expected a finite number, got {alpha!r}")
        self.scale = _pos_scale(scale)
        self.network = network
        self.network_config = dict(network_config) if network_config is not None else None
        self._dtype = dtype
        self._lengths: Optional[Tensor] = None
        D, N = self.n_features * (1 + len(pools)), self.n_states
        self.register_buffer("input_mean", torch.zeros(D, dtype=torch.float64))
        self.register_buffer("input_std", torch.ones(D, dtype=torch.float64))
        self.register_buffer("bin_edges", torch.linspace(-2.0, 2.0, self.n_bins + 1, dtype=torch.float64).repeat(D, 1))
        self.register_buffer("log_prior", torch.full((N,), -math.log(N), dtype=torch.float64))
        self._check_network()

    # ------------------------------------------------------------------ views
    @property
    def dtype(self) -> torch.dtype:
        return self._dtype

    @property
    def window(self) -> int:
        return self.left + 1 + self.right

    @property
    def encoded_features(self) -> int:
        D = self.n_features * (1 + len(self.ring_pool))
        return _encoded_width(D, self.encoding, self.n_bins, self.missing_indicators)

    def _net_dtype(self) -> torch.dtype:
        p = next(iter(self.network.parameters()), None)
        return p.dtype if p is not None else torch.float32

    def _check_network(self) -> None:
        p = next(iter(self.network.parameters()), None)
        dev = p.device if p is not None else None
        z = torch.zeros(1, 2, self.window, self.encoded_features, dtype=self._net_dtype(), device=dev)
        was = self.network.training
        self.network.eval()
        try:
            with torch.no_grad():
                out = self.network(z)
        except RuntimeError as exc:
            raise ValueError(f"network: fails on an input (B, T, W, E) = {tuple(z.shape)}: {exc}") from exc
        finally:
            self.network.train(was)
        if not isinstance(out, Tensor) or out.dim() != 3 or tuple(out.shape[:2]) != (1, 2):
            raise ValueError(
                f"network: expected an output (B, T, {self.n_states}) for an input (B, T, W, E), "
                f"got {tuple(out.shape) if isinstance(out, Tensor) else type(out).__name__}"
            )
        if out.shape[-1] != self.n_states:
            raise ValueError(
                f"network: outputs {out.shape[-1]} scores per frame, the emission has {self.n_states} states"
            )

    # ------------------------------------------------------------------ normalisation and priors
    @torch.no_grad()
    def fit_normalization(self, frames: Tensor, targets: Tensor | None = None) -> None:
        """Mean / std (and the bin edges of the ``ple`` encoding) from frames (F, D); the tree
        bins (``bins="tree"``) need the frames' state targets (F,) (-1: no target, left out of
        the bins)."""
        f = self._check_frames(frames, "frames").double().to(self.input_mean.device)
        if f.shape[0] < 2:
            raise ValueError(f"frames: need at least 2 frames to normalise, got {f.shape[0]}")
        tree = self.encoding in ("ple", "steps") and self.bins == "tree"
        if tree:
            if targets is None:
                raise ValueError("targets: bins='tree' fits its bin edges on the frames' state targets; none given")
            targets = torch.as_tensor(targets).long().reshape(-1).cpu()
            if targets.shape[0] != f.shape[0] or bool((targets >= self.n_states).any()):
                raise ValueError(
                    f"targets: expected {f.shape[0]} state targets in [-1, {self.n_states}), got shape "
                    f"{tuple(targets.shape)}"
                )
        f = ring_min_pool(f, self.ring_pool) if self.ring_pool else f
        present = ~torch.isnan(f)
        if self.missing_indicators and not bool(present.all()):  # statistics of the readings present
            count = present.sum(0)
            if bool((count < 2).any()):
                raise ValueError(f"frames: feature {int((count < 2).nonzero()[0])} has fewer than 2 readings present")
            zero = torch.zeros_like(f)
            mean = torch.where(present, f, zero).sum(0) / count
            dev = torch.where(present, f - mean, zero)
            self.input_mean.copy_(mean)
            self.input_std.copy_(((dev * dev).sum(0) / (count - 1)).sqrt().clamp_min(1e-6))
            z = (f - self.input_mean) / self.input_std
            q = torch.linspace(0, 1, self.n_bins + 1, dtype=torch.float64, device=z.device)
            self.bin_edges.copy_(torch.nanquantile(z, q, dim=0).T.contiguous())
            if tree:
                self._fit_tree_bins(z, targets)
            return
        self.input_mean.copy_(f.mean(0))
        self.input_std.copy_(f.std(0).clamp_min(1e-6))
        z = (f - self.input_mean) / self.input_std
        q = torch.linspace(0, 1, self.n_bins + 1, dtype=torch.float64, device=z.device)
        self.bin_edges.copy_(torch.quantile(z, q, dim=0).T.contiguous())
        if tree:
            self._fit_tree_bins(z, targets)

    def _fit_tree_bins(self, z: Tensor, targets: Tensor) -> None:
        """Tree bin edges of every standardised feature z (F, D) from the targets (F,) (frames
        with a target and a reading; leaves of at least F / (4 n_bins) frames)."""
        zn, t = z.cpu().numpy(), targets.numpy()
        for d in range(zn.shape[1]):
            keep = (t >= 0) & ~np.isnan(zn[:, d])
            if keep.sum() < 2:
                continue  # too few targets: the quantile edges stay
            min_leaf = max(1, int(keep.sum()) // (4 * self.n_bins))
            edges = tree_bin_edges(zn[keep, d], t[keep], self.n_bins, min_leaf)
            self.bin_edges[d].copy_(torch.from_numpy(edges))

    @torch.no_grad()
    def set_priors(self, counts: Tensor, smoothing: float = 1.0) -> None:
        """State priors from (aligned) state counts (N,): log((counts + smoothing) / total)."""
        c = torch.as_tensor(counts, dtype=torch.float64).reshape(-1).cpu()
        if c.shape[0] != self.n_states or not bool(torch.isfinite(c).all()) or bool((c < 0).any()):
            raise ValueError(f"counts: expected {self.n_states} finite non-negative counts, got {tuple(c.shape)}")
        c = c + float(smoothing)
        if not float(c.sum()) > 0:
            raise ValueError("counts: all zero (give smoothing > 0)")
        self.log_prior.copy_(torch.log(c / c.sum()).to(self.log_prior.device))

    def encode(self, x: Tensor) -> Tensor:
        """x (..., D) -> (..., E) in the network's dtype."""
        if self.ring_pool:
            x = ring_min_pool(x, self.ring_pool)
        mean = self.input_mean.to(x.dtype)
        std = self.input_std.to(x.dtype)
        z = (x - mean) / std
        if self.missing_indicators:
            absent = torch.isnan(z)
            z = torch.where(absent, torch.zeros_like(z), z)
        if self.encoding == "ple":
            edges = self.bin_edges.to(x.dtype)
            lo, hi = edges[:, :-1], edges[:, 1:]
            width = (hi - lo).clamp_min(1e-6)
            e = ((z.unsqueeze(-1) - lo) / width).clamp(0.0, 1.0)  # (..., D, n_bins)
            z = torch.cat([z, e.flatten(-2)], -1)
        elif self.encoding == "steps":
            inner = self.bin_edges[:, 1:-1].to(x.dtype)
            z = torch.cat([z, (z.unsqueeze(-1) > inner).to(z.dtype).flatten(-2)], -1)
        if self.missing_indicators:
            z = torch.cat([z, absent.to(z.dtype)], -1)
        return z.to(self._net_dtype())

    # ------------------------------------------------------------------ scores
    def _check_frames(self, x: Tensor, name: str = "x") -> Tensor:
        if not isinstance(x, Tensor):
            raise ValueError(f"{name}: expected a tensor (..., {self.n_features}), got {type(x).__name__}")
        if x.dim() == 0 or x.shape[-1] != self.n_features:
            raise ValueError(f"{name}: expected frames of width {self.n_features}, got shape {tuple(x.shape)}")
        if not x.is_floating_point():
            x = x.double()
        return x

    @contextlib.contextmanager
    def sequence_lengths(self, lengths: Tensor | Sequence[int] | None) -> Iterator[None]:
        """Within the block, ``log_prob`` of a (B, T, D) batch clamps each window to the
        sequence's frames (lengths (B,)); used by training and decoding of padded batches."""
        old = self._lengths
        self._lengths = None if lengths is None else torch.as_tensor(lengths, dtype=torch.long)
        try:
            yield
        finally:
            self._lengths = old

    def logits(self, x: Tensor, lengths: Optional[Tensor] = None) -> Tensor:
        """Raw network scores: x (B, T, D) -> (B, T, N) (network dtype)."""
        z = context_windows(self.encode(x), self.left, self.right, lengths)
        out = self.network(z)
        if out.dim() != 3 or out.shape[-1] != self.n_states:
            raise ValueError(f"network: outputs shape {tuple(out.shape)}, expected (B, T, {self.n_states})")
        if bool(torch.isnan(out).any()):
            raise ValueError(
                f"network: produced NaN scores ({int(torch.isnan(out).sum())} values); check the "
                "input frames and the network's parameters"
            )
        return out

    def member_logits(self, x: Tensor, lengths: Optional[Tensor] = None) -> Tensor:
        """Scores that frame training fits, one cross-entropy per leading entry: x (B, T, D) ->
        (M, B, T, N); M is the number of members of an :class:`Ensemble` network, else 1 (the
        network's scores)."""
        if not hasattr(self.network, "member_scores"):
            return self.logits(x, lengths).unsqueeze(0)
        z = context_windows(self.encode(x), self.left, self.right, lengths)
        out = self.network.member_scores(z)
        if out.dim() != 4 or out.shape[-1] != self.n_states:
            raise ValueError(f"network: member scores of shape {tuple(out.shape)}, expected (M, B, T, {self.n_states})")
        if bool(torch.isnan(out).any()):
            raise ValueError(f"network: produced NaN scores ({int(torch.isnan(out).sum())} values)")
        return out

    def _as_batch(self, x: Tensor, lengths) -> tuple[Tensor, Optional[Tensor], tuple]:
        x = self._check_frames(x)
        lead = tuple(x.shape[:-1])
        if x.dim() == 1:
            xb = x.reshape(1, 1, -1)
        elif x.dim() == 2:  # one sequence (T, D)
            xb = x.unsqueeze(0)
        else:
            xb = x.reshape(-1, x.shape[-2], x.shape[-1])
        if lengths is None and self._lengths is not None and self._lengths.shape == (xb.shape[0],):
            lengths = self._lengths
        if lengths is not None:
            lengths = torch.as_tensor(lengths, dtype=torch.long)
            if lengths.shape != (xb.shape[0],) or bool((lengths < 1).any()) or bool((lengths > xb.shape[1]).any()):
                raise ValueError(
                    f"lengths: expected ({xb.shape[0]},) values in [1, {xb.shape[1]}], got {lengths.tolist()}"
                )
        return xb, lengths, lead

    def log_posteriors(self, x: Tensor, lengths: Optional[Tensor] = None) -> Tensor:
        """log p(q | x): x (..., D) (a 2-D input is one sequence) -> (..., N)."""
        xb, lengths, lead = self._as_batch(x, lengths)
        lp = torch.log_softmax(self.logits(xb, lengths).to(self._dtype), -1)
        return lp.reshape(*lead, self.n_states)

    def log_prob(self, x: Tensor, lengths: Optional[Tensor] = None) -> Tensor:
        """Scaled log-likelihoods scale * (log p(q | x) - alpha log p(q)): x (B, T, D) (or (T, D)
        one sequence, or (D,) one frame) -> (..., N)."""
        return _scaled_likelihoods(self.log_posteriors(x, lengths), self.log_prior, self.alpha, self.scale)

    def score_missing(self, x: Tensor) -> EmissionScores:
        """With ``missing_indicators``: the scores of frames with NaN readings, the mask given to
        the network (an approximation, see the class); otherwise a ``ValueError``."""
        if not self.missing_indicators:
            return super().score_missing(x)
        return EmissionScores(self.log_prob(x))

    # ------------------------------------------------------------------ Emission interface
    # (statistics and M-step: FixedEmission's, the network is trained by gradient, not by EM)
    @torch.no_grad()
    def initialize(self, frames: Tensor, states: Tensor, *, variance_floor=None, generator=None) -> None:
        """Input normalisation from frames (F, D) and state priors from their states (F,)
        (the network's weights are left as they are)."""
        f = self._check_frames(frames, "frames")
        s = torch.as_tensor(states).long().reshape(-1)
        if s.shape[0] != f.reshape(-1, self.n_features).shape[0]:
            raise ValueError(f"states: expected {f.shape[0]} states (one per frame), got {s.shape[0]}")
        if bool(((s < 0) | (s >= self.n_states)).any()):
            raise ValueError(f"states: expected values in [0, {self.n_states})")
        self.fit_normalization(f.reshape(-1, self.n_features), s)
        self.set_priors(torch.bincount(s.cpu(), minlength=self.n_states).double())

    def split(self, n_components: int, perturb: float = 0.2) -> "Emission":
        raise NotImplementedError("NeuralEmission has no mixture components to split")

    def sample(self, states: Tensor, generator: torch.Generator | None = None) -> Tensor:
        raise NotImplementedError("NeuralEmission is discriminative: it has no density to sample from")

    def scorer(self) -> NeuralScorer:
        """An exportable copy of the scoring path (TorchScript / ONNX; equals ``log_prob``)."""
        return NeuralScorer(self)

    def to_config(self) -> dict:
        if self.network_config is None:
            raise ValueError(
                "network_config: a custom network needs network_config ({'_target_': 'module.Class', ...}) to be saved"
            )
        return {
            "kind": "neural",
            "n_states": self.n_states,
            "n_features": self.n_features,
            "context": [self.left, self.right],
            "alpha": self.alpha,
            "scale": self.scale,
            "encoding": self.encoding,
            "n_bins": self.n_bins,
            "bins": self.bins,
            "dtype": _dtype_name(self._dtype),
            "ring_pool": list(self.ring_pool),
            "missing_indicators": self.missing_indicators,
            "network": dict(self.network_config),
        }


class NeuralScorer(nn.Module):
    """The scoring path of a :class:`NeuralEmission` as a TorchScript- and ONNX-exportable module:
    ``forward(x (B, T, D)) -> (B, T, N)`` scaled log-likelihoods in float64 (the same encoding,
    windows, network, log-softmax and prior as the eager ``log_prob``; windows replicate each
    run's edge frames, so give whole runs, unpadded)."""

    def __init__(self, emission: "NeuralEmission") -> None:
        super().__init__()
        import copy

        self.network = copy.deepcopy(emission.network).eval()
        for p in self.network.parameters():  # an export copy: constants when traced
            p.requires_grad_(False)
        self.left: int = emission.left
        self.right: int = emission.right
        self.ple: bool = emission.encoding == "ple"
        self.steps: bool = emission.encoding == "steps"
        self.register_buffer("ring_sizes", torch.tensor(list(emission.ring_pool), dtype=torch.long))
        self.alpha: float = emission.alpha
        self.scale: float = emission.scale
        self.n_features: int = emission.n_features
        self.indicators: bool = emission.missing_indicators
        self.register_buffer("input_mean", emission.input_mean.detach().clone())
        self.register_buffer("input_std", emission.input_std.detach().clone())
        self.register_buffer("bin_lo", emission.bin_edges[:, :-1].detach().clone())
        self.register_buffer(
            "bin_width", (emission.bin_edges[:, 1:] - emission.bin_edges[:, :-1]).clamp_min(1e-6).detach().clone()
        )
        self.register_buffer("step_edges", emission.bin_edges[:, 1:-1].detach().clone())
        self.register_buffer("log_prior", emission.log_prior.detach().clone())
        p = next(iter(emission.network.parameters()), None)
        self.net_float64: bool = p is not None and p.dtype == torch.float64

    def forward(self, x: Tensor) -> Tensor:
        xd = x.to(torch.float64)
        if self.ring_sizes.numel() > 0:
            sizes: List[int] = self.ring_sizes.tolist()
            xd = ring_min_pool(xd, sizes)
        z = (xd - self.input_mean) / self.input_std
        absent = torch.isnan(z)
        if self.indicators:
            z = torch.where(absent, torch.zeros_like(z), z)
        if self.ple:
            e = ((z.unsqueeze(-1) - self.bin_lo) / self.bin_width).clamp(0.0, 1.0)
            z = torch.cat([z, e.flatten(-2)], -1)
        if self.steps:
            z = torch.cat([z, (z.unsqueeze(-1) > self.step_edges).to(z.dtype).flatten(-2)], -1)
        if self.indicators:
            z = torch.cat([z, absent.to(z.dtype)], -1)
        z = z.to(torch.float64) if self.net_float64 else z.to(torch.float32)
        w = context_windows(z, self.left, self.right, None)
        out = self.network(w).to(torch.float64)
        return self.scale * (torch.log_softmax(out, -1) - self.alpha * self.log_prior)


def _network_from_config(cfg: dict, in_features: int, n_outputs: int, window: int) -> nn.Module:
    cfg = dict(cfg)
    if "type" in cfg:
        kind = cfg.pop("type")
        if kind not in NETWORKS:
            raise ValueError(f"network: unknown type {kind!r} (use one of {sorted(NETWORKS)})")
        return NETWORKS[kind](in_features, n_outputs, window=window, **cfg)
    if "_target_" in cfg:
        import importlib

        mod, _, name = str(cfg.pop("_target_")).rpartition(".")
        cls = getattr(importlib.import_module(mod), name)
        return cls(in_features=in_features, n_outputs=n_outputs, window=window, **cfg)
    raise ValueError(f"network: expected a 'type' or '_target_' key, got {sorted(cfg)}")


def build_neural_emission(
    n_states: int,
    n_features: int,
    network: str | dict = "mlp",
    context=(0, 0),
    alpha: float = 1.0,
    encoding: str = "standard",
    n_bins: int = 16,
    dtype: str = "float64",
    net_dtype: str = "float32",
    seed: int = 0,
    ring_pool: Sequence[int] = (),
    members: int = 1,
    missing_indicators: bool = False,
    bins: str = "quantile",
    scale: float = 1.0,
    **network_kwargs: Any,
) -> NeuralEmission:
    """A NeuralEmission with a built-in network (``network="mlp"`` or ``"conv"``, its
    keyword arguments in ``network_kwargs``) or one given as ``{"_target_": ..., ...}``;
    ``members`` > 1: an :class:`Ensemble` of that many built-in networks of the kind.
    ``missing_indicators``: missing readings given to the network as indicator channels (see
    :class:`NeuralEmission`); ``bins``: the ``ple`` / ``steps`` bin edges, ``"quantile"`` or ``"tree"``
    (target-aware, fitted with the state targets). The Hydra factory of ``conf/emission/mlp.yaml``
    and ``conv.yaml``."""
    members = _pos_int("members", members)
    if network == "ensemble":  # named directly: members (and member) are its arguments
        network_kwargs = {**network_kwargs, "members": members}
    elif members > 1:
        if not isinstance(network, str):
            raise ValueError(f"members: an ensemble is built from a built-in network name, got network={network!r}")
        network_kwargs = {**network_kwargs, "members": members, "member": network}
        network = "ensemble"
    if isinstance(context, int):
        context = (context, context)
    ctx = [int(c) for c in context]
    window = ctx[0] + 1 + ctx[1]
    if encoding not in ENCODINGS:
        raise ValueError(f"encoding: unknown {encoding!r} (use one of {ENCODINGS})")
    D = int(n_features) * (1 + len(list(ring_pool)))
    E = _encoded_width(D, encoding, int(n_bins), bool(missing_indicators))
    cfg = {"type": network, **network_kwargs} if isinstance(network, str) else dict(network)
    if dtype not in _DTYPES:
        raise ValueError(f"dtype: expected one of {sorted(_DTYPES)}, got {dtype!r}")
    if net_dtype not in _DTYPES:
        raise ValueError(f"net_dtype: expected one of {sorted(_DTYPES)}, got {net_dtype!r}")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        net = _network_from_config(cfg, E, int(n_states), window).to(_DTYPES[net_dtype])
    return NeuralEmission(
        net,
        n_states,
        n_features,
        context=ctx,
        alpha=alpha,
        encoding=encoding,
        n_bins=n_bins,
        dtype=_DTYPES[dtype],
        network_config={**cfg, "_net_dtype": net_dtype},
        ring_pool=ring_pool,
        missing_indicators=missing_indicators,
        bins=bins,
        scale=scale,
    )


def emission_from_config(config: dict, state_dict: dict | None = None) -> NeuralEmission:
    """Rebuild a NeuralEmission from ``to_config()`` (and load ``state_dict`` if given)."""
    if not isinstance(config, dict) or config.get("kind") != "neural":
        raise ValueError(
            f"config: expected a dict with kind 'neural', got "
            f"{config.get('kind') if isinstance(config, dict) else type(config).__name__}"
        )
    net_cfg = dict(config["network"])
    net_dtype = net_cfg.pop("_net_dtype", "float32")
    em = build_neural_emission(
        int(config["n_states"]),
        int(config["n_features"]),
        network=net_cfg,
        context=tuple(config["context"]),
        alpha=float(config["alpha"]),
        encoding=str(config["encoding"]),
        n_bins=int(config["n_bins"]),
        dtype=str(config["dtype"]),
        net_dtype=net_dtype,
        ring_pool=list(config.get("ring_pool", [])),
        missing_indicators=bool(config.get("missing_indicators", False)),
        bins=str(config.get("bins", "quantile")),
        scale=float(config.get("scale", 1.0)),
    )
    if state_dict is not None:
        em.load_state_dict(state_dict)
    return em


# ----------------------------------------------------------------------------- frozen classifiers
class FrozenClassifierEmission(FixedEmission):
    """A fitted classifier with ``predict_proba`` (scikit-learn style) as scaled likelihoods
    ``scale * (log max(p(c_n | x), floor) - alpha log p(c_n))``.

    state_classes: the class (an entry of ``classifier.classes_``) scored by each state, (N,)
    (several states may share a class; ``unknown_classes="floor"`` scores a class the classifier
    never saw at ``floor``); the priors are uniform until :meth:`set_priors`. Not trainable by gradient and evaluated eagerly (numpy):
    it has no TorchScript / ONNX form, and :meth:`to_config` cannot hold the classifier.
    """

    def __init__(
        self,
        classifier: Any,
        n_features: int,
        state_classes: Sequence,
        alpha: float = 1.0,
        floor: float = 1e-4,
        dtype: torch.dtype = torch.float64,
        unknown_classes: str = "error",
        scale: float = 1.0,
    ) -> None:
        super().__init__()
        if unknown_classes not in ("error", "floor"):
            raise ValueError(f"unknown_classes: expected 'error' or 'floor', got {unknown_classes!r}")
        if not 0 < float(floor) < 1:
            raise ValueError(f"floor: expected a value in (0, 1), got {floor!r}")
        self.unknown_classes = unknown_classes
        self.state_classes = list(state_classes)
        self.n_states = len(self.state_classes)
        self.n_features = _pos_int("n_features", n_features)
        self.alpha, self.floor, self._dtype = float(alpha), float(floor), dtype
        self.scale = _pos_scale(scale)
        self.register_buffer("columns", torch.zeros(self.n_states, dtype=torch.long))
        self.register_buffer("log_prior", torch.full((self.n_states,), 0.0, dtype=torch.float64))
        self.set_classifier(classifier)

    def set_classifier(self, classifier: Any) -> None:
        """Swap in another fitted classifier (the state -> class columns are looked up again)."""
        if not hasattr(classifier, "predict_proba"):
            raise ValueError(f"classifier: {type(classifier).__name__} has no predict_proba")
        classes = list(getattr(classifier, "classes_", []))
        if not classes:
            raise ValueError("classifier: not fitted (no classes_)")
        cols = []
        for c in self.state_classes:
            if c not in classes and self.unknown_classes == "error":
                raise ValueError(f"state_classes: {c!r} is not a class of the classifier ({classes})")
            cols.append(classes.index(c) if c in classes else len(classes))  # unknown: the floor
        self.classifier = classifier
        self.columns.copy_(torch.as_tensor(cols, dtype=torch.long))
        self._n_classes = len(classes)

    @property
    def dtype(self) -> torch.dtype:
        return self._dtype

    @torch.no_grad()
    def set_priors(self, counts: Tensor, smoothing: float = 1.0) -> None:
        """State priors (N,) from state counts, as :meth:`NeuralEmission.set_priors`."""
        c = torch.as_tensor(counts, dtype=torch.float64).reshape(-1) + float(smoothing)
        if c.shape[0] != self.n_states or not bool(torch.isfinite(c).all()) or bool((c <= 0).any()):
            raise ValueError(f"counts: expected {self.n_states} finite non-negative counts")
        self.log_prior.copy_(torch.log(c / c.sum()))

    def log_posteriors(self, x: Tensor) -> Tensor:
        if not isinstance(x, Tensor) or x.dim() == 0 or x.shape[-1] != self.n_features:
            raise ValueError(
                f"x: expected frames of width {self.n_features}, got "
                f"{tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__}"
            )
        lead = x.shape[:-1]
        flat = x.detach().reshape(-1, self.n_features).cpu().double().numpy()
        if not np.isfinite(flat).all():
            raise ValueError("x: contains NaN or inf frames")
        p = (
            np.asarray(self.classifier.predict_proba(flat), dtype=np.float64)
            if flat.shape[0]
            else np.zeros((0, self._n_classes))
        )
        if p.ndim != 2 or p.shape[1] != self._n_classes:
            raise ValueError(f"classifier: predict_proba returned shape {p.shape}, expected (F, {self._n_classes})")
        if np.isnan(p).any():
            raise ValueError("classifier: predict_proba returned NaN scores")
        p = np.concatenate([p, np.zeros((p.shape[0], 1))], 1)  # column of unknown classes
        lp = np.log(np.maximum(p[:, self.columns.cpu().numpy()], self.floor))
        return torch.from_numpy(lp).to(device=x.device, dtype=self._dtype).reshape(*lead, self.n_states)

    def log_prob(self, x: Tensor) -> Tensor:
        return _scaled_likelihoods(self.log_posteriors(x), self.log_prior, self.alpha, self.scale)

    def to_config(self) -> dict:
        return {
            "kind": "frozen_classifier",
            "n_features": self.n_features,
            "state_classes": self.state_classes,
            "alpha": self.alpha,
            "scale": self.scale,
            "floor": self.floor,
            "classifier": type(self.classifier).__name__,
        }


# ----------------------------------------------------------------------------- products of experts
class ExpertProductEmission(FixedEmission):
    """A network emission and a frozen classifier's posteriors combined as a product of experts:
    ``log_prob(x) = scale * (log_softmax(log p_net(q | x) + weight * log p_expert(q | x)) - alpha
    * log p(q))``, the prior that of the network (``weight = 0`` is the network's own scores).

    network: a :class:`NeuralEmission`; expert: a :class:`FrozenClassifierEmission` over the same
    states (its floored class posteriors; its own ``alpha`` and ``scale`` are not used). The
    network is trained on its own (nothing here is trained). Eager only: the classifier has no
    TorchScript / ONNX form, so :meth:`scorer` (what the online detector and the exports use) and
    :meth:`to_config` refuse."""

    def __init__(
        self,
        network: NeuralEmission,
        expert: FrozenClassifierEmission,
        weight: float,
        alpha: float | None = None,
        scale: float | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(network, NeuralEmission):
            raise ValueError(f"network: expected a NeuralEmission, got {type(network).__name__}")
        if not isinstance(expert, FrozenClassifierEmission):
            raise ValueError(f"expert: expected a FrozenClassifierEmission, got {type(expert).__name__}")
        if expert.n_states != network.n_states or expert.n_features != network.n_features:
            raise ValueError(
                f"expert: scores {expert.n_states} states of {expert.n_features} features, the network "
                f"{network.n_states} of {network.n_features}"
            )
        w = float(weight)
        if not (math.isfinite(w) and w >= 0):
            raise ValueError(f"weight: expected a finite non-negative number, got {weight!r}")
        self.network, self.expert, self.weight = network, expert, w
        self.n_states, self.n_features = network.n_states, network.n_features
        self.alpha = float(network.alpha if alpha is None else alpha)
        self.scale = _pos_scale(network.scale if scale is None else scale)

    @property
    def dtype(self) -> torch.dtype:
        return self.network.dtype

    @property
    def log_prior(self) -> Tensor:
        return self.network.log_prior

    def sequence_lengths(self, lengths) -> contextlib.AbstractContextManager:
        """The network's :meth:`NeuralEmission.sequence_lengths` (padded batches)."""
        return self.network.sequence_lengths(lengths)

    def log_posteriors(self, x: Tensor, lengths: Optional[Tensor] = None) -> Tensor:
        """The product's normalised log posteriors: x (..., D) -> (..., N)."""
        lp = self.network.log_posteriors(x, lengths)
        if self.weight == 0.0:
            return lp
        ex = self.expert.log_posteriors(x).to(device=lp.device, dtype=lp.dtype)
        return torch.log_softmax(lp + self.weight * ex, -1)

    def log_prob(self, x: Tensor, lengths: Optional[Tensor] = None) -> Tensor:
        return _scaled_likelihoods(self.log_posteriors(x, lengths), self.log_prior, self.alpha, self.scale)

    def scorer(self) -> nn.Module:
        raise ValueError(
            "scorer: a product with a frozen classifier has no exportable form (the classifier runs in "
            "numpy); export or deploy the network alone (ExpertProductEmission.network)"
        )

    def to_config(self) -> dict:
        raise ValueError(
            "to_config: a product with a frozen classifier cannot be saved (the classifier is not plain "
            "data); save the network alone (ExpertProductEmission.network) and record the weight"
        )
