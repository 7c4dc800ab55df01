"""Discriminative training of recognition networks: lattice-free MMI for HMM2 networks.

A compiled network's parameters are products of member parameters and constant grammar
weights (:mod:`~hmm2torch.recognition.network`, ``Network.routes``). Here that construction is
a differentiable function: every composite log-parameter is the log-sum over its route entries
of ``log member_1 + log member_2 + log constant``, gathered from the members' ``log_params()``,
and the composite emission log-densities are the members' columns, so autograd carries the
gradient of any network log-likelihood to the members' logits and emission parameters.

Objective of one run ``x`` with reference label sequence ``y`` (frame labels ``r_t``):

* numerator ``log p(x, y) = log p(x | y) + log P(y | G)``: the network of the label sequence
  (``sequence_grammar``) plus the grammar's (constant) weight of the sequence;
* denominator ``log p(x | G)``: the free grammar network ``G`` (its edge probabilities, no
  decoding penalties). In boosted MMI (Povey's bMMI with frame accuracy) the denominator's
  log-densities are raised by ``boost`` at every frame whose state's label differs from
  ``r_t``: ``sum_paths p(x, q) exp(boost * #frames where label(q_t) != r_t)``;
* per-run term ``mmi = num - den = log P(y | x)`` (<= 0), mixed with ``ml_weight * num``.

Every log-likelihood goes through :func:`hmm2torch.inference.log_likelihood`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, NamedTuple, Sequence

import numpy as np
import torch
from torch import Tensor

from ..inference import HMM2Params, log_likelihood
from ..model import HMM2
from ..structure import PairStructure
from .embedded import _member_position
from .grammar import Grammar, sequence_grammar, sequence_log_prob
from .network import END1, END2, START, TRANS1, TRANS2, Network, compile_network

__all__ = [
    "CompositeMap",
    "DiscriminativeRun",
    "MemberLayout",
    "NetworkObjective",
    "block_log_likelihood",
    "ObjectiveTerms",
    "composite_log_obs",
    "composite_log_params",
    "composite_log_params_many",
    "composite_map",
    "frame_reference",
    "member_flat_log_params",
    "member_log_obs",
]

NEG_INF = float("-inf")
OBJECTIVES = ("mmi", "bmmi")
_TABLES = ("start", "trans1", "trans2", "exit1", "exit2")


@dataclass(frozen=True)
class MemberLayout:
    """Where each member's log-parameters lie in the flat vector of
    :func:`member_flat_log_params`: per model ``base`` offset, ``n`` states and ``k`` triples
    (blocks start (n), trans1 (n*n), trans2 (k), end1 (n), end2 (n*n)); the last entry of the
    vector is a constant 0 (a route without a second member). ``state_base``: first column of
    each model in :func:`member_log_obs`."""

    names: tuple[str, ...]
    base: tuple[int, ...]
    n: tuple[int, ...]
    k: tuple[int, ...]
    state_base: tuple[int, ...]
    size: int

    @staticmethod
    def of(models: Mapping[str, HMM2]) -> "MemberLayout":
        names = tuple(models)
        base, n, k, sb = [], [], [], []
        off = soff = 0
        for name in names:
            m = models[name]
            if not isinstance(m, HMM2) or m.end != "exit":
                raise ValueError(f"models: {name!r} must be an HMM2 with end='exit'")
            ni, ki = m.n_states, m.structure.n_triples
            base.append(off)
            n.append(ni)
            k.append(ki)
            sb.append(soff)
            off += 2 * ni + 2 * ni * ni + ki
            soff += ni
        return MemberLayout(names, tuple(base), tuple(n), tuple(k), tuple(sb), off + 1)

    @property
    def zero(self) -> int:
        return self.size - 1

    def position(self, kind: int, model: int, idx: np.ndarray, member: HMM2) -> np.ndarray:
        """Flat positions of the member statistics ``(kind, model, idx)`` (route targets)."""
        b, n, k = self.base[model], self.n[model], self.k[model]
        idx = np.asarray(idx, np.int64)
        pos = _member_position(member, kind, idx) if kind == TRANS2 else idx  # end2: dense (n, n) keys
        start = {START: 0, TRANS1: n, TRANS2: n + n * n, END1: n + n * n + k, END2: 2 * n + n * n + k}[kind]
        return b + start + pos


def member_flat_log_params(models: Mapping[str, HMM2], layout: MemberLayout) -> Tensor:
    """(layout.size,) the members' log-parameters in ``layout`` order, differentiable
    w.r.t. their logits, followed by a constant 0."""
    parts = []
    for name in layout.names:
        p = models[name].log_params()
        parts += [p.log_start, p.log_trans1.reshape(-1), p.log_trans2, p.log_end1, p.log_end2.reshape(-1)]
    parts.append(torch.zeros(1, dtype=parts[0].dtype, device=parts[0].device))
    return torch.cat(parts)


def member_log_obs(models: Mapping[str, HMM2], layout: MemberLayout, x: Tensor) -> Tensor:
    """x (..., D) -> (..., S) every member's emission log-densities side by side
    (S = total member states, columns from ``layout.state_base``)."""
    return torch.cat([models[name].emission.log_prob(x) for name in layout.names], -1)


class _Gather(NamedTuple):
    target: Tensor  # (C,) long: entry of the composite table
    src: Tensor  # (C, 2) long: flat member positions
    log_const: Tensor  # (C,) float64: log of the grammar weight
    size: int


@dataclass
class CompositeMap:
    """A compiled network as a function of its members: ``tables`` (start, trans1, trans2,
    exit1, exit2) gather plans, ``structure`` (the network's), ``state_column (N,)`` the member
    column of each composite state and ``state_model (N,)`` its model number in the layout."""

    structure: PairStructure
    n_states: int
    state_column: Tensor
    state_model: Tensor
    tables: dict[str, _Gather]
    packed: _Gather | None = None

    @property
    def n_triples(self) -> int:
        return self.structure.n_triples

    def packed_plan(self) -> _Gather:
        """The five tables as one gather plan over the packed vector ``[start (N) | trans1
        (N*N) | trans2 (K) | exit1 (N) | exit2 (N*N)]`` (built once)."""
        if self.packed is None:
            parts, off = [], 0
            for name in _TABLES:
                g = self.tables[name]
                parts.append((g.target + off, g.src, g.log_const))
                off += g.size
            self.packed = _Gather(
                torch.cat([t for t, _, _ in parts]),
                torch.cat([s for _, s, _ in parts]),
                torch.cat([c for _, _, c in parts]),
                off,
            )
        return self.packed


def composite_map(net: Network, models: Mapping[str, HMM2], layout: MemberLayout) -> CompositeMap:
    """The gather plan of ``net`` (compiled from ``models``) over the flat member vector."""
    gidx = {name: i for i, name in enumerate(layout.names)}
    missing = [lab for lab in net.labels if lab not in gidx]
    if missing:
        raise ValueError(f"models: the network uses {missing}, which the layout lacks")
    to_global = np.array([gidx[lab] for lab in net.labels], np.int64)
    with torch.no_grad():
        flat = member_flat_log_params(models, layout).double().cpu().numpy()
    N = net.n_states
    s = net.model.structure
    tkey = ((s.triples[:, 0] * N + s.triples[:, 1]) * N + s.triples[:, 2]).numpy()
    tables = {}
    for name in _TABLES:
        r = net.routes[name]
        comp = r.comp.astype(np.int64)
        if name == "trans2":
            pos = np.clip(np.searchsorted(tkey, comp), 0, max(len(tkey) - 1, 0))
            keep = (tkey[pos] == comp) if len(tkey) else np.zeros(len(comp), bool)
            target, size = pos, len(tkey)
        else:
            keep = np.ones(len(comp), bool)
            target, size = comp, (N * N if name in ("trans1", "exit2") else N)
        src = np.full((len(comp), 2), layout.zero, np.int64)
        for col in range(2):
            for m_local in np.unique(r.model[:, col]):
                if m_local < 0:
                    continue
                g = int(to_global[m_local])
                for kind in np.unique(r.kind[r.model[:, col] == m_local, col]):
                    sel = (r.model[:, col] == m_local) & (r.kind[:, col] == kind)
                    src[sel, col] = layout.position(int(kind), g, r.index[sel, col], models[layout.names[g]])
        log_const = np.log(r.value) - flat[src[:, 0]] - flat[src[:, 1]]
        tables[name] = _Gather(
            torch.from_numpy(target[keep]),
            torch.from_numpy(src[keep]),
            torch.from_numpy(log_const[keep]),
            int(size),
        )
    state_model = torch.from_numpy(to_global[net.model_of_state.numpy()])
    base = torch.as_tensor(layout.state_base, dtype=torch.long)
    return CompositeMap(s, N, base[state_model] + net.local_state, state_model, tables)


def _group_logsumexp(values: Tensor, target: Tensor, size: int) -> Tensor:
    """(size,) log sum of exp(values) per target (-inf where no value lands)."""
    neg = torch.full((size,), NEG_INF, dtype=values.dtype, device=values.device)
    top = neg.scatter_reduce(0, target, values.detach(), "amax", include_self=True)
    top = torch.where(torch.isfinite(top), top, torch.zeros_like(top))
    tot = torch.zeros(size, dtype=values.dtype, device=values.device).index_add(
        0, target, torch.exp(values - top[target])
    )
    pos = tot > 0
    return torch.where(pos, torch.log(torch.where(pos, tot, torch.ones_like(tot))) + top, neg)


def composite_log_params(cmap: CompositeMap, flat: Tensor) -> HMM2Params:
    """The network's log-parameters from the flat member vector ``flat (layout.size,)``
    (differentiable; structural zeros stay -inf)."""
    dev, dt = flat.device, flat.dtype
    out = {}
    for name in _TABLES:
        g = cmap.tables[name]
        src = g.src.to(dev)
        vals = flat[src[:, 0]] + flat[src[:, 1]] + g.log_const.to(device=dev, dtype=dt)
        out[name] = _group_logsumexp(vals, g.target.to(dev), g.size)
    N = cmap.n_states
    return HMM2Params(
        out["start"],
        out["trans1"].reshape(N, N),
        out["trans2"],
        out["exit1"],
        out["exit2"].reshape(N, N),
        cmap.structure.to(dev) if dev.type != "cpu" else cmap.structure,
    )


def composite_log_params_many(maps: Sequence[CompositeMap], flat: Tensor) -> list[HMM2Params]:
    """:func:`composite_log_params` of several networks in one gather and one grouped
    log-sum-exp over their packed plans (:meth:`CompositeMap.packed_plan`): a handful of
    torch ops whatever the number of networks and tables."""
    if not maps:
        return []
    dev, dt = flat.device, flat.dtype
    plans = [cm.packed_plan() for cm in maps]
    offsets = np.concatenate([[0], np.cumsum([g.size for g in plans])]).tolist()
    target = torch.cat([g.target + o for g, o in zip(plans, offsets)]).to(dev)
    src = torch.cat([g.src for g in plans]).to(dev)
    log_const = torch.cat([g.log_const for g in plans]).to(device=dev, dtype=dt)
    vals = flat.index_select(0, src.reshape(-1)).reshape(-1, 2).sum(1) + log_const
    packed = _group_logsumexp(vals, target, int(offsets[-1]))
    out = []
    for cm, block in zip(maps, torch.split(packed, [g.size for g in plans])):
        N, K = cm.n_states, cm.n_triples
        start, t1, t2, e1, e2 = torch.split(block, [N, N * N, K, N, N * N])
        out.append(
            HMM2Params(
                start,
                t1.reshape(N, N),
                t2,
                e1,
                e2.reshape(N, N),
                cm.structure.to(dev) if dev.type != "cpu" else cm.structure,
            )
        )
    return out


def composite_log_obs(cmap: CompositeMap, member_obs: Tensor) -> Tensor:
    """(..., S) member log-densities -> (..., N) the network's."""
    return member_obs.index_select(-1, cmap.state_column.to(member_obs.device))


def _block_dense(blocks: Sequence[Tensor], offsets: Sequence[int], total: int) -> Tensor:
    """(total, total) with the square ``blocks`` on the diagonal at ``offsets``, -inf elsewhere."""
    keys, vals = [], []
    for blk, o in zip(blocks, offsets):
        n = blk.shape[0]
        ar = torch.arange(n, device=blk.device)
        keys.append(((o + ar)[:, None] * total + (o + ar)[None, :]).reshape(-1))
        vals.append(blk.reshape(-1))
    out = torch.full((total * total,), NEG_INF, dtype=blocks[0].dtype, device=blocks[0].device)
    return out.index_put((torch.cat(keys),), torch.cat(vals)).reshape(total, total)


def block_log_likelihood(maps: Sequence[CompositeMap], flat: Tensor, member_obs: Tensor, lengths: Tensor) -> Tensor:
    """(B,) log p(x_b | network b) of B different networks in one call: their block-diagonal
    union with sequence b's log-densities -inf outside block b (so only block b's paths
    count). member_obs (B, T, S) from :func:`member_log_obs`."""
    B = len(maps)
    if member_obs.shape[0] != B:
        raise ValueError(f"member_obs: {member_obs.shape[0]} sequences for {B} networks")
    dev = flat.device
    sizes = [cm.n_states for cm in maps]
    offsets = np.concatenate([[0], np.cumsum(sizes)]).tolist()
    total = int(offsets[-1])
    parts = [composite_log_params(cm, flat) for cm in maps]
    pairs = torch.cat([cm.structure.pairs + o for cm, o in zip(maps, offsets)])
    triples = torch.cat([cm.structure.triples + o for cm, o in zip(maps, offsets)])
    structure = PairStructure.build(total, pairs, triples)  # block order is sorted order
    if dev.type != "cpu":
        structure = structure.to(dev)
    params = HMM2Params(
        torch.cat([p.log_start for p in parts]),
        _block_dense([p.log_trans1 for p in parts], offsets, total),
        torch.cat([p.log_trans2 for p in parts]),
        torch.cat([p.log_end1 for p in parts]),
        _block_dense([p.log_end2 for p in parts], offsets, total),
        structure,
    )
    columns = torch.cat([cm.state_column for cm in maps]).to(dev)
    block = torch.repeat_interleave(torch.arange(B), torch.tensor(sizes)).to(dev)
    own = block[None, :] == torch.arange(B, device=dev)[:, None]  # (B, total)
    obs = member_obs.index_select(-1, columns)
    obs = torch.where(own[:, None, :], obs, torch.full_like(obs, NEG_INF))
    return log_likelihood(params, obs, lengths)


def frame_reference(segments: Sequence, n_frames: int, names: Sequence[str]) -> Tensor:
    """(n_frames,) long: the model number (in ``names``) of each frame's reference label; -1
    where no segment covers the frame or its label has no model."""
    index = {n: i for i, n in enumerate(names)}
    ref = torch.full((n_frames,), -1, dtype=torch.long)
    for s in segments:
        ref[max(int(s.start), 0) : min(int(s.end), n_frames)] = index.get(str(s.label), -1)
    return ref


class DiscriminativeRun(NamedTuple):
    """One training run: x (T, D); labels its reference label sequence; frame_ref (T,) long
    model numbers of the reference frame labels (-1: none), used by the boost."""

    x: Tensor
    labels: tuple[str, ...]
    frame_ref: Tensor


class ObjectiveTerms(NamedTuple):
    """Per-run terms (B,): numerator log p(x, reference) (the reference network plus the
    grammar's log-weight of the reference sequence), denominator log p(x | grammar) (boosted
    when boost > 0); n_frames (B,)."""

    numerator: Tensor
    denominator: Tensor
    n_frames: Tensor

    @property
    def mmi(self) -> Tensor:
        return self.numerator - self.denominator


class NetworkObjective:
    """The numerator and denominator networks of a set of runs over fixed members.

    models: name -> HMM2 (``end="exit"``), the members (their parameters are what the objective
    differentiates); grammar: the free grammar over them; runs: the runs whose numerator
    networks are compiled once here (structures are fixed: a zero stays a zero);
    batch_numerators: the numerators of a batch of runs in one call over their block-diagonal
    union (:func:`block_log_likelihood`: fewer calls, B times the work of each) instead of one
    call per run.
    """

    def __init__(
        self,
        models: Mapping[str, HMM2],
        grammar: Grammar,
        runs: Sequence[DiscriminativeRun],
        batch_numerators: bool = False,
    ) -> None:
        unknown = set(grammar.models) - set(models)
        if unknown:
            raise ValueError(f"grammar: uses {sorted(unknown)} without a model")
        self.layout = MemberLayout.of(models)
        den_net = compile_network(grammar, models)
        self.denominator = composite_map(den_net, models, self.layout)
        self.grammar = grammar
        self.batch_numerators = bool(batch_numerators)
        self._numerators: dict[tuple[str, ...], CompositeMap] = {}
        self._priors: dict[tuple[str, ...], float] = {}
        for run in runs:
            self.numerator_map(models, run.labels)

    def numerator_map(self, models: Mapping[str, HMM2], labels: Sequence[str]) -> CompositeMap:
        key = tuple(labels)
        if not key:
            raise ValueError("runs: a run has an empty label sequence")
        if key not in self._numerators:
            unknown = set(key) - set(self.layout.names)
            if unknown:
                raise ValueError(f"runs: labels {sorted(unknown)} have no model")
            prior = sequence_log_prob(self.grammar, key)
            if not np.isfinite(prior):
                raise ValueError(f"runs: the grammar cannot spell the label sequence {list(key)[:8]}...")
            net = compile_network(sequence_grammar(list(key)), models)
            self._numerators[key] = composite_map(net, models, self.layout)
            self._priors[key] = prior
        return self._numerators[key]

    def log_prior(self, labels: Sequence[str]) -> float:
        """log P(labels | grammar) of a compiled numerator."""
        return self._priors[tuple(labels)]

    def terms(
        self, models: Mapping[str, HMM2], runs: Sequence[DiscriminativeRun], boost: float = 0.0
    ) -> ObjectiveTerms:
        """The terms of ``runs``: the denominator batched over the runs, one numerator per run."""
        if not runs:
            raise ValueError("runs: no runs")
        if boost < 0:
            raise ValueError(f"boost: must be >= 0, got {boost}")
        flat = member_flat_log_params(models, self.layout)
        dev = flat.device
        lengths = torch.tensor([int(r.x.shape[0]) for r in runs], device=dev)
        T = int(lengths.max())
        D = int(runs[0].x.shape[-1])
        x = torch.zeros(len(runs), T, D, dtype=flat.dtype, device=dev)
        for b, r in enumerate(runs):
            x[b, : r.x.shape[0]] = r.x.to(device=dev, dtype=flat.dtype)
        obs = member_log_obs(models, self.layout, x)  # (B, T, S)
        maps = [self.numerator_map(models, r.labels) for r in runs]
        dm = self.denominator
        if self.batch_numerators:
            num = block_log_likelihood(maps, flat, obs, lengths)
            den_params = composite_log_params(dm, flat)
        else:
            den_params, *num_params = composite_log_params_many([dm, *maps], flat)
            num = torch.cat(
                [
                    log_likelihood(
                        p,
                        composite_log_obs(cm, obs[b : b + 1, : int(lengths[b])]),
                        lengths[b : b + 1],
                    )
                    for b, (cm, p) in enumerate(zip(maps, num_params))
                ]
            )
        prior = torch.tensor([self.log_prior(r.labels) for r in runs], dtype=num.dtype, device=dev)
        den_obs = composite_log_obs(dm, obs)
        if boost > 0:
            ref = torch.full((len(runs), T), -1, dtype=torch.long, device=dev)
            for b, r in enumerate(runs):
                ref[b, : r.x.shape[0]] = r.frame_ref.to(dev)
            wrong = (dm.state_model.to(dev)[None, None, :] != ref[:, :, None]) & (ref[:, :, None] >= 0)
            den_obs = den_obs + boost * wrong.to(den_obs.dtype)
        den = log_likelihood(den_params, den_obs, lengths)
        return ObjectiveTerms(num + prior, den, lengths.to(flat.dtype))
