"""Semi-supervised EM: sequences with known states on some frames (momentuHMM's
``knownStates``) train together with unlabelled ones.

A labelled frame clamps the state: the emission log-density of every state outside the
frame's allowed set is set to -inf at that frame, and the ordinary forward-backward runs on
those densities, so the posteriors put zero mass off the allowed states and the statistics
of unlabelled frames are the usual ones. A frame's label is a *group* index (``-1``:
unlabelled); ``state_group (N,)`` maps each state to its group: the state itself for one HMM2
(``state_group = arange(N)``), the member model of each composite state for a recognition
network (``hmm2torch.recognition.semi_supervised``). With every frame labelled by its state,
the posteriors are the one-hot paths and one EM step is the supervised (complete-data)
maximum-likelihood estimate.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any, List, Optional, Sequence

import numpy as np
import torch
from torch import Tensor

from .. import inference
from ..validation import check_sequences
from .em import EMConfig, FitResult, compute_floor, m_step, new_stats
from .stats import HMM2Stats

__all__ = [
    "PSEUDO_LABELS",
    "VARIANCE_POOLS",
    "SemiSupervisedConfig",
    "TiedMeans",
    "allowed_states",
    "check_prior_weight",
    "check_share",
    "check_tied_means",
    "check_weight",
    "clamp_log_obs",
    "clamped_accumulate",
    "fit_semi_supervised",
    "labelled_runs",
    "pass_weights",
]

log = logging.getLogger("hmm2torch.training")


PSEUDO_LABELS = ("none", "sequence")
VARIANCE_POOLS = ("all", "model")


@dataclass
class TiedMeans:
    """Place models whose states share their means in some features: ``models`` (two or more
    place labels, each of the same number of states), ``features`` (feature names of the track's
    pipeline output, e.g. ``roll`` and ``d_roll``)."""

    models: List[str] = field(default_factory=list)
    features: List[str] = field(default_factory=list)


def check_tied_means(groups: Any) -> list[tuple[list[str], list[str]]]:
    """``tie_means`` (TiedMeans or mappings with ``models`` and ``features``) as (models,
    features) lists; ValueError naming ``tie_means`` unless each group names two or more distinct
    models and one or more distinct features, and no model is in two groups."""
    out, seen = [], set()
    for k, g in enumerate(groups or []):
        models = g.get("models") if isinstance(g, dict) else getattr(g, "models", None)
        feats = g.get("features") if isinstance(g, dict) else getattr(g, "features", None)
        models = [str(m) for m in (models or [])]
        feats = [str(f) for f in (feats or [])]
        if len(set(models)) < 2 or len(set(models)) != len(models):
            raise ValueError(f"tie_means[{k}].models: expected two or more distinct place models, got {models}")
        if not feats or len(set(feats)) != len(feats):
            raise ValueError(f"tie_means[{k}].features: expected one or more distinct feature names, got {feats}")
        if seen & set(models):
            raise ValueError(f"tie_means[{k}].models: {sorted(seen & set(models))} already in an earlier group")
        seen |= set(models)
        out.append((models, feats))
    return out


@dataclass
class SemiSupervisedConfig:
    """The recognition job's semi-supervised training (``recognition.semi_supervised``).

    ``labelled_fraction``: the share of the training runs whose labels are used (at least one
    run; 1.0: every run, the ordinary supervised training, which then runs unchanged); the
    other runs are decoded by the network of all place models. ``n_iter``: semi-supervised EM
    passes over all training runs after the place models are trained on the labelled runs'
    segments. ``unlabelled_weight`` in [0, 1]: the factor on the unlabelled runs' expected
    counts (1: plain EM; 0: the unlabelled runs are not used); ``unlabelled_weight_end``: the
    factor of the last pass, the passes between going linearly (None: every pass
    ``unlabelled_weight``). ``pseudo_labels``: ``"none"``, each unlabelled run aligned on the
    free network of all place models (soft over every label sequence); ``"sequence"``, each
    pass decodes it on that network (Viterbi) and aligns it on the linear network of its
    decoded label sequence (soft boundaries, as a labelled run). ``entry_penalty``: the
    log-weight per model entry of the free network that aligns or decodes the unlabelled runs
    (0: the models' own probabilities). ``confidence_keep`` in (0, 1]: the share of the
    unlabelled runs used in each pass, the most confident first (the per-frame log posterior
    of the run's best path on that network); ``confidence_keep_end``: the share of the last
    pass, the passes between going linearly (None: every pass ``confidence_keep``; a growing
    share takes the most confident runs first). ``variance_prior`` >= 0: the weight, in frames,
    of a prior on each state's variance toward the place models' pooled within-state variance
    (0: maximum likelihood; very large: one variance tied over all states); ``variance_pool``:
    that pooled variance over the states of every place model (``"all"``) or of each model
    alone (``"model"``: very large ties one variance over each model's states). ``tie_means``:
    groups of place models (:class:`TiedMeans`) whose states share their means in the named
    features in every pass's M-step (state k of each model of a group: the occupancy-weighted
    mean of the group's state k; empty: none tied). ``seed``: which runs are labelled."""

    labelled_fraction: float = 1.0
    n_iter: int = 2
    unlabelled_weight: float = 1.0
    unlabelled_weight_end: Optional[float] = None
    pseudo_labels: str = "none"
    entry_penalty: float = 0.0
    confidence_keep: float = 1.0
    confidence_keep_end: Optional[float] = None
    variance_prior: float = 0.0
    variance_pool: str = "all"
    tie_means: List[TiedMeans] = field(default_factory=list)
    seed: int = 0

    def __post_init__(self) -> None:
        f = self.labelled_fraction
        if isinstance(f, bool) or not isinstance(f, (int, float)) or not 0.0 < float(f) <= 1.0:
            raise ValueError(f"labelled_fraction: expected a number in (0, 1], got {f!r}")
        check_weight("unlabelled_weight", self.unlabelled_weight)
        if self.unlabelled_weight_end is not None:
            check_weight("unlabelled_weight_end", self.unlabelled_weight_end)
        if isinstance(self.n_iter, bool) or not isinstance(self.n_iter, int) or self.n_iter < 0:
            raise ValueError(f"n_iter: expected a non-negative integer, got {self.n_iter!r}")
        if self.pseudo_labels not in PSEUDO_LABELS:
            raise ValueError(f"pseudo_labels: expected one of {list(PSEUDO_LABELS)}, got {self.pseudo_labels!r}")
        p = self.entry_penalty
        if isinstance(p, bool) or not isinstance(p, (int, float)) or not (math.isfinite(p) and p <= 700.0):
            raise ValueError(f"entry_penalty: expected a finite number <= 700 (a log-weight), got {p!r}")
        k = self.confidence_keep
        if isinstance(k, bool) or not isinstance(k, (int, float)) or not 0.0 < float(k) <= 1.0:
            raise ValueError(f"confidence_keep: expected a number in (0, 1], got {k!r}")
        if self.confidence_keep_end is not None:
            check_share("confidence_keep_end", self.confidence_keep_end)
        check_prior_weight("variance_prior", self.variance_prior)
        if self.variance_pool not in VARIANCE_POOLS:
            raise ValueError(f"variance_pool: expected one of {list(VARIANCE_POOLS)}, got {self.variance_pool!r}")
        check_tied_means(self.tie_means)

    @property
    def active(self) -> bool:
        return float(self.labelled_fraction) < 1.0


def check_weight(name: str, w: Any) -> float:
    """``w`` as a float in [0, 1], else ValueError naming ``name``."""
    if isinstance(w, bool) or not isinstance(w, (int, float)) or not 0.0 <= float(w) <= 1.0:
        raise ValueError(f"{name}: expected a number in [0, 1], got {w!r}")
    return float(w)


def check_share(name: str, k: Any) -> float:
    """``k`` as a float in (0, 1], else ValueError naming ``name``."""
    if isinstance(k, bool) or not isinstance(k, (int, float)) or not 0.0 < float(k) <= 1.0:
        raise ValueError(f"{name}: expected a number in (0, 1], got {k!r}")
    return float(k)


def check_prior_weight(name: str, w: Any) -> float:
    """``w`` as a finite float >= 0, else ValueError naming ``name``."""
    if isinstance(w, bool) or not isinstance(w, (int, float)) or not (math.isfinite(w) and w >= 0.0):
        raise ValueError(f"{name}: expected a finite number >= 0 (a weight in frames), got {w!r}")
    return float(w)


def pass_weights(first: float, last: float | None, n_iter: int) -> list[float]:
    """The unlabelled runs' weight in each of ``n_iter`` passes: linear from ``first`` to
    ``last`` (None: ``first`` throughout; one pass: ``first``)."""
    if last is None or n_iter <= 1:
        return [float(first)] * n_iter
    return [float(first) + (float(last) - float(first)) * k / (n_iter - 1) for k in range(n_iter)]


def labelled_runs(
    run_ids: Sequence[str], fraction: float, seed: int, labels_of_run: Sequence[set] | None = None
) -> list[str]:
    """The ``max(1, round(fraction * n))`` run ids whose labels are kept, drawn without
    replacement by ``seed``, returned in their original order. ``labels_of_run``: the labels
    each run holds; then, in the same random order, runs are added until every label of any
    run is held by a labelled one (a labeller labels at least one example of each class)."""
    n = len(run_ids)
    if n == 0:
        raise ValueError("run_ids: no training runs")
    if labels_of_run is not None and len(labels_of_run) != n:
        raise ValueError(f"labels_of_run: expected {n} entries, got {len(labels_of_run)}")
    k = min(n, max(1, int(round(float(fraction) * n))))
    order = np.random.default_rng(seed).permutation(n).tolist()
    pick = set(order[:k])
    if labels_of_run is not None:
        every = set().union(*labels_of_run)
        held = set().union(*(labels_of_run[i] for i in pick))
        for i in order[k:]:
            if held >= every:
                break
            if labels_of_run[i] - held:
                pick.add(i)
                held |= labels_of_run[i]
    return [r for i, r in enumerate(run_ids) if i in pick]


def allowed_states(frame_labels: Tensor, state_group: Tensor) -> Tensor:
    """frame_labels (..., T) long (a group index, -1: unlabelled), state_group (N,) long ->
    (..., T, N) bool: the states each frame may be in."""
    if frame_labels.dtype not in (torch.int32, torch.int64):
        raise ValueError(f"frame_labels: expected an integer tensor, got {frame_labels.dtype}")
    n_groups = int(state_group.max()) + 1 if state_group.numel() else 0
    bad = (frame_labels < -1) | (frame_labels >= n_groups)
    if bool(bad.any()):
        raise ValueError(
            f"frame_labels: group {int(frame_labels[bad][0])} is not -1 (unlabelled) or a group in [0, {n_groups})"
        )
    sg = state_group.to(frame_labels.device)
    return (frame_labels[..., None] < 0) | (frame_labels[..., None] == sg)


def clamp_log_obs(log_obs: Tensor, allowed: Tensor | None) -> Tensor:
    """log_obs (B, T, N) with -inf where ``allowed (B, T, N)`` is False (None: unchanged)."""
    if allowed is None:
        return log_obs
    if tuple(allowed.shape) != tuple(log_obs.shape):
        raise ValueError(f"allowed: expected shape {tuple(log_obs.shape)}, got {tuple(allowed.shape)}")
    return torch.where(allowed, log_obs, torch.full_like(log_obs, float("-inf")))


@torch.no_grad()
def clamped_accumulate(model, stats: HMM2Stats, x: Tensor, lengths: Tensor, allowed: Tensor | None) -> Tensor:
    """Baum-Welch statistics of a padded batch ``x (B, T, D)`` with the states clamped to
    ``allowed (B, T, N)`` added to ``stats`` (in place), as ``training.em.accumulate`` adds
    them; sequences the clamp makes impossible (log-likelihood -inf) contribute nothing.
    Returns the (B,) clamped log-likelihoods."""
    x, lengths = check_sequences(x, lengths, model.emission.n_features, model.dtype, model.device)
    valid = torch.arange(x.shape[1], device=x.device)[None, :] < lengths[:, None]
    x = torch.where(valid[..., None], x, torch.zeros_like(x))
    B, T, D = x.shape
    N = model.n_states
    scores = model.emission.score(x)
    log_obs = clamp_log_obs(scores.log_prob, allowed)
    counts = inference.expected_counts(model.log_params(), log_obs, lengths)
    log_lik = counts.log_lik.double()
    stats.start += counts.start_counts
    stats.trans1 += model.structure_on(model.device).dense_pairs(counts.trans1_counts)
    stats.trans2 += counts.triple_counts
    stats.end1 += counts.end1_counts
    stats.end2 += counts.end2_counts
    usable = torch.isfinite(log_lik)
    gamma = torch.where(usable[:, None, None], counts.state_posteriors, torch.zeros_like(counts.state_posteriors))
    stats.log_lik += torch.where(usable, log_lik, torch.zeros_like(log_lik)).sum()
    stats.n_frames += torch.where(usable, lengths, torch.zeros_like(lengths)).sum().double()
    stats.n_seqs += usable.sum().double()
    model.emission.accumulate(stats.emission, x.reshape(B * T, D), gamma.reshape(B * T, N).double(), scores)
    return log_lik


def fit_semi_supervised(
    model,
    x: Tensor,
    lengths: Tensor,
    state_labels: Tensor,
    n_iter: int = 10,
    config: EMConfig | None = None,
    **kw: Any,
) -> FitResult:
    """EM of one HMM2 in place on ``x (B, T, D)`` with known states ``state_labels (B, T)``
    (long; -1 where unknown, padding ignored): labelled frames clamp the state, the rest is
    Baum-Welch. The model starts from its current parameters (no initialisation).
    ``config`` / keyword arguments: the M-step fields of ``EMConfig`` (normalization,
    variance_floor, min_occupancy, transition_pseudocount, ...). ``log_likelihoods[k]``: the
    clamped log-likelihood before the k-th M-step."""
    if isinstance(n_iter, bool) or not isinstance(n_iter, int) or n_iter < 1:
        raise ValueError(f"n_iter: expected a positive integer, got {n_iter!r}")
    cfg = config or EMConfig(**kw)
    x, lengths = check_sequences(x, lengths, model.emission.n_features, model.dtype, model.device)
    if tuple(state_labels.shape) != tuple(x.shape[:2]):
        raise ValueError(f"state_labels: expected shape {tuple(x.shape[:2])}, got {tuple(state_labels.shape)}")
    allowed = allowed_states(state_labels.to(model.device).long(), torch.arange(model.n_states))
    floor = compute_floor(x, lengths, cfg)
    res = FitResult(algorithm="baum_welch", normalization=cfg.normalization, n_sequences=int(x.shape[0]))
    for it in range(n_iter):
        stats = new_stats(model)
        clamped_accumulate(model, stats, x, lengths, allowed)
        res.log_likelihoods.append(float(stats.log_lik))
        res.n_frames = int(stats.n_frames)
        res.n_sequences_used = int(stats.n_seqs)
        if float(stats.n_seqs) == 0:
            raise ValueError("state_labels: no sequence is possible under its clamped states")
        m_step(model, stats, cfg, floor.to(model.dtype) if floor is not None else None, iteration=it)
        res.n_iter = it + 1
    return res
