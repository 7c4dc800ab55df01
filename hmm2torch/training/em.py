"""EM training of HMM2s: Baum-Welch (``algorithm="baum_welch"``) with the paper's second- or
first-order normalisation, and Viterbi / segmental k-means training (``"viterbi"``).

The E-step accumulates :class:`~hmm2torch.training.stats.HMM2Stats` (float64, on the model's
structure and device) over any number of batches; the M-step re-estimates every parameter from
them, with the safeguards of :mod:`hmm2torch.training.robust`. Both reach the model only
through its interface (``log_params``, ``transition_probs``, ``write_transitions``) and the
emission only through ``Emission`` (``score``, ``init_stats``, ``accumulate``, ``update``,
``initialize``, ``split``), so any emission family trains here. The E-step scores each batch
once (``Emission.score``), runs the recursion of :mod:`hmm2torch.inference` on those
log-densities and hands the same scores to ``accumulate``.
With the torch backend (CUDA tensors) ``e_step`` and ``m_update`` keep every tensor on the
model's device; ``fit`` reads back one small vector per iteration (log-likelihood and the
safeguards' counts). ``fit`` runs the loop on one model, ``fit_many`` runs several class models
in lock-step as one job; the Lightning module reuses ``accumulate``/``m_step``.
A fit that fails leaves its models exactly as they were.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import torch
from torch import Tensor

from ..emissions import kmeans
from ..emissions.gaussian import GaussianMixture, score_many, update_many
from ..emissions.gaussian import accumulate_many as accumulate_mixtures
from .. import inference, kernels_many
from ..inference import TransitionProbs
from ..io_utils import short_repr
from ..validation import check_log_densities
from .init import counts_from_paths, uniform_segmentation
from .robust import (
    NonFiniteError,
    StepReport,
    check_finite,
    global_variance,
    log_safeguard_summary,
    validate_nonneg,
    valid_frames,
    variance_floor_vector,
)
from .stats import NORMALIZATIONS, HMM2Stats, _group_normalise_many, mstep_transitions, with_pseudocounts
from ..emissions import missing as missing_readings

log = logging.getLogger("hmm2torch.training")

ALGORITHMS = ("baum_welch", "viterbi")
INITS = ("auto", "none", "left_right", "kmeans")
DEAD = ("reseed", "remove", "keep")


@dataclass
class EMConfig:
    """Every knob of EM training (validated on construction)."""

    algorithm: str = "baum_welch"
    normalization: str = "second_order"
    n_iter: int = 20
    tol: float = 1e-4
    variance_floor: float = 0.01
    min_variance: float = 1e-6
    min_occupancy: float = 1.0
    min_component_occupancy: float = 0.5
    dead_components: str = "reseed"
    init: str = "auto"
    n_init: int = 1
    init_iter: int = 3
    mixture_schedule: Sequence[int] | None = None
    split_every: int = 5
    split_perturb: float = 0.2
    batch_size: int | None = None
    transition_pseudocount: float | None = None
    seed: int = 0
    missing: str = "error"  # or "marginalise": NaN readings integrated out, exact expected statistics

    def __post_init__(self) -> None:
        if self.algorithm not in ALGORITHMS:
            raise ValueError(f"algorithm: expected one of {ALGORITHMS}, got {short_repr(self.algorithm)}")
        if self.normalization not in NORMALIZATIONS:
            raise ValueError(f"normalization: expected one of {NORMALIZATIONS}, got {self.normalization!r}")
        _pos_int("n_iter", self.n_iter)
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed < 2**62:
            raise ValueError(f"seed: expected an integer in [0, 2**62), got {short_repr(self.seed)}")
        _pos_int("n_init", self.n_init, MAX_RESTARTS)
        _pos_int("split_every", self.split_every)
        if (
            isinstance(self.init_iter, bool)
            or not isinstance(self.init_iter, int)
            or not 0 <= self.init_iter <= MAX_COUNT
        ):
            raise ValueError(f"init_iter: expected an integer in [0, {MAX_COUNT}], got {short_repr(self.init_iter)}")
        for name in (
            "tol",
            "variance_floor",
            "min_variance",
            "min_occupancy",
            "min_component_occupancy",
            "split_perturb",
        ):
            setattr(self, name, validate_nonneg(name, getattr(self, name)))
        missing_readings.check_policy(self.missing)
        if self.dead_components not in DEAD:
            raise ValueError(f"dead_components: expected one of {DEAD}, got {self.dead_components!r}")
        if self.init not in INITS:
            raise ValueError(f"init: expected one of {INITS}, got {self.init!r}")
        if self.batch_size is not None:
            _pos_int("batch_size", self.batch_size)
        if self.transition_pseudocount is None:
            # hard (Viterbi) counts leave allowed transitions at exactly 0, and a zero never
            # comes back: keep them alive with a small Dirichlet pseudo-count
            self.transition_pseudocount = 0.0 if self.algorithm == "baum_welch" else 0.1
        self.transition_pseudocount = validate_nonneg("transition_pseudocount", self.transition_pseudocount)
        if self.mixture_schedule is not None:
            s = list(self.mixture_schedule)
            if not s or any(not isinstance(m, int) or m < 1 for m in s) or s != sorted(s):
                raise ValueError(
                    f"mixture_schedule: expected increasing positive integers, got {self.mixture_schedule!r}"
                )
            self.mixture_schedule = s


MAX_COUNT = 10**6
"""Largest iteration count, batch size or split interval accepted."""
MAX_RESTARTS = 10**4
"""Largest number of restarts (``n_init``) accepted."""


def _pos_int(name: str, v, high: int = MAX_COUNT) -> None:
    if isinstance(v, bool) or not isinstance(v, int) or not 0 < v <= high:
        raise ValueError(f"{name}: expected an integer in [1, {high}], got {short_repr(v)}")


@dataclass
class FitResult:
    """Outcome of ``fit``. ``log_likelihoods[k]`` is the total log-likelihood of the data under
    the parameters after EM iteration k+1 (the Viterbi path score for ``algorithm="viterbi"``);
    ``initial_log_likelihood`` the one before the first iteration."""

    log_likelihoods: list[float] = field(default_factory=list)
    initial_log_likelihood: float = float("nan")
    n_frames: int = 0
    n_iter: int = 0
    converged: bool = False
    algorithm: str = "baum_welch"
    normalization: str = "second_order"
    history: list[dict] = field(default_factory=list)
    seconds_per_iter: float = float("nan")
    n_sequences: int = 0  # sequences given
    n_sequences_used: int = 0  # sequences the model can generate (the rest are left out)

    @property
    def per_frame(self) -> list[float]:
        return [ll / max(self.n_frames, 1) for ll in self.log_likelihoods]


# --------------------------------------------------------------------------------- data


@dataclass
class _Data:
    """A validated training set: padding zeroed, split into batches once (so no iteration has to
    read lengths back from the device)."""

    x: Tensor  # (B, T, D) on the model's device
    lengths: Tensor  # (B,) long, on the model's device
    batches: list[tuple[Tensor, Tensor]]  # (x (b, T_b, D), lengths (b,))
    n_frames: int
    n_used: int  # sequences not shorter than the model's shortest path
    has_missing: bool = False  # a NaN reading in a valid frame (only under missing="marginalise")


def _prepare_data(
    model,
    x: Tensor,
    lengths,
    batch_size: int | None,
    name: str = "x",
    missing: str = "error",
    model_name: str | None = None,
) -> _Data:
    x, lengths, has_missing = missing_readings.check_sequences_missing(
        x, lengths, model.emission.n_features, model.dtype, model.device, missing
    )
    lens = lengths.cpu()
    B, T = x.shape[:2]
    valid = torch.arange(T, device=x.device)[None, :] < lengths[:, None]
    x = torch.where(valid[..., None], x, torch.zeros_like(x))
    min_len = model.min_length()
    if min_len is None:
        raise ValueError(
            "model: no sequence of any length can be generated (check its start, transition and end structure)"
        )
    usable = int((lens >= min_len).sum())
    if usable == 0:
        raise ValueError(
            f"{name}: no usable sequence{'' if model_name is None else f' for {model_name!r}'}: "
            f"all {B} are shorter than the model's "
            f"shortest path of {min_len} frames (its topology and end="
            f"{model.end!r}; lengths {lens.tolist()[:10]})"
        )
    if usable < B:
        log.warning(
            "%d of %d sequences are shorter than the model's shortest path (%d frames) "
            "and are left out of the statistics",
            B - usable,
            B,
            min_len,
        )
    bs = B if batch_size is None else batch_size
    batches = []
    for s0 in range(0, B, bs):
        t_b = int(lens[s0 : s0 + bs].max())
        batches.append((x[s0 : s0 + bs, :t_b], lengths[s0 : s0 + bs]))
    return _Data(x, lengths, batches, int(lens.sum()), usable, has_missing)


# --------------------------------------------------------------------------------- E-step


def new_stats(model) -> HMM2Stats:
    return HMM2Stats.zeros(model.structure, model.emission.init_stats(), device=model.device)


@torch.no_grad()
def accumulate(
    model,
    stats: HMM2Stats,
    x: Tensor,
    lengths: Tensor,
    algorithm: str = "baum_welch",
    validate: bool = True,
    scores=None,
    missing: str = "error",
    counts: inference.ExpectedCounts | None = None,
    emission_work: list | None = None,
) -> HMM2Stats:
    """Add the sufficient statistics of one padded batch ``x (B, T, D)`` to ``stats`` (in place).

    Sequences the model cannot generate (log-likelihood -inf, e.g. shorter than a left-right
    model with ``end="final"``) contribute nothing (``stats.n_seqs`` counts the others).
    ``validate=False`` (data checked once by the caller, padding zeroed) runs without any host
    synchronisation on the torch backend (Baum-Welch). ``scores``: ``model.emission.score(x)``
    when the caller has it already (``_e_step_many``; fully observed frames only).
    ``missing="marginalise"``: NaN readings are integrated out of the densities and the emission
    adds their expected statistics (``Emission.score_missing``). ``counts``: the Baum-Welch
    recursion's ``inference.expected_counts`` on ``scores`` when the caller has it already
    (``_e_step_many``, several models in one kernel call). ``emission_work``: a list that
    receives (frames, state weights, scores) for the caller to accumulate the emission's
    statistics (``_e_step_many``: the mixtures of several models in one call) instead of
    ``Emission.accumulate`` here."""
    if validate:
        x, lengths, has_missing = missing_readings.check_sequences_missing(
            x, lengths, model.emission.n_features, model.dtype, model.device, missing
        )
        missing = "marginalise" if has_missing else "error"
        valid = torch.arange(x.shape[1], device=x.device)[None, :] < lengths[:, None]
        x = torch.where(valid[..., None], x, torch.zeros_like(x))
    B, T, D = x.shape
    N = model.n_states
    if algorithm not in ALGORITHMS:
        raise ValueError(f"algorithm: expected one of {ALGORITHMS}, got {algorithm!r}")
    # the densities once: the recursion runs on them, the emission's statistics reuse them
    if scores is None:
        scores = model.emission.score_missing(x) if missing == "marginalise" else model.emission.score(x)
    if algorithm == "baum_welch":
        if counts is None:
            counts = inference.expected_counts(model.log_params(), scores.log_prob, lengths)
        log_lik = counts.log_lik.double()
        stats.start += counts.start_counts
        stats.trans1 += model.structure_on(model.device).dense_pairs(counts.trans1_counts)
        stats.trans2 += counts.triple_counts
        stats.end1 += counts.end1_counts
        stats.end2 += counts.end2_counts
        gamma = counts.state_posteriors
    else:
        check_log_densities(scores.log_prob, x, lengths)
        best_paths = inference.viterbi(model.log_params(), scores.log_prob, lengths)
        log_lik = best_paths.log_prob.double()
        path_counts = counts_from_paths(best_paths.states, lengths, model.structure_on(model.device))
        stats.start += path_counts.start
        stats.trans1 += path_counts.trans1
        stats.trans2 += path_counts.trans2
        stats.end1 += path_counts.exit1
        stats.end2 += path_counts.exit2
        paths = best_paths.states
        gamma = torch.nn.functional.one_hot(paths.clamp_min(0), N).double() * (paths >= 0)[..., None]
    usable = torch.isfinite(log_lik)
    stats.log_lik += torch.where(usable, log_lik, torch.zeros_like(log_lik)).sum()
    stats.n_frames += torch.where(usable, lengths, torch.zeros_like(lengths)).sum().double()
    stats.n_seqs += usable.sum().double()
    work = (x.reshape(B * T, D), gamma.reshape(B * T, N).to(torch.float64), scores)
    if emission_work is not None:
        emission_work.append(work)
    else:
        model.emission.accumulate(stats.emission, *work)
    return stats


def e_step(
    model,
    x: Tensor,
    lengths: Tensor,
    algorithm: str = "baum_welch",
    batch_size: int | None = None,
    missing: str = "error",
) -> HMM2Stats:
    """Sufficient statistics of a whole data set, accumulated batch by batch."""
    return _e_step(model, _prepare_data(model, x, lengths, batch_size, missing=missing), algorithm)


def _e_step(model, data: _Data, algorithm: str) -> HMM2Stats:
    stats = new_stats(model)
    missing = "marginalise" if data.has_missing else "error"
    for xb, lb in data.batches:
        accumulate(model, stats, xb, lb, algorithm, validate=False, missing=missing)
    return stats


@torch.no_grad()
def _e_step_many(models: Sequence, data: Sequence[_Data], algorithm: str) -> list[HMM2Stats]:
    """``_e_step`` of several models, batch index by batch index (``_accumulate_batches``)."""
    stats = [new_stats(m) for m in models]
    for j in range(max(len(d.batches) for d in data)):
        members = [c for c, d in enumerate(data) if j < len(d.batches)]
        _accumulate_batches(
            [models[c] for c in members],
            [stats[c] for c in members],
            [(*data[c].batches[j], data[c].has_missing) for c in members],
            algorithm,
        )
    return stats


@torch.no_grad()
def accumulate_many(
    models: Sequence,
    stats: Sequence[HMM2Stats],
    xs: Sequence[Tensor],
    lengths: Sequence[Tensor],
    algorithm: str = "baum_welch",
    missing: str = "error",
) -> None:
    """``accumulate`` of several models, each on its own padded batch ``xs[c] (B_c, T_c, D)``
    with ``lengths[c]``: each batch validated as ``accumulate`` validates it, then the models'
    densities, recursions and moments batched as in ``fit_many`` (``_accumulate_batches``).
    Equal to calling ``accumulate`` model by model."""
    if not (len(models) == len(stats) == len(xs) == len(lengths)):
        raise ValueError("models: expected as many models as statistics, batches (xs) and lengths")
    if algorithm not in ALGORITHMS:
        raise ValueError(f"algorithm: expected one of {ALGORITHMS}, got {algorithm!r}")
    batches = []
    for model, x, ln in zip(models, xs, lengths):
        x, ln, has_missing = missing_readings.check_sequences_missing(
            x, ln, model.emission.n_features, model.dtype, model.device, missing
        )
        valid = torch.arange(x.shape[1], device=x.device)[None, :] < ln[:, None]
        batches.append((torch.where(valid[..., None], x, torch.zeros_like(x)), ln, has_missing))
    _accumulate_batches(models, stats, batches, algorithm)


def _accumulate_batches(models: Sequence, stats: Sequence[HMM2Stats], batches: Sequence[tuple], algorithm: str) -> None:
    """Add each model's batch ``batches[c] = (x, lengths, has_missing)`` (validated, padding
    zeroed) to ``stats[c]``: the densities of every batch in one kernel call
    (``gaussian.score_many``), the Baum-Welch recursion of the models of one pair structure in
    one lane kernel call (``kernels_many.expected_counts_many``), the transition counts per
    model and the mixtures' moments in one kernel call (``gaussian.accumulate_many``)."""
    emissions = [m.emission for m in models]
    observed = not any(b[2] for b in batches)  # missing readings: each model's own scoring
    several = len(models) > 1 and all(type(e) is GaussianMixture for e in emissions)
    scores = score_many(emissions, [b[0] for b in batches]) if several and observed else [None] * len(models)
    counts = [None] * len(models)
    if algorithm == "baum_welch" and len(models) > 1:
        for i, (model, (xb, _, has_missing)) in enumerate(zip(models, batches)):
            if scores[i] is None:
                scores[i] = _score(model, xb, has_missing)
        counts = _counts_many(models, scores, [b[1] for b in batches])
    work: list | None = [] if several else None
    for model, st, (xb, lb, has_missing), sc, cnt in zip(models, stats, batches, scores, counts):
        missing = "marginalise" if has_missing else "error"
        accumulate(
            model, st, xb, lb, algorithm, validate=False, scores=sc, missing=missing, counts=cnt, emission_work=work
        )
    if work is not None:  # the mixtures' moments of every model in one kernel call
        accumulate_mixtures(emissions, [st.emission for st in stats], *[list(t) for t in zip(*work)])


def _score(model, x: Tensor, has_missing: bool):
    """What ``accumulate`` scores a batch with: the marginal densities under missing readings."""
    return model.emission.score_missing(x) if has_missing else model.emission.score(x)


def _counts_many(models: Sequence, scores: Sequence, lengths: Sequence[Tensor]) -> list:
    """The Baum-Welch recursion of several models, each on its own batch: the models of one
    pair structure whose batches the lane kernel serves in one call
    (``kernels_many.expected_counts_many``, equal to each model's own ``expected_counts``);
    None for a model left alone (``accumulate`` runs its recursion)."""
    counts: list = [None] * len(models)
    groups: dict[tuple, list[int]] = {}
    params = []
    for i, (model, sc) in enumerate(zip(models, scores)):
        p = model.log_params()
        params.append(p)
        if kernels_many.lanes_serve(sc.log_prob) and inference.resolve_backend("auto", p, sc.log_prob) == "numba":
            groups.setdefault((kernels_many.structure_key(p.structure), sc.log_prob.dtype), []).append(i)
    for members in groups.values():
        if len(members) < 2:
            continue
        joint = kernels_many.expected_counts_many(
            [params[i] for i in members], [scores[i].log_prob for i in members], [lengths[i] for i in members]
        )
        for i, cnt in zip(members, joint):
            counts[i] = cnt
    return counts


# --------------------------------------------------------------------------------- M-step


@torch.no_grad()
def m_update(model, stats: HMM2Stats, cfg: "EMConfig", floor: Tensor | None) -> dict[str, Tensor]:
    """Re-estimate every parameter of ``model`` from ``stats`` in place, on the model's device
    without host synchronisation. Returns the report as tensors (see ``m_step``); re-estimated
    values that are not finite are not written (``non_finite`` counts them)."""
    old = model.transition_probs()
    exits = model.end == "exit"
    if cfg.transition_pseudocount > 0:
        stats = with_pseudocounts(stats, old, cfg.transition_pseudocount, exits)
    new, skipped_rows = mstep_transitions(stats, old, model.structure_on(model.device), cfg.normalization, exits=exits)
    bad_t = sum((~torch.isfinite(t)).sum() for t in new)
    ok_t = bad_t == 0
    model.write_transitions(TransitionProbs(*[torch.where(ok_t, n, o) for n, o in zip(new, old)]))
    rep = model.emission.update(
        stats.emission,
        variance_floor=floor,
        min_occupancy=cfg.min_occupancy,
        min_component_occupancy=cfg.min_component_occupancy,
        dead_components=cfg.dead_components,
        perturb=cfg.split_perturb,
    )
    rep = dict(rep)
    rep["skipped_rows"] = skipped_rows
    rep["non_finite"] = rep.get("non_finite", bad_t * 0) + bad_t
    return rep


@torch.no_grad()
def m_update_many(models: Sequence, stats: Sequence[HMM2Stats], cfg: "EMConfig", floors: Sequence) -> list[dict]:
    """``m_update`` of several models at once: the Gaussian-mixture emissions of one shape are
    re-estimated as batched tensor ops over all their states (``gaussian.update_many``: one
    eigenvalue floor, one reseeding, one Cholesky for all models); transitions and other
    emission families model by model. Returns one report per model, as ``m_update``."""
    mixtures = [c for c, m in enumerate(models) if type(m.emission) is GaussianMixture]
    if len(mixtures) < 2:
        return [m_update(m, s, cfg, f) for m, s, f in zip(models, stats, floors)]
    batched = set(mixtures)
    emission_reports = update_many(
        [models[c].emission for c in mixtures],
        [stats[c].emission for c in mixtures],
        [floors[c] for c in mixtures],
        min_occupancy=cfg.min_occupancy,
        min_component_occupancy=cfg.min_component_occupancy,
        dead_components=cfg.dead_components,
        perturb=cfg.split_perturb,
    )
    by_model = dict(zip(mixtures, emission_reports))
    transitions = _update_transitions_many([models[c] for c in mixtures], [stats[c] for c in mixtures], cfg)
    by_model_t = dict(zip(mixtures, transitions))
    reports = []
    for c, (model, s, floor) in enumerate(zip(models, stats, floors)):
        if c not in batched:
            reports.append(m_update(model, s, cfg, floor))
            continue
        skipped_rows, bad_t = by_model_t[c]
        rep = dict(by_model[c])
        rep["skipped_rows"] = skipped_rows
        rep["non_finite"] = rep["non_finite"] + bad_t
        reports.append(rep)
    return reports


def _update_transitions(model, stats: HMM2Stats, cfg: "EMConfig") -> tuple[Tensor, Tensor]:
    """The transition part of ``m_update`` (in place): returns (skipped rows, non-finite
    values, which are then not written)."""
    old = model.transition_probs()
    exits = model.end == "exit"
    if cfg.transition_pseudocount > 0:
        stats = with_pseudocounts(stats, old, cfg.transition_pseudocount, exits)
    new, skipped_rows = mstep_transitions(stats, old, model.structure_on(model.device), cfg.normalization, exits=exits)
    bad_t = sum((~torch.isfinite(t)).sum() for t in new)
    ok_t = bad_t == 0
    model.write_transitions(TransitionProbs(*[torch.where(ok_t, n, o) for n, o in zip(new, old)]))
    return skipped_rows, bad_t


def _update_transitions_many(models: Sequence, stats: Sequence[HMM2Stats], cfg: "EMConfig") -> list[tuple]:
    """``_update_transitions`` of several models: those of one pair structure, end mode and
    device re-estimated together (``_mstep_transitions_many``: every count of shape (G, ...)),
    each model keeping its own all-or-nothing write; the others one by one. Returns (skipped
    rows, non-finite values) per model."""
    out: list = [None] * len(models)
    groups: dict[tuple, list[int]] = {}
    for c, model in enumerate(models):
        key = (kernels_many.structure_key(model.structure), model.end, str(model.device))
        groups.setdefault(key, []).append(c)
    for members in groups.values():
        if len(members) < 2:
            for c in members:
                out[c] = _update_transitions(models[c], stats[c], cfg)
            continue
        first = models[members[0]]
        exits = first.end == "exit"
        olds = [models[c].transition_probs() for c in members]
        group_stats = [stats[c] for c in members]
        if cfg.transition_pseudocount > 0:
            group_stats = [
                with_pseudocounts(st, old, cfg.transition_pseudocount, exits) for st, old in zip(group_stats, olds)
            ]
        old = TransitionProbs(*[torch.stack(t) for t in zip(*olds)])
        counts = [torch.stack([getattr(st, k) for st in group_stats]) for k in ("start", "trans1", "trans2")]
        ends = [torch.stack([getattr(st, k) for st in group_stats]) for k in ("end1", "end2")]
        new, skipped_rows = _mstep_transitions_many(
            *counts, *ends, old, first.structure_on(first.device), cfg.normalization, exits
        )
        G = len(members)
        bad_t = sum((~torch.isfinite(t)).reshape(G, -1).sum(1) for t in new)
        for g, c in enumerate(members):
            ok_t = bad_t[g] == 0
            models[c].write_transitions(TransitionProbs(*[torch.where(ok_t, n[g], o[g]) for n, o in zip(new, old)]))
            out[c] = (skipped_rows[g], bad_t[g])
    return out


def _mstep_transitions_many(
    start: Tensor,
    trans1: Tensor,
    trans2: Tensor,
    end1: Tensor,
    end2: Tensor,
    old: TransitionProbs,
    structure,
    normalization: str,
    exits: bool,
) -> tuple[TransitionProbs, Tensor]:
    """``stats.mstep_transitions`` (``min_count`` 0) of G models of one structure: counts
    start (G, N), trans1 (G, N, N), trans2 (G, K), end1 (G, N), end2 (G, P) and old values
    stacked the same way. Returns the new probabilities (stacked) and the rows kept per model
    (G,)."""
    if normalization not in NORMALIZATIONS:
        raise ValueError(f"normalization: expected one of {NORMALIZATIONS}, got {normalization!r}")
    s = structure
    dev = trans2.device
    G = trans2.shape[0]
    N, P = s.n_states, s.n_pairs
    src, pj, tri = s.src.to(dev), s.pairs[:, 1].to(dev), s.triples.to(dev)
    zero_group = torch.zeros(N, dtype=torch.long, device=dev)
    new_start, _, skipped = _group_normalise_many(start, zero_group, 1, None, old.start, None, 0.0)
    rows = torch.arange(N, device=dev)[:, None].expand(N, N).reshape(-1)
    if normalization == "second_order":
        t2, e2, k2 = _group_normalise_many(trans2, src, P, end2 if exits else None, old.trans2, old.exit2, 0.0)
        t1, e1, k1 = _group_normalise_many(
            trans1.reshape(G, -1), rows, N, end1 if exits else None, old.trans1.reshape(G, -1), old.exit1, 0.0
        )
        t1 = t1.reshape(G, N, N)
        skipped = skipped + k1 + k2
    else:
        pooled = trans1.reshape(G, -1).index_add(1, tri[:, 1] * N + tri[:, 2], trans2)
        pooled_end = end1.index_add(1, pj, end2) if exits else None
        a, e1, k1 = _group_normalise_many(pooled, rows, N, pooled_end, old.trans1.reshape(G, -1), old.exit1, 0.0)
        t1 = a.reshape(G, N, N)
        t2 = t1[:, tri[:, 1], tri[:, 2]]
        e2 = e1[:, pj] if exits else None
        skipped = skipped + k1
    new = TransitionProbs(new_start, t1, t2, e1 if exits else old.exit1, e2 if exits else old.exit2)
    return new, skipped


def _read_back(stats: HMM2Stats, report: dict[str, Tensor] | None) -> tuple[dict, StepReport | None]:
    """One host transfer: the log-likelihood, the counts of ``stats`` and the M-step report."""
    scalars = [stats.log_lik, stats.n_frames, stats.n_seqs]
    keys = StepReport.COUNT_KEYS
    mask = None
    if report is not None:
        zero = stats.log_lik.new_zeros(())
        scalars += [report.get(k, zero).double() for k in keys]
        mask = report.get("skipped_states")
    flat = torch.stack([t.double().reshape(()) for t in scalars])
    if mask is not None:
        flat = torch.cat([flat, mask.double().reshape(-1)])
    vals = flat.tolist()
    head = {"log_lik": vals[0], "n_frames": vals[1], "n_seqs": vals[2]}
    if report is None:
        return head, None
    counts = dict(zip(keys, vals[3 : 3 + len(keys)]))
    skipped = [i for i, v in enumerate(vals[3 + len(keys) :]) if v > 0]
    return head, StepReport.from_counts(counts, skipped)


def m_step(
    model, stats: HMM2Stats, cfg: "EMConfig", floor: Tensor | None, iteration: int = 0, name: str = "model"
) -> StepReport:
    """Re-estimate all parameters of ``model`` from ``stats`` (in place) and return what the
    safeguards did. Raises ``NonFiniteError`` (the model left unchanged) if the statistics or a
    re-estimated parameter are not finite."""
    check_finite("total log-likelihood", stats.log_lik, iteration)
    rep = m_update(model, stats, cfg, floor)
    _, report = _read_back(stats, rep)
    _raise_non_finite(report, iteration, name)
    report.log(iteration, name)
    return report


def m_step_many(
    models: Sequence,
    stats: Sequence[HMM2Stats],
    cfg: "EMConfig",
    floors: Sequence,
    iteration: int = 0,
    names: Sequence[str] | None = None,
) -> list[StepReport]:
    """``m_step`` of several models at once (``m_update_many``: the M-step batched over
    models). Raises ``NonFiniteError`` if a model's statistics are not finite (then no model is
    changed) or a re-estimated parameter is not (that model left unchanged)."""
    names = list(names) if names is not None else [f"model{c}" for c in range(len(models))]
    for st in stats:
        check_finite("total log-likelihood", st.log_lik, iteration)
    reports = []
    for st, rep, name in zip(stats, m_update_many(models, stats, cfg, floors), names):
        _, report = _read_back(st, rep)
        _raise_non_finite(report, iteration, name)
        report.log(iteration, name)
        reports.append(report)
    return reports


def _raise_non_finite(report: StepReport, iteration: int, name: str) -> None:
    if report.non_finite:
        raise NonFiniteError(
            f"{name}: EM iteration {iteration}: {int(report.non_finite)} "
            "re-estimated value(s) became non-finite (or a covariance lost "
            "positive definiteness); raise variance_floor or min_occupancy"
        )


# --------------------------------------------------------------------------------- init


def compute_floor(x: Tensor, lengths: Tensor, cfg: EMConfig) -> Tensor | None:
    """The per-dimension variance floor of a data set, or None when both switches are off
    (then a constant feature is refused: its covariance would be singular)."""
    if cfg.missing == "marginalise" and bool(torch.isnan(x).any()):
        _, var = missing_readings.observed_mean_var(x, lengths)
    else:
        _, var = global_variance(x, lengths)
    return floor_of_variance(var, cfg)


def floor_of_variance(var: Tensor, cfg: EMConfig, of: str = "") -> Tensor | None:
    """The per-dimension variance floor (D,) of data with per-dimension variance ``var`` (D,),
    or None when both switches are off (then a constant feature is refused: its covariance
    would be singular). ``of``: what the data are, for the message (e.g. " of class 2")."""
    if cfg.variance_floor == 0 and cfg.min_variance == 0:
        const = (var <= 0).nonzero().flatten().tolist()
        if const:
            raise ValueError(
                f"x: feature(s) {const}{of} are constant (zero variance) and "
                "variance_floor=0, min_variance=0 switch the variance floor off, so "
                "their covariances would be singular; set min_variance > 0 or drop "
                "the feature(s)"
            )
        return None
    return variance_floor_vector(var, cfg.variance_floor, cfg.min_variance)


def is_left_right(model) -> bool:
    t1 = model.trans1_mask
    N = t1.shape[0]
    upper = bool((torch.tril(t1, -1) == 0).all())
    return upper and N > 1 and not bool(model.start_mask[1:].any())


@torch.no_grad()
def initialize(
    model,
    x: Tensor,
    lengths: Tensor,
    method: str = "auto",
    floor: Tensor | None = None,
    generator: torch.Generator | None = None,
) -> str:
    """Initialise ``model`` from data in place; returns the method used.

    ``left_right``: uniform segmentation of every sequence over the states, the emission
    initialised from it and the transitions from its counts; ``kmeans``: k-means over all
    frames assigns the states, transitions start from a random near-uniform draw. One
    pseudo-count on every allowed entry; structural zeros stay zero."""
    if method == "none":
        return method
    if method == "auto":
        method = "left_right" if is_left_right(model) else "kmeans"
    if method not in ("left_right", "kmeans"):
        raise ValueError(f"init: expected one of {INITS}, got {method!r}")
    lengths = torch.as_tensor(lengths).long().to(x.device)
    N = model.n_states
    frames = valid_frames(x, lengths).double()
    # missing readings (NaN, only under missing="marginalise") are filled with the mean of
    # the readings present for the state assignment and the emission's starting point; the EM
    # statistics that follow are exact
    incomplete = bool(torch.isnan(frames).any())
    if incomplete:
        frames_for_labels = missing_readings.fill_missing(frames)
    else:
        frames_for_labels = frames
    old = model.transition_probs()
    s = model.structure_on(model.device)
    if method == "left_right":
        seg = uniform_segmentation(lengths, N, x.shape[1])
        labels = seg[torch.arange(x.shape[1], device=x.device)[None, :] < lengths[:, None]]
        counts = counts_from_paths(seg, lengths, s)
    else:
        _, labels = kmeans(frames_for_labels, N, generator=generator)
        counts = None
    if incomplete:
        frames = missing_readings.fill_missing(frames, labels)
    model.emission.initialize(frames.to(model.dtype), labels, variance_floor=floor, generator=generator)
    new = []
    for old_p, c in zip(old[:3], counts[:3] if counts is not None else (None,) * 3):
        allowed = (old_p > 0).double()
        if c is not None:
            new.append(c * allowed + allowed)
        else:
            g = torch.rand(allowed.shape, generator=generator, dtype=torch.float64).to(allowed.device)
            new.append(allowed * (1.0 + 0.5 * g))
    start = new[0] / new[0].sum().clamp_min(1e-300)
    tot1 = new[1].sum(-1, keepdim=True)
    trans1 = torch.where(tot1 > 0, new[1] / tot1.clamp_min(1e-300), old.trans1)
    tot2 = torch.zeros(s.n_pairs, dtype=torch.float64, device=s.src.device).index_add(0, s.src, new[2])[s.src]
    trans2 = torch.where(tot2 > 0, new[2] / tot2.clamp_min(1e-300), old.trans2)
    if model.end == "exit":
        # keep the current exit probabilities; rescale the transitions to the remaining mass
        trans1 = trans1 * (1 - old.exit1)[:, None]
        trans2 = trans2 * (1 - old.exit2)[s.src]
    model.write_transitions(TransitionProbs(start, trans1, trans2, old.exit1, old.exit2))
    return method


# --------------------------------------------------------------------------------- fit


def fit(
    model,
    x: Tensor,
    lengths: Tensor,
    *,
    callback: Callable | None = None,
    name: str = "model",
    log_summary: bool = True,
    **kw,
) -> FitResult:
    """Train ``model`` in place by EM. Keyword arguments: the fields of :class:`EMConfig`
    (``algorithm, normalization, n_iter, tol, variance_floor, min_variance, min_occupancy,
    min_component_occupancy, dead_components, init, n_init, init_iter, mixture_schedule,
    split_every, split_perturb, batch_size, seed, missing``). ``missing="marginalise"``: NaN
    readings are integrated out of the densities and EM uses their exact expected statistics
    (default ``"error"``: a NaN is refused; inf always is).

    ``callback(iteration, log_lik, report)`` is called after every iteration. Raises
    ``ValueError`` (the model unchanged) when no sequence can be used.
    """
    return fit_many([model], [x], [lengths], callback=callback, names=[name], log_summary=log_summary, **kw)[0]


def _snapshot(model) -> dict:
    return {"state": {k: v.detach().clone() for k, v in model.state_dict().items()}, "emission": model.emission}


def _restore(model, snap: dict) -> None:
    if snap["emission"] is not model.emission:
        model.emission = snap["emission"]
    model.load_state_dict(snap["state"])


def fit_many(
    models: Sequence,
    xs: Sequence[Tensor],
    lengths: Sequence[Tensor],
    *,
    callback: Callable | None = None,
    names: Sequence[str] | None = None,
    log_summary: bool = True,
    **kw,
) -> list[FitResult]:
    """Train several models (e.g. one per feature class, each on its own data) as one job:
    every EM iteration runs the E-step and M-step of all models in lock-step. Every check runs
    before any model is changed, and a fit that fails restores every model. With
    ``log_summary`` one INFO line per model says what the safeguards did over the fit."""
    cfg = kw.pop("config", None) or EMConfig(**kw)
    if not (len(models) == len(xs) == len(lengths)):
        raise ValueError("models: expected as many models as data sets (xs, lengths)")
    given_names = names is not None and list(names) != ["model"]  # fit()'s default says nothing
    names = list(names) if names is not None else [f"model{c}" for c in range(len(models))]
    data, floors = [], []
    for c, (model, x, ln) in enumerate(zip(models, xs, lengths)):
        d = _prepare_data(
            model,
            x,
            ln,
            cfg.batch_size,
            name=f"xs[{c}]" if len(models) > 1 else "x",
            missing=cfg.missing,
            model_name=names[c] if given_names else None,
        )
        data.append(d)
        floors.append(compute_floor(d.x, d.lengths, cfg))
        if cfg.mixture_schedule is not None and cfg.mixture_schedule[0] < getattr(model.emission, "n_components", 1):
            raise ValueError(
                f"mixture_schedule: starts below the {names[c]} emission's {model.emission.n_components} components"
            )
    snaps = [_snapshot(m) for m in models]
    try:
        results = _fit_loop(models, data, floors, cfg, names, callback)
    except BaseException:
        for m, snap in zip(models, snaps):
            _restore(m, snap)
        raise
    if log_summary:
        for name, r in zip(names, results):
            log_safeguard_summary(name, r.history)
    return results


def _fit_loop(models, data: list[_Data], floors, cfg: EMConfig, names, callback) -> list[FitResult]:
    results = []
    for c, (model, d) in enumerate(zip(models, data)):
        gen = torch.Generator().manual_seed(cfg.seed + 7919 * c)
        if cfg.mixture_schedule is not None:
            _resize_mixture(model, cfg.mixture_schedule[0], cfg)
        _initialise_with_restarts(model, d.x, d.lengths, cfg, floors[c], gen, data=d, name=names[c])
        results.append(
            FitResult(
                algorithm=cfg.algorithm, normalization=cfg.normalization, n_frames=d.n_frames, n_sequences=d.x.shape[0]
            )
        )
    stats = _e_step_many(models, data, cfg.algorithm)
    for c, s in enumerate(stats):
        head, _ = _read_back(s, None)
        _check_usable(head, data[c], names[c])
        results[c].initial_log_likelihood = head["log_lik"]
        results[c].n_sequences_used = int(head["n_seqs"])
        results[c].n_frames = int(head["n_frames"])
    active = [True] * len(models)
    t0 = time.perf_counter()
    stage = 0
    for it in range(1, cfg.n_iter + 1):
        split_now = (
            cfg.mixture_schedule is not None
            and stage + 1 < len(cfg.mixture_schedule)
            and it > 1
            and (it - 1) % cfg.split_every == 0
        )
        if split_now:
            stage += 1
        live = [c for c in range(len(models)) if active[c]]
        reports = dict(
            zip(
                live, m_update_many([models[c] for c in live], [stats[c] for c in live], cfg, [floors[c] for c in live])
            )
        )
        event = {}
        if split_now:
            for c in live:
                _resize_mixture(models[c], cfg.mixture_schedule[stage], cfg)
            event["split_to"] = cfg.mixture_schedule[stage]
        for c in live:
            stats[c] = None  # the old statistics are not needed any more
        for c, fresh in zip(live, _e_step_many([models[c] for c in live], [data[c] for c in live], cfg.algorithm)):
            stats[c] = fresh
        for c, model in enumerate(models):
            if not active[c]:
                continue
            rep_t = reports[c]
            head, rep = _read_back(stats[c], rep_t)
            _raise_non_finite(rep, it, names[c])
            rep.log(it, names[c])
            ll = head["log_lik"]
            if not math.isfinite(ll) or head["n_seqs"] == 0:
                raise NonFiniteError(
                    f"{names[c]}: total log-likelihood became non-finite ({ll}) after EM iteration {it}; stopping"
                )
            res = results[c]
            prev = res.log_likelihoods[-1] if res.log_likelihoods else res.initial_log_likelihood
            res.log_likelihoods.append(ll)
            res.n_iter = it
            res.n_sequences_used = int(head["n_seqs"])
            res.history.append(
                {
                    "iteration": it,
                    "log_likelihood": ll,
                    "per_frame": ll / max(res.n_frames, 1),
                    **rep.as_dict(),
                    **event,
                }
            )
            if callback is not None:
                callback(it, ll, rep) if len(models) == 1 else callback(c, it, ll, rep)
            more_stages = cfg.mixture_schedule is not None and stage + 1 < len(cfg.mixture_schedule)
            if not more_stages and abs(ll - prev) < cfg.tol and not split_now:
                res.converged = True
                active[c] = False
        if not any(active):
            break
    dt = (time.perf_counter() - t0) / max(1, max(r.n_iter for r in results))
    for r in results:
        r.seconds_per_iter = dt
    return results


def _check_usable(head: dict, data: _Data, name: str) -> None:
    """After the first E-step: some sequence must have a finite log-likelihood."""
    B = data.x.shape[0]
    if head["n_seqs"] == 0:
        raise ValueError(
            f"x: no usable sequence for {name}: none of the {B} sequences has a "
            "finite log-likelihood under the initialised model (too short for its "
            "topology, or emission densities that underflow: rescale the features)"
        )
    if head["n_seqs"] < data.n_used:
        log.warning(
            "%s: %d of %d sequences have log-likelihood -inf under the initialised model "
            "and are left out of the statistics",
            name,
            data.n_used - int(head["n_seqs"]),
            B,
        )


def _initialise_with_restarts(
    model, x, lengths, cfg: EMConfig, floor, gen, data: _Data | None = None, name: str = "model"
) -> None:
    if cfg.init == "none":
        return
    method = cfg.init
    if method == "auto":
        method = "left_right" if is_left_right(model) else "kmeans"
    if method == "left_right":
        # HInit style: uniform segmentation, then a few Viterbi (segmental k-means) passes
        initialize(model, x, lengths, method, floor, gen)
        if cfg.init_iter > 0:
            fit(
                model,
                x,
                lengths,
                config=EMConfig(
                    **{
                        **cfg.__dict__,
                        "algorithm": "viterbi",
                        "init": "none",
                        "tol": 0.0,
                        "n_iter": cfg.init_iter,
                        "n_init": 1,
                        "mixture_schedule": None,
                        "transition_pseudocount": 1.0,
                    }
                ),
                name=name,
                log_summary=False,
            )
        return
    if cfg.n_init == 1:
        initialize(model, x, lengths, method, floor, gen)
        return
    # random restarts: k-means init + a few EM iterations each, keep the best likelihood
    best, best_state = -math.inf, None
    short = EMConfig(
        **{**cfg.__dict__, "init": "none", "n_iter": max(cfg.init_iter, 1), "n_init": 1, "mixture_schedule": None}
    )
    d = (
        data
        if data is not None
        else _prepare_data(
            model, x, lengths, cfg.batch_size, missing=cfg.missing, model_name=None if name == "model" else name
        )
    )
    for r in range(cfg.n_init):
        initialize(model, x, lengths, method, floor, gen)
        if cfg.init_iter > 0:
            res = fit(model, x, lengths, config=short, name=name, log_summary=False)
            ll = res.log_likelihoods[-1]
        else:
            ll = _read_back(_e_step(model, d, cfg.algorithm), None)[0]["log_lik"]
        log.info("init restart %d/%d: log-likelihood %.4f", r + 1, cfg.n_init, ll)
        if ll > best or best_state is None:
            best, best_state = ll, _snapshot(model)
    _restore(model, best_state)


def _resize_mixture(model, n_components: int, cfg: EMConfig) -> None:
    M = getattr(model.emission, "n_components", None)
    if n_components == M:
        return
    try:
        model.emission = model.emission.split(n_components, cfg.split_perturb)
    except NotImplementedError as exc:
        raise ValueError(f"mixture_schedule: {exc}") from exc
    log.info("mixtures split from %s to %d components", M, n_components)
