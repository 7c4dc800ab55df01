"""The second-order HMM: parameters, construction from probabilities, and the bridge from
a batch of sequences to the pure inference functions."""

from __future__ import annotations


from typing import Any, Sequence

import numpy as np
import torch
from torch import nn

from . import inference, kernels
from .emissions import Emission
from .emissions.missing import check_sequences_missing
from .inference import ExpectedCounts, HMM2Params, Posteriors, TransitionProbs, ViterbiResult
from .io_utils import finite_real, short_repr
from .semiring import finite_or_zero
from .structure import PairStructure
from .topology import Topology
from .validation import as_tensor, check_finite

END_MODES = ("free", "final", "exit")
NEG_INF = float("-inf")
_LOGIT_MIN = -1e4  # log(0) of an allowed entry is stored as this (exp underflows to 0)


def _log_or_min(p: torch.Tensor) -> torch.Tensor:
    return torch.log(p).clamp(min=_LOGIT_MIN)


def _check_log_obs(log_obs: torch.Tensor, x: torch.Tensor, lengths: torch.Tensor) -> None:
    """Emission log-densities of finite frames must be finite or -inf, and not -inf for every
    state (that is an overflow of the density, e.g. frames in raw units far from every mean)."""
    if kernels.HAVE_NUMBA and log_obs.device.type == "cpu":  # one pass, no temporaries
        lo = log_obs.detach()
        b, t = kernels.first_bad_frame(lo.numpy() if lo.is_contiguous() else lo.contiguous().numpy(), lengths.numpy())
        found = b >= 0
    else:
        T = log_obs.shape[1]
        valid = torch.arange(T, device=log_obs.device)[None, :] < lengths[:, None]
        bad = (torch.isnan(log_obs) | (log_obs == float("inf"))).any(-1) | (log_obs == float("-inf")).all(-1)
        bad &= valid
        found = bool(bad.any())
        if found:
            b, t = bad.nonzero()[0].tolist()
    if found:
        scale = float(x[b, t].abs().max())
        raise ValueError(
            f"x: the emission log-densities overflow at sequence {b}, frame {t} "
            f"(largest |x| there {scale:.3g}; every state scores "
            f"{log_obs[b, t].tolist()[:4]}...): rescale the features (for example "
            "standardise them) or use float64"
        )


class HMM2(nn.Module):
    """Second-order HMM with ``N`` states.

    a[i, j, k] = P(q_t = k | q_{t-1} = j, q_{t-2} = i) for t >= 3, first-step transitions
    ``trans1[j, k] = P(q_2 = k | q_1 = j)`` and start probabilities ``start[i] = P(q_1 = i)``
    (1-based times, as in the paper), stored as masked logits so that structural zeros stay
    exactly zero. ``end`` chooses how a sequence ends: ``"free"`` (any last state),
    ``"final"`` (the last state must be final) or ``"exit"`` (learned exit probabilities
    ``exit2[i, j] = P(end | q_{T-1} = i, q_T = j)``, ``exit1[j] = P(end | q_1 = j)``; allowed
    only out of final states). ``sparse`` stores only the reachable pairs and allowed triples
    (default: when fewer than half of the N^3 triples are allowed).
    """

    def __init__(
        self,
        n_states: int,
        emission: Emission,
        topology: str | Topology = "ergodic",
        skip: bool = False,
        end: str = "free",
        sparse: bool | None = None,
        triples: torch.Tensor | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(emission, Emission):
            raise ValueError(f"emission: expected an hmm2torch Emission, got {type(emission).__name__}")
        if emission.n_states != n_states:
            raise ValueError(f"emission: has {emission.n_states} states, the model {n_states}")
        if end not in END_MODES:
            raise ValueError(f"end: unknown {short_repr(end)} (use one of {END_MODES})")
        topo = Topology.resolve(topology, n_states, skip=skip)
        N = n_states
        self.n_states = N
        self.end = end
        self.emission = emission
        if triples is None:
            if topo.trans2_mask is None:
                raise ValueError("topology: trans2_mask is None, so give the allowed triples")
            triples = topo.trans2_mask.nonzero()
        triples = torch.as_tensor(triples).long().reshape(-1, 3)
        if sparse is None:
            sparse = triples.shape[0] < 0.5 * N**3
        if sparse:
            structure = PairStructure.reachable(topo.start_mask, topo.trans1_mask, triples, N)
            trans2_mask = torch.ones(structure.n_triples, dtype=torch.bool)
        else:
            structure = PairStructure.dense_structure(N)
            trans2_mask = torch.zeros(N**3, dtype=torch.bool)
            trans2_mask[(triples[:, 0] * N + triples[:, 1]) * N + triples[:, 2]] = True
        self.structure = structure
        self._structures: dict[str, PairStructure] = {}
        final_mask = topo.final_mask.clone()
        self._check_paths(topo.start_mask, topo.trans1_mask, final_mask, structure, end)
        first = next(iter(emission.parameters()), None)
        dt = emission.dtype
        dev = first.device if first is not None else None
        kw = dict(dtype=dt, device=dev)
        self.register_buffer("start_mask", topo.start_mask.clone().to(dev))
        self.register_buffer("trans1_mask", topo.trans1_mask.clone().to(dev))
        self.register_buffer("trans2_mask", trans2_mask.to(dev))
        self.register_buffer("final_mask", final_mask.to(dev))
        if end == "exit":  # exits are allowed out of final states (structural zeros elsewhere)
            self.register_buffer("exit1_mask", final_mask.clone().to(dev))
            self.register_buffer("exit2_mask", final_mask[structure.pairs[:, 1]].to(dev))
        self.start_logits = nn.Parameter(torch.zeros(N, **kw))
        self.trans1_logits = nn.Parameter(torch.zeros(N, N, **kw))
        self.trans2_logits = nn.Parameter(torch.zeros(structure.n_triples, **kw))
        if end == "exit":
            self.exit1_logits = nn.Parameter(torch.zeros(N, **kw))
            self.exit2_logits = nn.Parameter(torch.zeros(structure.n_pairs, **kw))

    # ------------------------------------------------------------------ checks
    @staticmethod
    def _check_paths(start_mask, trans1_mask, final_mask, structure: PairStructure, end: str) -> None:
        if not bool(start_mask.any()):
            raise ValueError("topology: the start mask forbids every state, so every path")
        if end == "free":
            return
        if not bool(final_mask.any()):
            raise ValueError(f"topology: no final state, so every path is forbidden with end='{end}'")
        one_frame = bool((start_mask & final_mask).any())
        longer = structure.n_pairs > 0 and bool(final_mask[structure.pairs[:, 1]].any())
        if not (one_frame or longer):
            raise ValueError(
                f"topology: no final state can be reached from the start, so every path is forbidden with end='{end}'"
            )

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_params(
        cls,
        start_probs,
        trans1,
        trans2,
        emission: Emission,
        end: str = "free",
        exit1=None,
        exit2=None,
        final_states: Sequence[int] | None = None,
        sparse: bool | None = None,
        atol: float = 1e-4,
    ) -> "HMM2":
        """Build a model from probability arrays (validated).

        start_probs (N,); trans1 (N, N); trans2 (N, N, N), or a pair ``(triples (K, 3),
        values (K,))`` for a sparse model. Zeros become structural zeros. With ``end="final"``
        the final states are ``final_states`` (default: the last state); with ``end="exit"``
        give ``exit1 (N,)`` and ``exit2 (N, N)``: then each row of ``trans1`` / ``trans2`` plus
        its exit probability sums to 1. Rows of ``trans2`` for pairs that cannot occur may be
        all zero.
        """
        if end not in END_MODES:
            raise ValueError(f"end: unknown {short_repr(end)} (use one of {END_MODES})")
        if not (finite_real(atol) and atol >= 0):
            raise ValueError(f"atol: expected a finite number >= 0, got {short_repr(atol)}")
        if final_states is not None and not isinstance(final_states, (list, tuple, range, torch.Tensor, np.ndarray)):
            raise ValueError(f"final_states: expected a list of state numbers, got {short_repr(final_states)}")
        start = as_tensor(start_probs, "start_probs", dtype=torch.float64)
        if start.dim() != 1 or start.shape[0] == 0:
            raise ValueError(f"start_probs: expected shape (N,), got {tuple(start.shape)}")
        N = start.shape[0]
        t1 = as_tensor(trans1, "trans1", dtype=torch.float64)
        if tuple(t1.shape) != (N, N):
            raise ValueError(f"trans1: expected shape {(N, N)}, got {tuple(t1.shape)}")
        if isinstance(trans2, (tuple, list)) and len(trans2) == 2 and not isinstance(trans2[0], (float, int)):
            triples = as_tensor(trans2[0], "trans2 triples").long()
            values = as_tensor(trans2[1], "trans2 values", dtype=torch.float64)
            if triples.dim() != 2 or triples.shape[1] != 3 or values.shape != (triples.shape[0],):
                raise ValueError(
                    "trans2: a sparse trans2 is (triples (K, 3), values (K,)), got "
                    f"{tuple(triples.shape)} and {tuple(values.shape)}"
                )
            if bool(((triples < 0) | (triples >= N)).any()):
                raise ValueError(f"trans2: triple indices must lie in [0, {N})")
            if torch.unique(triples, dim=0).shape[0] != triples.shape[0]:
                raise ValueError("trans2: a triple (i, j, k) is given more than once")
            t2_dense = None
        else:
            t2_dense = as_tensor(trans2, "trans2", dtype=torch.float64)
            if tuple(t2_dense.shape) != (N, N, N):
                raise ValueError(f"trans2: expected shape {(N, N, N)}, got {tuple(t2_dense.shape)}")
            check_finite(t2_dense, "trans2")
            if bool((t2_dense < 0).any()):
                raise ValueError("trans2: probabilities must be >= 0")
            triples = (t2_dense > 0).nonzero()
            values = t2_dense[triples[:, 0], triples[:, 1], triples[:, 2]]
        if getattr(emission, "n_states", None) != N:
            raise ValueError(f"emission: has {getattr(emission, 'n_states', None)} states, start_probs {N}")
        for name, t in (("start_probs", start), ("trans1", t1), ("trans2", values)):
            check_finite(t, name)
            if bool((t < 0).any()):
                raise ValueError(f"{name}: probabilities must be >= 0")
        if end == "exit":
            if exit1 is None or exit2 is None:
                raise ValueError("exit1: end='exit' needs exit1 (N,) and exit2 (N, N)")
            e1 = as_tensor(exit1, "exit1", dtype=torch.float64)
            e2 = as_tensor(exit2, "exit2", dtype=torch.float64)
            if tuple(e1.shape) != (N,):
                raise ValueError(f"exit1: expected shape {(N,)}, got {tuple(e1.shape)}")
            if tuple(e2.shape) != (N, N):
                raise ValueError(f"exit2: expected shape {(N, N)}, got {tuple(e2.shape)}")
            for name, t in (("exit1", e1), ("exit2", e2)):
                check_finite(t, name)
                if bool((t < 0).any()) or bool((t > 1).any()):
                    raise ValueError(f"{name}: probabilities must lie in [0, 1]")
            final = (e1 > 0) | (e2 > 0).any(0)
        else:
            if exit1 is not None or exit2 is not None:
                raise ValueError("exit1: exit probabilities are only used with end='exit'")
            e1 = torch.zeros(N, dtype=torch.float64)
            e2 = torch.zeros(N, N, dtype=torch.float64)
            final = torch.zeros(N, dtype=torch.bool)
            if final_states is None:
                final[N - 1] = True
            else:
                idx = torch.as_tensor(list(final_states), dtype=torch.long)
                if idx.numel() == 0 or bool(((idx < 0) | (idx >= N)).any()):
                    raise ValueError(f"final_states: expected state numbers in [0, {N}), got {list(final_states)}")
                final[idx] = True
            if end == "free":
                final[:] = True
        # row sums (with the exit probabilities in 'exit' mode)
        if abs(float(start.sum()) - 1) > atol:
            raise ValueError(f"start_probs: must sum to 1, sums to {float(start.sum()):.6g}")
        row1 = t1.sum(1) + e1
        if bool(((row1 - 1).abs() > atol).any()):
            j = int(((row1 - 1).abs() > atol).nonzero()[0])
            raise ValueError(
                f"trans1: row {j} sums to {float(t1[j].sum()):.6g}"
                + (f" (+ exit1 {float(e1[j]):.6g})" if end == "exit" else "")
                + ", expected 1"
            )
        topo = Topology.from_masks(start > 0, t1 > 0, None, final)
        keep = values > 0
        model = cls(N, emission, topology=topo, end=end, sparse=sparse, triples=triples[keep])
        s = model.structure
        # check trans2 rows on the pairs that can occur
        row2 = torch.zeros(N * N, dtype=torch.float64).index_add(0, triples[:, 0] * N + triples[:, 1], values)
        row2 = row2.reshape(N, N) + e2
        occurring = torch.zeros(N, N, dtype=torch.bool)
        reach = s if not s.dense else PairStructure.reachable(start > 0, t1 > 0, triples[keep], N)
        occurring[reach.pairs[:, 0], reach.pairs[:, 1]] = True
        # every pair that can occur needs a proper row; unreachable rows may be all zero
        bad = occurring & ((row2 - 1).abs() > atol)
        if bool(bad.any()):
            i, j = bad.nonzero()[0].tolist()
            raise ValueError(
                f"trans2: row ({i}, {j}) sums to {float(row2[i, j] - e2[i, j]):.6g}"
                + (f" (+ exit2 {float(e2[i, j]):.6g})" if end == "exit" else "")
                + ", expected 1"
            )
        if end == "exit":  # zero exit probabilities are structural zeros
            pr = model.structure.pairs
            model.exit1_mask &= (e1 > 0).to(model.exit1_mask.device)
            model.exit2_mask &= (e2[pr[:, 0], pr[:, 1]] > 0).to(model.exit2_mask.device)
        model.set_params(
            start_probs=start,
            trans1=t1,
            trans2=(triples, values),
            exit1=e1 if end == "exit" else None,
            exit2=e2 if end == "exit" else None,
        )
        return model

    @torch.no_grad()
    def set_params(self, start_probs=None, trans1=None, trans2=None, exit1=None, exit2=None) -> None:
        """Write probabilities into the logits; entries outside the topology are ignored (they
        stay structural zeros). ``trans2`` is (N, N, N) or (triples (K, 3), values (K,))."""
        N = self.n_states
        dev, dt = self.start_logits.device, self.start_logits.dtype
        if start_probs is not None:
            p = as_tensor(start_probs, "start_probs", dtype=torch.float64, device=dev)
            if tuple(p.shape) != (N,):
                raise ValueError(f"start_probs: expected shape {(N,)}, got {tuple(p.shape)}")
            self.start_logits.copy_(_log_or_min(p).to(dt))
        if trans1 is not None:
            p = as_tensor(trans1, "trans1", dtype=torch.float64, device=dev)
            if tuple(p.shape) != (N, N):
                raise ValueError(f"trans1: expected shape {(N, N)}, got {tuple(p.shape)}")
            self.trans1_logits.copy_(_log_or_min(p).to(dt))
        if trans2 is not None:
            s = self.structure
            if isinstance(trans2, (tuple, list)):
                tri = as_tensor(trans2[0], "trans2 triples").long().cpu().reshape(-1, 3)
                val = as_tensor(trans2[1], "trans2 values", dtype=torch.float64).cpu()
                given = (tri[:, 0] * N + tri[:, 1]) * N + tri[:, 2]
                order = torch.argsort(given)
                given, val = given[order], val[order]
                key = (s.triples[:, 0] * N + s.triples[:, 1]) * N + s.triples[:, 2]
                pos = torch.searchsorted(given, key).clamp(max=max(0, given.numel() - 1))
                found = given.numel() > 0 and (given[pos] == key)
                on_struct = (
                    torch.where(found, val[pos], torch.zeros_like(key, dtype=torch.float64))
                    if given.numel()
                    else torch.zeros(key.shape, dtype=torch.float64)
                )
            else:
                p = as_tensor(trans2, "trans2", dtype=torch.float64).cpu()
                if tuple(p.shape) != (N, N, N):
                    raise ValueError(f"trans2: expected shape {(N, N, N)}, got {tuple(p.shape)}")
                t = s.triples
                on_struct = p[t[:, 0], t[:, 1], t[:, 2]]
            self.trans2_logits.copy_(_log_or_min(on_struct).to(device=dev, dtype=dt))
        if self.end == "exit":
            if exit1 is not None:
                p = as_tensor(exit1, "exit1", dtype=torch.float64, device=dev)
                self.exit1_logits.copy_(_log_or_min(p).to(dt))
            if exit2 is not None:
                p = as_tensor(exit2, "exit2", dtype=torch.float64).cpu()
                pr = self.structure.pairs
                self.exit2_logits.copy_(_log_or_min(p[pr[:, 0], pr[:, 1]]).to(device=dev, dtype=dt))
        elif exit1 is not None or exit2 is not None:
            raise ValueError("exit1: exit probabilities are only used with end='exit'")

    # ------------------------------------------------------------------ log parameters
    def structure_on(self, device: torch.device) -> PairStructure:
        key = str(device)
        if key not in self._structures:
            self._structures[key] = self.structure.to(device)
        return self._structures[key]

    @property
    def dtype(self) -> torch.dtype:
        return self.start_logits.dtype

    @property
    def device(self) -> torch.device:
        return self.start_logits.device

    def _exit_allowed(self) -> tuple[torch.Tensor, torch.Tensor]:
        return self.exit1_mask, self.exit2_mask

    def log_params(self) -> HMM2Params:
        """The normalised log-space parameters (differentiable w.r.t. the logits; on the CPU a
        recorded gradient goes through one node, ``inference.NormalisedLogParams``)."""
        s = self.structure_on(self.device)
        if (
            self.device.type == "cpu"
            and torch.is_grad_enabled()
            and any(p.requires_grad for p in self.parameters(recurse=False))
        ):
            return self._fused_log_params(s)
        return self._torch_log_params(s)

    def _torch_log_params(self, s: PairStructure) -> HMM2Params:
        """log_params by torch ops (any device; autograd records every op)."""
        neg = torch.tensor(NEG_INF, dtype=self.dtype, device=self.device)
        start = torch.where(self.start_mask, self.start_logits, neg)
        log_start = start - torch.logsumexp(start, 0)
        t1 = torch.where(self.trans1_mask, self.trans1_logits, neg)
        t2 = torch.where(self.trans2_mask, self.trans2_logits, neg)
        if self.end == "exit":
            fin1, fin2 = self._exit_allowed()
            e1 = torch.where(fin1, self.exit1_logits, neg)
            e2 = torch.where(fin2, self.exit2_logits, neg)
            z1 = torch.logsumexp(torch.cat([t1, e1[:, None]], 1), 1)
        else:
            z1 = torch.logsumexp(t1, 1)
        z1 = finite_or_zero(z1)
        log_trans1 = t1 - z1[:, None]
        # group-normalise the triples of each source pair (and its exit, if any)
        P = s.n_pairs
        m = torch.full((P,), NEG_INF, dtype=self.dtype, device=self.device)
        m = m.scatter_reduce(0, s.src, t2.detach(), "amax", include_self=True)
        if self.end == "exit":
            m = torch.maximum(m, e2.detach())
        m = finite_or_zero(m)
        tot = torch.zeros(P, dtype=self.dtype, device=self.device).index_add(0, s.src, torch.exp(t2 - m[s.src]))
        if self.end == "exit":
            tot = tot + torch.exp(e2 - m)
        z2 = torch.where(tot > 0, torch.log(torch.where(tot > 0, tot, torch.ones_like(tot))) + m, torch.zeros_like(tot))
        log_trans2 = t2 - z2[s.src]
        N = self.n_states
        if self.end == "free":
            log_end1 = torch.zeros(N, dtype=self.dtype, device=self.device)
            log_end2 = torch.zeros(N, N, dtype=self.dtype, device=self.device)
        elif self.end == "final":
            log_end1 = torch.where(self.final_mask, 0.0, NEG_INF).to(self.dtype)
            log_end2 = log_end1[None, :].expand(N, N)
        else:
            log_end1 = e1 - z1
            log_end2 = torch.full((N * N,), NEG_INF, dtype=self.dtype, device=self.device)
            key = s.pairs[:, 0] * N + s.pairs[:, 1]
            log_end2 = log_end2.index_put((key,), e2 - z2).reshape(N, N)
        return HMM2Params(log_start, log_trans1, log_trans2, log_end1, log_end2, s)

    def _fused_log_params(self, s: PairStructure) -> HMM2Params:
        ex = self.end == "exit"
        masks = (self.start_mask, self.trans1_mask, self.trans2_mask, *(self._exit_allowed() if ex else (None, None)))
        plan = inference.log_params_plan(s, self.end, masks, self.final_mask if self.end == "final" else None)
        out = inference.NormalisedLogParams.apply(
            self.start_logits,
            self.trans1_logits,
            self.trans2_logits,
            self.exit1_logits if ex else None,
            self.exit2_logits if ex else None,
            plan,
        )
        return HMM2Params(*out, s)

    # ------------------------------------------------------------------ probability views
    @property
    def start_probs(self) -> torch.Tensor:
        return torch.exp(self.log_params().log_start).detach()

    @property
    def trans1(self) -> torch.Tensor:
        return torch.exp(self.log_params().log_trans1).detach()

    @property
    def trans2(self) -> torch.Tensor:
        """(N, N, N) second-order transition probabilities (dense view)."""
        p = self.log_params()
        return self.structure_on(self.device).dense_triples(torch.exp(p.log_trans2)).detach()

    @property
    def exit1(self) -> torch.Tensor:
        return (
            torch.exp(self.log_params().log_end1).detach()
            if self.end == "exit"
            else torch.zeros(self.n_states, dtype=self.dtype, device=self.device)
        )

    @property
    def exit2(self) -> torch.Tensor:
        return (
            torch.exp(self.log_params().log_end2).detach()
            if self.end == "exit"
            else torch.zeros(self.n_states, self.n_states, dtype=self.dtype, device=self.device)
        )

    @torch.no_grad()
    def transition_probs(self) -> TransitionProbs:
        """Current transition probabilities on the structure, float64, on the model's device."""
        p = self.log_params()
        s = self.structure_on(self.device)
        e = lambda t: torch.exp(t.detach().double())  # noqa: E731
        N = self.n_states
        if self.end == "exit":
            exit1, exit2 = e(p.log_end1), e(p.log_end2)[s.pairs[:, 0], s.pairs[:, 1]]
        else:
            exit1 = torch.zeros(N, dtype=torch.float64, device=self.device)
            exit2 = torch.zeros(s.n_pairs, dtype=torch.float64, device=self.device)
        return TransitionProbs(e(p.log_start), e(p.log_trans1), e(p.log_trans2), exit1, exit2)

    @torch.no_grad()
    def write_transitions(self, probs: TransitionProbs) -> None:
        """Write probabilities on the structure (as returned by ``transition_probs``) into the
        logits, on the model's device without host synchronisation. Entries at structural zeros
        are ignored (they stay zero); exits are ignored unless ``end="exit"``."""
        dt = self.dtype
        self.start_logits.copy_(_log_or_min(probs.start).to(dt))
        self.trans1_logits.copy_(_log_or_min(probs.trans1).to(dt))
        self.trans2_logits.copy_(_log_or_min(probs.trans2).to(dt))
        if self.end == "exit":
            self.exit1_logits.copy_(_log_or_min(probs.exit1).to(dt))
            self.exit2_logits.copy_(_log_or_min(probs.exit2).to(dt))

    @torch.no_grad()
    def min_length(self) -> int | None:
        """The fewest frames of any sequence the model can generate (None: none at all)."""
        p = self.log_params()
        s = self.structure_on(self.device)
        if bool(torch.isfinite(p.log_start + p.log_end1).any()):
            return 1
        if s.n_pairs == 0:
            return None
        pi, pj = s.pairs[:, 0], s.pairs[:, 1]
        reach = torch.isfinite(p.log_start[pi] + p.log_trans1[pi, pj])
        ends = torch.isfinite(p.log_end2[pi, pj])
        live = torch.isfinite(p.log_trans2)
        src, dst = s.src[live], s.dst[live]
        seen = reach.clone()
        for length in range(2, s.n_pairs + 2):
            if bool((reach & ends).any()):
                return length
            nxt = torch.zeros_like(reach)
            nxt[dst[reach[src]]] = True
            reach = nxt & ~seen
            if not bool(reach.any()):
                return None
            seen |= reach
        return None

    # ------------------------------------------------------------------ inference
    def _prepare(self, x, lengths, validate: bool = True, missing: str = "error"):
        """Log-parameters, emission log-densities (B, T, N) and lengths of a batch. ``missing``:
        ``"error"`` refuses a NaN reading, ``"marginalise"`` integrates NaN readings out of the
        densities (``Emission.score_missing``); a fully observed batch takes the same path
        under either."""
        if validate or missing != "error":
            x, lengths, has_missing = check_sequences_missing(
                x, lengths, self.emission.n_features, self.dtype, self.device, missing
            )
        else:
            has_missing = False
        log_obs = self.emission.score_missing(x).log_prob if has_missing else self.emission.log_prob(x)
        if validate:
            _check_log_obs(log_obs, x, lengths)
        return self.log_params(), log_obs, lengths

    def log_likelihood(
        self, x: torch.Tensor, lengths=None, method: str = "log", backend: str = "auto", missing: str = "error"
    ) -> torch.Tensor:
        """x (B, T, D), lengths (B,) -> (B,) log p(x_b | model). ``missing="marginalise"``: NaN
        readings are integrated out (the log-likelihood of the readings present)."""
        if method not in ("log", "scaled"):
            raise ValueError(f"method: unknown {method!r} (use 'log' or 'scaled')")
        params, log_obs, lengths = self._prepare(x, lengths, missing=missing)
        return inference.log_likelihood(params, log_obs, lengths, method=method, backend=backend)

    def posteriors(self, x: torch.Tensor, lengths=None, backend: str = "auto", missing: str = "error") -> Posteriors:
        """State / pair posteriors and expected counts (see ``inference.Posteriors``), given the
        readings present under ``missing="marginalise"``."""
        with torch.no_grad():
            params, log_obs, lengths = self._prepare(x, lengths, missing=missing)
            return inference.posteriors(params, log_obs, lengths, backend=backend)

    def expected_counts(
        self, x: torch.Tensor, lengths=None, backend: str = "auto", validate: bool = True, missing: str = "error"
    ) -> ExpectedCounts:
        """E-step statistics of a padded batch (see ``inference.ExpectedCounts``).
        ``validate=False`` skips the input checks (for a caller that checked the data once):
        with the torch backend nothing then leaves the model's device. ``missing``: as in
        ``log_likelihood`` (``"marginalise"`` checks the input for NaN even without validation)."""
        with torch.no_grad():
            params, log_obs, lengths = self._prepare(x, lengths, validate, missing)
            return inference.expected_counts(params, log_obs, lengths, backend=backend)

    def viterbi(self, x: torch.Tensor, lengths=None, backend: str = "auto", missing: str = "error") -> ViterbiResult:
        """Most likely state sequences: states (B, T) padded with -1, log_prob (B,);
        ``missing="marginalise"``: decoded from the readings present."""
        with torch.no_grad():
            params, log_obs, lengths = self._prepare(x, lengths, missing=missing)
            return inference.viterbi(params, log_obs, lengths, backend=backend)

    def forward(self, x: torch.Tensor, lengths=None) -> torch.Tensor:
        return self.log_likelihood(x, lengths)

    def fit(self, x: torch.Tensor, lengths=None, **kwargs: Any):
        """Train in place (Baum-Welch or Viterbi training); see ``hmm2torch.training.em.fit``
        (``missing="marginalise"``: EM on the readings present, with the exact expected
        statistics of the missing ones)."""
        from .training.em import fit

        return fit(self, x, lengths, **kwargs)

    # ------------------------------------------------------------------ sampling
    @torch.no_grad()
    def sample_states(self, n: int, length: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """(n, length) state paths drawn from the chain (the end condition is not imposed;
        in 'exit' mode the chain is conditioned on not exiting before ``length``)."""
        for name, v in (("n", n), ("length", length)):
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name}: expected a positive integer, got {v!r}")
        p = self.log_params()
        s = self.structure
        start = torch.exp(p.log_start).double().cpu()
        trans1 = torch.exp(p.log_trans1).double().cpu()
        vals = torch.exp(p.log_trans2).double().cpu()
        deg = s.src_ptr[1:] - s.src_ptr[:-1]
        R = max(1, int(deg.max()) if deg.numel() else 1)
        slot = torch.arange(s.n_triples) - s.src_ptr[s.src]
        table_p = torch.zeros(s.n_pairs, R, dtype=torch.float64)
        table_q = torch.zeros(s.n_pairs, R, dtype=torch.long)
        table_p[s.src, slot] = vals
        table_q[s.src, slot] = s.dst
        states = torch.empty(n, length, dtype=torch.long)
        states[:, 0] = torch.multinomial(start.expand(n, -1), 1, generator=generator).squeeze(1)
        if length >= 2:
            states[:, 1] = torch.multinomial(trans1[states[:, 0]], 1, generator=generator).squeeze(1)
            cur = s.pair_index[states[:, 0], states[:, 1]]
            for t in range(2, length):
                probs = table_p[cur]
                if bool((probs.sum(1) <= 0).any()):
                    raise ValueError(
                        f"length: the chain cannot continue past frame {t} (a pair with no allowed successor)"
                    )
                slot_t = torch.multinomial(probs, 1, generator=generator).squeeze(1)
                cur = table_q[cur, slot_t]
                states[:, t] = s.pairs[cur, 1]
        return states.to(self.device)

    @torch.no_grad()
    def sample(
        self, n: int, length: int, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Draw ``n`` sequences of ``length`` frames: (x (n, length, D), states (n, length))."""
        states = self.sample_states(n, length, generator)
        return self.emission.sample(states, generator=generator), states

    # ------------------------------------------------------------------ durations
    @torch.no_grad()
    def duration_pmf(self, state: int, max_len: int, prev_state: int | str | None = None) -> torch.Tensor:
        """The paper's state-duration distribution d_j(n), n = 0..max_len -> (max_len + 1,).

        Entering state j from ``prev_state`` i != j (or ``"start"``: at the first frame), it
        stays a second frame with probability a[i, j, j] (trans1[j, j] from the start) and
        then each further frame with a[j, j, j]:
        d(0) = 0, d(1) = 1 - a_ijj, d(n) = a_ijj a_jjj^(n-2) (1 - a_jjj) for n >= 2.
        With ``prev_state=None`` the single way of entering j is used (an error if several)."""
        N = self.n_states
        if not isinstance(state, int) or not 0 <= state < N:
            raise ValueError(f"state: expected an integer in [0, {N}), got {state!r}")
        if not isinstance(max_len, int) or max_len < 1:
            raise ValueError(f"max_len: expected a positive integer, got {max_len!r}")
        j = state
        t1, t2, start = self.trans1.double(), self.trans2.double(), self.start_probs.double()
        if prev_state is None:
            preds = [i for i in range(N) if i != j and (t1[i, j] > 0 or bool((t2[:, i, j] > 0).any()))]
            ways = (["start"] if start[j] > 0 else []) + preds
            if len(ways) != 1:
                raise ValueError(f"prev_state: state {j} can be entered from {ways}; choose one")
            prev_state = ways[0]
        if prev_state == "start":
            stay1 = t1[j, j]
        elif isinstance(prev_state, int) and 0 <= prev_state < N and prev_state != j:
            stay1 = t2[prev_state, j, j]
        else:
            raise ValueError(f"prev_state: expected 'start' or a state != {j}, got {prev_state!r}")
        stay = t2[j, j, j]
        n = torch.arange(max_len + 1, dtype=torch.float64)
        pmf = stay1 * stay ** (n - 2).clamp(min=0) * (1 - stay)
        pmf[0] = 0.0
        pmf[1] = 1 - stay1
        return pmf.to(self.dtype)
