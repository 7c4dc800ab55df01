"""Compile a grammar and trained feature models into one composite decoding HMM2.

Boundary definition (the paper: "the last state of one model is merged with the first state of
the next"; HTK-style exits). Let node ``p`` (an occurrence of model A in the grammar) be followed
by node ``q`` (model B) with edge probability ``w = follow[p, q]``; A and B are trained with
``end="exit"``. Composite states are the concatenated states of all nodes (a model that occurs
twice in the grammar gets two copies; they share one emission). Then, with ``o_p`` the first
composite state of node p:

* inside a node: ``trans2[o+i, o+j, o+k] = trans2_A[i, j, k]``, ``trans1[o+j, o+k] = trans1_A[j, k]``;
* leaving A from its pair (i, j) into B's entry state s:
  ``trans2[o_p+i, o_p+j, o_q+s] = exit2_A[i, j] * w * start_B[s]``;
* the step after entering B from any state x of the previous node uses B's *first-step*
  transitions (a model entered behaves as at its start):
  ``trans2[x, o_q+s, o_q+k] = trans1_B[s, k]``;
* a one-frame visit of B (B left right after entering it): ``trans2[x, o_q+s, o_r+s'] =
  exit1_B[s] * follow[q, r] * start_C[s']`` (likewise ``trans1`` at the first frame);
* start: ``start[o_p+s] = initial[p] * start_A[s]``; end: ``exit2[o_p+i, o_p+j] = exit2_A[i, j] *
  final[p]``, ``exit2[x, o_p+s] = exit1_A[s] * final[p]``, ``exit1[o_p+j] = exit1_A[j] * final[p]``.

* an in-place switch (``switches[(A, B)] = s``, B with A's states): at an edge p -> q, A's moves
  ``(i, j) -> k`` go on inside p with ``1 - s`` and land in q's state k with ``s``:
  ``trans2[o_p+i, o_p+j, o_q+k] = s * trans2_A[i, j, k]``, after which B goes on from the pair
  ``(j, k)``: ``trans2[o_p+j, o_q+k, o_q+l] = trans2_B[j, k, l]`` (its exits likewise).

Every row then sums to 1 (with the exits), so the composite is a proper HMM2 (``end="exit"``),
stored sparse: cost grows with the allowed triples, never N^3. Insertion control for decoding
(HTK's word insertion penalty and grammar scale): every entry into node q is multiplied by
``exp(entry_penalty[model(q)]) * w ** (grammar_scale - 1)``; these decoding weights are
unnormalised on purpose and only used by :mod:`~hmm2torch.recognition.decode` (the HMM2 itself
keeps the probabilities). Every composite entry remembers which member parameters it came
from (``routes``), so embedded training can hand the expected counts back to the members.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from ..emissions import Emission, EmissionScores
from ..inference import HMM2Params
from ..io_utils import short_repr
from ..model import HMM2
from .grammar import Grammar

__all__ = ["ConcatEmission", "Network", "Routes", "compile_network", "member_params"]

# target kinds of a route (which member statistic a composite entry's count belongs to)
START, TRANS1, TRANS2, END1, END2 = 0, 1, 2, 3, 4


class ConcatEmission(Emission):
    """Emissions of several member models concatenated along the state axis.

    members: the distinct member emissions; index (N,) long: composite state -> position in the
    concatenation of all member states. ``log_prob(x (..., D)) -> (..., N)``.
    """

    def __init__(self, members: Sequence[Emission], index: Tensor) -> None:
        super().__init__()
        if not members:
            raise ValueError("members: no member emissions")
        dims = {m.n_features for m in members}
        if len(dims) != 1:
            raise ValueError(f"members: the member emissions have different dimensions {sorted(dims)}")
        dts = {m.dtype for m in members}
        if len(dts) != 1:
            raise ValueError(f"members: the member emissions have different dtypes {dts}")
        self.members = nn.ModuleList(members)
        self.n_features = dims.pop()
        self._dtype = dts.pop()
        self.n_states = int(index.shape[0])
        self.register_buffer("index", index.long().clone())

    @property
    def dtype(self) -> torch.dtype:
        return self._dtype

    def log_prob(self, x: Tensor) -> Tensor:
        lp = torch.cat([m.log_prob(x) for m in self.members], -1)
        return lp.index_select(-1, self.index.to(lp.device))

    def score_missing(self, x: Tensor) -> EmissionScores:
        """Every member's densities with missing readings (NaN) marginalised (``score_missing``)."""
        lp = torch.cat([m.score_missing(x).log_prob for m in self.members], -1)
        return EmissionScores(lp.index_select(-1, self.index.to(lp.device)))


@dataclass
class Routes:
    """Provenance of composite entries: entry ``c`` adds ``value[c]`` to composite entry
    ``comp[c]`` and its expected count goes to up to two member statistics
    ``(kind, model, flat index)`` (model -1: none)."""

    comp: np.ndarray  # (C,) composite flat index (triple key / pair key / state)
    value: np.ndarray  # (C,)
    kind: np.ndarray  # (C, 2)
    model: np.ndarray  # (C, 2)
    index: np.ndarray  # (C, 2)


@dataclass
class Network:
    """A compiled recognition network.

    model: the composite HMM2 (``end="exit"``, sparse); grammar; labels: member model names
    (``model_of_state`` indexes them); node_of_state, model_of_state, local_state (N,) long;
    node_start (P+1,) first composite state of each node; decode_params: HMM2Params with the
    insertion penalties applied; internal_pair (P_pairs,) bool: the chart pair stays inside one
    node occurrence (False: it enters a node); routes: provenance for embedded training.
    """

    model: HMM2
    grammar: Grammar
    labels: tuple[str, ...]
    node_of_state: Tensor
    model_of_state: Tensor
    local_state: Tensor
    node_start: Tensor
    decode_params: HMM2Params
    entry_pair: Tensor
    routes: dict[str, Routes]
    member_sizes: tuple[int, ...]

    @property
    def n_states(self) -> int:
        return self.model.n_states

    @property
    def n_triples(self) -> int:
        return self.model.structure.n_triples

    def state_names(self) -> list[str]:
        """'<model>#<node>.<state>' for every composite state."""
        return [
            f"{self.labels[m]}#{n}.{s}"
            for m, n, s in zip(self.model_of_state.tolist(), self.node_of_state.tolist(), self.local_state.tolist())
        ]

    def to(self, device) -> "Network":
        self.model.to(device)
        p = self.decode_params
        self.decode_params = HMM2Params(
            p.log_start.to(device),
            p.log_trans1.to(device),
            p.log_trans2.to(device),
            p.log_end1.to(device),
            p.log_end2.to(device),
            p.structure.to(device),
        )
        self.entry_pair = self.entry_pair.to(device)
        return self


def member_params(model: HMM2) -> dict[str, np.ndarray]:
    """float64 numpy views of a member model: start (n,), trans1 (n, n), triples (K, 3),
    trans2 values (K,), exit1 (n,), exit2 (n, n) (zeros unless ``end="exit"``)."""
    with torch.no_grad():
        p = model.log_params()
        v2 = torch.exp(p.log_trans2).double().cpu().numpy()
        keep = v2 > 0
        out = {
            "start": torch.exp(p.log_start).double().cpu().numpy(),
            "trans1": torch.exp(p.log_trans1).double().cpu().numpy(),
            "triples": p.structure.triples.cpu().numpy()[keep],
            "trans2": v2[keep],
        }
        n = model.n_states
        if model.end == "exit":
            out["exit1"] = torch.exp(p.log_end1).double().cpu().numpy()
            e2 = torch.exp(p.log_end2).double().cpu().numpy()
            out["exit2"] = np.where(np.isfinite(e2), e2, 0.0)
        else:
            out["exit1"], out["exit2"] = np.zeros(n), np.zeros((n, n))
    return out


class _Acc:
    """Collects route entries of one composite table."""

    def __init__(self) -> None:
        self.parts: list[tuple] = []

    def add(self, comp, value, bonus, t1, t2=(-1, -1, None)) -> None:
        comp = np.asarray(comp, dtype=np.int64).reshape(-1)
        value = np.broadcast_to(np.asarray(value, dtype=np.float64), comp.shape)
        keep = value > 0
        if not keep.any():
            return
        C = int(keep.sum())

        def target(t):
            kind, model, idx = t
            idx = (
                np.zeros(comp.shape, np.int64)
                if idx is None
                else np.broadcast_to(np.asarray(idx, np.int64), comp.shape)
            )
            return np.full(C, kind), np.full(C, model), idx[keep]

        k1, m1, i1 = target(t1)
        k2, m2, i2 = target(t2)
        self.parts.append(
            (
                comp[keep],
                value[keep],
                np.broadcast_to(np.asarray(bonus, np.float64), comp.shape)[keep],
                np.stack([k1, k2], 1),
                np.stack([m1, m2], 1),
                np.stack([i1, i2], 1),
            )
        )

    def finish(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, Routes]:
        """(unique composite keys, summed values, summed decoding values, routes)."""
        if not self.parts:
            e = np.zeros(0, np.int64)
            return (
                e,
                np.zeros(0),
                np.zeros(0),
                Routes(
                    e, np.zeros(0), np.zeros((0, 2), np.int64), np.zeros((0, 2), np.int64), np.zeros((0, 2), np.int64)
                ),
            )
        comp, val, bonus, kind, model, idx = (np.concatenate(x) for x in zip(*self.parts))
        keys, inv = np.unique(comp, return_inverse=True)
        tot = np.bincount(inv, weights=val, minlength=keys.shape[0])
        with np.errstate(over="ignore", invalid="ignore"):
            dec = np.bincount(inv, weights=val * np.exp(bonus), minlength=keys.shape[0])
        if not np.isfinite(dec).all():
            raise ValueError("entry_penalty, grammar_scale: the decoding weights overflow (use smaller log-weights)")
        return keys, tot, dec, Routes(comp, val, kind, model, idx)


MAX_GRAMMAR_SCALE = 1e6
"""Largest grammar scale accepted (a factor on log edge probabilities)."""

MAX_LOG_WEIGHT = 700.0
"""Largest entry penalty (a log-weight: ``exp`` of a larger one overflows); any finite negative
one is accepted (a very negative one all but forbids entering the model)."""


def _log_weight(v: Any, key: str) -> float:
    """``v`` as a float when it is a finite real number <= :data:`MAX_LOG_WEIGHT`, else a
    ``ValueError`` naming ``key``."""
    ok = isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))
    try:
        f = float(v) if ok else math.nan
    except OverflowError:
        f = math.inf
    if not (math.isfinite(f) and f <= MAX_LOG_WEIGHT):
        raise ValueError(f"{key}: expected a finite number <= {MAX_LOG_WEIGHT:g}, got {short_repr(v)}")
    return f


def _penalty_vector(labels: Sequence[str], entry_penalty: float | Mapping[str, float] | None) -> np.ndarray:
    if entry_penalty is None:
        return np.zeros(len(labels))
    if not isinstance(entry_penalty, Mapping):
        return np.full(len(labels), _log_weight(entry_penalty, "entry_penalty"))
    unknown = set(entry_penalty) - set(labels) - {"default"}
    if unknown:
        raise ValueError(f"entry_penalty: unknown models {sorted(map(str, unknown))} (models: {list(labels)})")
    out = {k: _log_weight(v, f"entry_penalty[{k!r}]") for k, v in entry_penalty.items()}
    base = out.get("default", 0.0)
    return np.array([out.get(lab, base) for lab in labels])


def _switch_table(
    labels: Sequence[str], models: Mapping[str, HMM2], switches: Mapping[tuple[str, str], float] | None
) -> dict[tuple[int, int], float]:
    """``switches`` as (member index, member index) -> probability, checked."""
    if switches is None:
        return {}
    if not isinstance(switches, Mapping):
        raise ValueError(
            f"switches: expected a mapping (from model, to model) -> probability, got {short_repr(switches)}"
        )
    index = {n: i for i, n in enumerate(labels)}
    out: dict[tuple[int, int], float] = {}
    for key, prob in switches.items():
        if not (isinstance(key, tuple) and len(key) == 2):
            raise ValueError(f"switches: keys are (from model, to model) pairs, got {short_repr(key)}")
        a, b = key
        if a not in index or b not in index:
            continue  # a pair the grammar does not use
        ok = isinstance(prob, (int, float, np.floating)) and not isinstance(prob, (bool, np.bool_))
        if not (ok and 0.0 <= float(prob) < 1.0):
            raise ValueError(f"switches[{key!r}]: expected a probability in [0, 1), got {short_repr(prob)}")
        if models[a].n_states != models[b].n_states:
            raise ValueError(
                f"switches[{key!r}]: the models have {models[a].n_states} and {models[b].n_states} states; "
                "a switch keeps the state, so both need the same states"
            )
        if float(prob) > 0:
            out[(index[a], index[b])] = float(prob)
    return out


def compile_network(
    grammar: Grammar,
    models: Mapping[str, HMM2],
    entry_penalty: float | Mapping[str, float] | None = 0.0,
    grammar_scale: float = 1.0,
    switches: Mapping[tuple[str, str], float] | None = None,
) -> Network:
    """Compile ``grammar`` over trained ``models`` (name -> HMM2 with ``end="exit"``).

    entry_penalty: log-weight added at every entry into a model (a number, or name -> number
    with an optional 'default'); negative values discourage insertions. grammar_scale scales
    the log edge probabilities in decoding. See the module docstring for the boundary rule.

    switches: ``(A, B) -> s``, in-place switches between two models with the same states (B a
    copy of A with another emission, e.g. a place and the same place with a sensor broken): at
    every grammar edge from an occurrence of A to one of B, each move of A, ``(i, j) -> k``,
    goes on inside A with probability ``1 - s`` (summed over its switch edges) and lands in B's
    state k with probability ``s`` (an entry into B: its entry penalty applies); the frame
    after, B goes on from the pair ``(j, k)`` with its own second-order step (or exit). The
    ordinary edge (A's exit into B's first states) stays. A move of A from a last state into
    a first state of B would be both; such a pair is refused.
    """
    missing = [n for n in grammar.models if n not in models]
    if missing:
        raise ValueError(f"models: no model for {missing} used by the grammar")
    for name in grammar.models:
        m = models[name]
        if not isinstance(m, HMM2):
            raise ValueError(f"models: {name!r} is not an HMM2")
        if m.end != "exit":
            raise ValueError(f"models: {name!r} has end={m.end!r}; composite networks need end='exit' models")
    scale_ok = isinstance(grammar_scale, (int, float)) and not isinstance(grammar_scale, bool)
    try:
        scale_ok = scale_ok and math.isfinite(grammar_scale) and 0 < grammar_scale <= MAX_GRAMMAR_SCALE
    except OverflowError:  # an int beyond float
        scale_ok = False
    if not scale_ok:
        raise ValueError(
            f"grammar_scale: must be > 0 and finite (a number <= {MAX_GRAMMAR_SCALE:g}), got {short_repr(grammar_scale)}"
        )
    labels = tuple(grammar.models)
    lab_index = {n: i for i, n in enumerate(labels)}
    pen = _penalty_vector(labels, entry_penalty)
    mp = [member_params(models[n]) for n in labels]
    sizes = [models[n].n_states for n in labels]
    P = grammar.n_nodes
    node_model = np.array([lab_index[n] for n in grammar.names])
    node_size = np.array([sizes[m] for m in node_model])
    off = np.concatenate([[0], np.cumsum(node_size)])
    N = int(off[-1])

    def bonus(q: int, w: float) -> float:
        return pen[node_model[q]] + (grammar_scale - 1.0) * (np.log(w) if w > 0 else 0.0)

    # per-model derived sets
    S = [np.flatnonzero(p["start"] > 0) for p in mp]  # entry states
    EX = [np.argwhere(p["exit2"] > 0) for p in mp]  # exit pairs (i, j)
    J = [np.union1d(np.flatnonzero((p["exit2"] > 0).any(0)), np.flatnonzero(p["exit1"] > 0)) for p in mp]
    succ = [np.flatnonzero(grammar.follow[p] > 0) for p in range(P)]
    for p in range(P):
        if grammar.follow[p, p] > 0:
            A = mp[node_model[p]]
            moves = (A["trans1"] > 0).copy()
            moves[A["triples"][:, 1], A["triples"][:, 2]] = True
            if moves[np.ix_(J[node_model[p]], S[node_model[p]])].any():
                raise ValueError(
                    f"grammar: node {p} ({grammar.names[p]!r}) follows itself, and its model can move "
                    "from a last state to a first state internally, so a re-entry cannot be told from "
                    "staying; give that model more states or avoid the self-loop in the grammar"
                )
    pred = [np.flatnonzero(grammar.follow[:, q] > 0) for q in range(P)]
    sw = _switch_table(labels, models, switches)
    sw_succ = [
        [(int(q), sw[(node_model[p], node_model[q])]) for q in succ[p] if (node_model[p], node_model[q]) in sw]
        for p in range(P)
    ]
    stay = np.array([1.0 - sum(v for _, v in sw_succ[p]) for p in range(P)])
    for p in range(P):
        if stay[p] <= 0.0:
            raise ValueError(
                f"switches: the switch probabilities out of node {p} ({grammar.names[p]!r}) sum to {1 - stay[p]:g} (>= 1)"
            )
    cross: list[tuple[int, int, np.ndarray, np.ndarray]] = []  # (p, q, j, k): the pairs (o_p + j, o_q + k)

    tri, pair2, st1, t1, start = _Acc(), _Acc(), _Acc(), _Acc(), _Acc()  # trans2, exit2, exit1, trans1, start
    key3 = lambda a, b, c: (np.asarray(a) * N + np.asarray(b)) * N + np.asarray(c)  # noqa: E731
    key2 = lambda a, b: np.asarray(a) * N + np.asarray(b)  # noqa: E731
    for p in range(P):
        m, o, A = node_model[p], off[p], mp[node_model[p]]
        n = sizes[m]
        fin = grammar.final[p]
        # inside the node: the triples whose first pair is a move of the model (the others, on
        # pairs the model never visits, would collide with a self-loop's re-entry pairs)
        tr = A["triples"]
        moves = A["trans1"] > 0
        moves[tr[:, 1], tr[:, 2]] |= A["trans2"] > 0
        kept = moves[tr[:, 0], tr[:, 1]]
        tr = tr[kept]
        tri.add(
            key3(o + tr[:, 0], o + tr[:, 1], o + tr[:, 2]),
            A["trans2"][kept] * stay[p],
            0.0,
            (TRANS2, m, (tr[:, 0] * n + tr[:, 1]) * n + tr[:, 2]),
        )
        jj, kk = np.nonzero(A["trans1"] > 0)
        t1.add(key2(o + jj, o + kk), A["trans1"][jj, kk] * stay[p], 0.0, (TRANS1, m, jj * n + kk))
        for q, sq in sw_succ[p]:  # in-place switches: A's moves landing in B's same state
            oq, pq = off[q], pen[node_model[q]]
            tri.add(
                key3(o + tr[:, 0], o + tr[:, 1], oq + tr[:, 2]),
                A["trans2"][kept] * sq,
                pq,
                (TRANS2, m, (tr[:, 0] * n + tr[:, 1]) * n + tr[:, 2]),
            )
            t1.add(key2(o + jj, oq + kk), A["trans1"][jj, kk] * sq, pq, (TRANS1, m, jj * n + kk))
            jk = np.unique(np.concatenate([tr[:, 1:], np.stack([jj, kk], 1)]), axis=0)
            cross.append((p, q, jk[:, 0], jk[:, 1]))
        s = S[m]
        start.add(o + s, grammar.initial[p] * A["start"][s], pen[m], (START, m, s))
        ex = EX[m]
        if fin > 0:
            pair2.add(
                key2(o + ex[:, 0], o + ex[:, 1]),
                A["exit2"][ex[:, 0], ex[:, 1]] * fin,
                0.0,
                (END2, m, ex[:, 0] * n + ex[:, 1]),
            )
            jall = np.arange(n)
            st1.add(o + jall, A["exit1"] * fin, 0.0, (END1, m, jall))
        # leaving p into q
        for q in succ[p]:
            w = grammar.follow[p, q]
            mb, ob, B = node_model[q], off[q], mp[node_model[q]]
            sb = S[mb]
            b = bonus(q, w)
            if ex.shape[0]:
                ii = np.repeat(ex[:, 0], len(sb))
                jj2 = np.repeat(ex[:, 1], len(sb))
                ss = np.tile(sb, ex.shape[0])
                tri.add(
                    key3(o + ii, o + jj2, ob + ss),
                    A["exit2"][ii, jj2] * w * B["start"][ss],
                    b,
                    (END2, m, ii * n + jj2),
                    (START, mb, ss),
                )
            j1 = np.flatnonzero(A["exit1"] > 0)
            if j1.size:  # the first frame of the run is a one-frame visit of p
                jr, sr = np.repeat(j1, len(sb)), np.tile(sb, len(j1))
                t1.add(key2(o + jr, ob + sr), A["exit1"][jr] * w * B["start"][sr], b, (END1, m, jr), (START, mb, sr))
        # the pairs entering p: (x, o + s), x a last state of a predecessor
        xs = np.concatenate([off[r] + J[node_model[r]] for r in pred[p]]) if len(pred[p]) else np.zeros(0, np.int64)
        if xs.size and s.size:
            X, Sx = np.repeat(xs, len(s)), np.tile(s, len(xs))
            # first step inside p
            for si in s:
                ks = np.flatnonzero(A["trans1"][si] > 0)
                xi = xs
                Xk, Kk = np.repeat(xi, len(ks)), np.tile(ks, len(xi))
                tri.add(key3(Xk, o + si, o + Kk), A["trans1"][si, Kk] * stay[p], 0.0, (TRANS1, m, si * n + Kk))
                for q, sq in sw_succ[p]:
                    tri.add(
                        key3(Xk, o + si, off[q] + Kk),
                        A["trans1"][si, Kk] * sq,
                        pen[node_model[q]],
                        (TRANS1, m, si * n + Kk),
                    )
            # one-frame visits of p
            for q in succ[p]:
                w = grammar.follow[p, q]
                mb, ob, B = node_model[q], off[q], mp[node_model[q]]
                sb = S[mb]
                e1 = A["exit1"][Sx]
                if not (e1 > 0).any():
                    continue
                X2, S2, SB = np.repeat(X, len(sb)), np.repeat(Sx, len(sb)), np.tile(sb, len(X))
                tri.add(
                    key3(X2, o + S2, ob + SB),
                    A["exit1"][S2] * w * B["start"][SB],
                    bonus(q, w),
                    (END1, m, S2),
                    (START, mb, SB),
                )
            if fin > 0:
                pair2.add(key2(X, o + Sx), A["exit1"][Sx] * fin, 0.0, (END1, m, Sx))

    # the pairs entered by a switch, (o_p + j, o_q + k): B's own step out of (j, k), or its exit
    for p, q, jc, kc in cross:
        m, mb = node_model[p], node_model[q]
        o, oq, B, nb = off[p], off[q], mp[node_model[q]], sizes[node_model[q]]
        clash = np.isin(jc, J[m]) & np.isin(kc, S[mb])
        if clash.any():
            raise ValueError(
                f"switches: ({labels[m]!r}, {labels[mb]!r}): the move {int(jc[clash][0])} -> {int(kc[clash][0])} "
                f"goes from a last state of {labels[m]!r} into a first state of {labels[mb]!r}, which is also "
                "the ordinary entry; such a switch cannot be told from it"
            )
        trb = B["triples"]
        for j, k in zip(jc.tolist(), kc.tolist()):
            rows = np.flatnonzero((trb[:, 0] == j) & (trb[:, 1] == k))
            e2 = B["exit2"][j, k]
            if rows.size == 0 and e2 <= 0:
                raise ValueError(
                    f"switches: ({labels[m]!r}, {labels[mb]!r}): {labels[mb]!r} has no step out of the pair "
                    f"({j}, {k}) that {labels[m]!r} moves through"
                )
            ls = trb[rows, 2]
            idx = (j * nb + k) * nb + ls
            tri.add(key3(o + j, oq + k, oq + ls), B["trans2"][rows] * stay[q], 0.0, (TRANS2, mb, idx))
            for r, sr in sw_succ[q]:
                tri.add(key3(o + j, oq + k, off[r] + ls), B["trans2"][rows] * sr, pen[node_model[r]], (TRANS2, mb, idx))
            if e2 <= 0:
                continue
            for r in succ[q]:
                w = grammar.follow[q, r]
                C = mp[node_model[r]]
                sc = S[node_model[r]]
                tri.add(
                    key3(o + j, oq + k, off[r] + sc),
                    e2 * w * C["start"][sc],
                    bonus(r, w),
                    (END2, mb, j * nb + k),
                    (START, node_model[r], sc),
                )
            if grammar.final[q] > 0:
                pair2.add(key2(o + j, oq + k), e2 * grammar.final[q], 0.0, (END2, mb, j * nb + k))

    k3, v3, d3, r3 = tri.finish()
    k2, v2, _, r2 = pair2.finish()
    k1, v1, _, r1 = st1.finish()
    kt, vt, dt1, rt = t1.finish()
    ks, vs, ds, rs = start.finish()
    start_p = np.zeros(N)
    start_p[ks] = vs
    start_d = np.zeros(N)
    start_d[ks] = ds
    trans1 = np.zeros(N * N)
    trans1[kt] = vt
    trans1_d = np.zeros(N * N)
    trans1_d[kt] = dt1
    exit2 = np.zeros(N * N)
    exit2[k2] = v2
    exit1 = np.zeros(N)
    exit1[k1] = v1
    triples = np.stack([k3 // (N * N), (k3 // N) % N, k3 % N], 1)

    # the composite emission
    member_off = np.concatenate([[0], np.cumsum(sizes)])
    state_model = np.repeat(node_model, node_size)
    state_local = np.concatenate([np.arange(k) for k in node_size])
    state_node = np.repeat(np.arange(P), node_size)
    em_index = torch.as_tensor(member_off[state_model] + state_local, dtype=torch.long)
    emission = ConcatEmission([models[n].emission for n in labels], em_index)
    model = HMM2.from_params(
        torch.from_numpy(start_p),
        torch.from_numpy(trans1.reshape(N, N)),
        (torch.from_numpy(triples), torch.from_numpy(v3)),
        emission,
        end="exit",
        exit1=torch.from_numpy(exit1),
        exit2=torch.from_numpy(exit2.reshape(N, N)),
        sparse=True,
    )
    s = model.structure
    dt = model.dtype
    # decoding parameters on the model's triples (it may have dropped unreachable ones)
    mkey = ((s.triples[:, 0] * N + s.triples[:, 1]) * N + s.triples[:, 2]).numpy()
    pos = np.searchsorted(k3, mkey)
    with np.errstate(divide="ignore"):
        log_t2 = np.log(d3[pos])
        base = model.log_params()
        dec = HMM2Params(
            torch.from_numpy(np.log(start_d)).to(dt),
            torch.from_numpy(np.log(trans1_d.reshape(N, N))).to(dt),
            torch.from_numpy(log_t2).to(dt),
            base.log_end1.detach(),
            base.log_end2.detach(),
            s,
        )
    pn = torch.as_tensor(state_node)[s.pairs]
    entry = pn[:, 0] != pn[:, 1]
    # a self-edge p -> p re-enters the node: the pair (last, first) is no internal move
    internal = torch.zeros(s.n_pairs, dtype=torch.bool)
    same = ~entry
    if bool(same.any()):
        pi, pj = s.pairs[same, 0].numpy(), s.pairs[same, 1].numpy()
        mm = state_model[pi]
        li, lj = state_local[pi], state_local[pj]
        ok = np.zeros(len(pi), bool)
        for m in np.unique(mm):
            sel = mm == m
            A = mp[m]
            moves = (A["trans1"] > 0).copy()
            moves[A["triples"][:, 1], A["triples"][:, 2]] = True
            ok[sel] = moves[li[sel], lj[sel]]
        internal[same] = torch.from_numpy(ok)
    entry = ~internal
    return Network(
        model=model,
        grammar=grammar,
        labels=labels,
        node_of_state=torch.as_tensor(state_node),
        model_of_state=torch.as_tensor(state_model),
        local_state=torch.as_tensor(state_local),
        node_start=torch.as_tensor(off),
        decode_params=dec,
        entry_pair=entry,
        routes={"trans2": r3, "exit2": r2, "exit1": r1, "trans1": rt, "start": rs},
        member_sizes=tuple(sizes),
    )
