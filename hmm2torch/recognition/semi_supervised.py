"""Semi-supervised embedded training of the place models: runs with their label sequence,
runs with labels on some frames only and unlabelled runs re-estimate the models together.

Each run is ``(x (T, D), frame_labels, label_sequence)``:

* with a label sequence, the run is aligned on the linear network of that sequence (embedded
  training, :mod:`~hmm2torch.recognition.embedded`), its labelled frames clamped to their
  model; fully labelled, the clamp fixes every boundary, so the statistics are exactly those of
  segment EM on the run's segments;
* without one, on the free grammar network of all place models, labelled frames clamped.

``frame_labels (T,)`` long: the index into ``labels`` of each frame's model (-1: unlabelled),
or None. The clamp is ``hmm2torch.training.semi_supervised``'s: at a labelled frame, the
composite states of other models get emission log-density -inf, inside the ordinary
forward-backward. Counts go back to the members along the network's routes, as in embedded
training; the member M-steps are ``training.em.m_step``.
"""

from __future__ import annotations

import logging
import time
from typing import Mapping, NamedTuple, Sequence

import numpy as np
import torch
from torch import Tensor

from .. import inference
from ..model import HMM2
from ..training.em import EMConfig, compute_floor, m_step, new_stats
from ..training.semi_supervised import allowed_states, clamp_log_obs
from .embedded import _route
from .grammar import Grammar, sequence_grammar
from .network import Network, compile_network

__all__ = ["LabelledRun", "SemiSupervisedResult", "frame_labels", "network_statistics", "semi_supervised_fit"]

log = logging.getLogger("hmm2torch.recognition")


class LabelledRun(NamedTuple):
    """One training run: frames (T, D); frame_labels (T,) long index into the models' labels
    (-1: unlabelled) or None; label_sequence (its consecutive labels) or None."""

    x: Tensor
    frame_labels: Tensor | None = None
    label_sequence: Sequence[str] | None = None


class SemiSupervisedResult(NamedTuple):
    """log_likelihoods[k]: total (clamped) log-likelihood of the runs in pass k, before its
    M-step; runs used (finite log-likelihood) in the last pass; seconds per pass."""

    log_likelihoods: list[float]
    n_runs: int
    seconds_per_iter: float


def frame_labels(segments: Sequence, n_frames: int, labels: Sequence[str]) -> Tensor:
    """(T,) long: the index in ``labels`` of each frame's segment label (segments: objects
    with ``start``, ``end``, ``label``), -1 where no segment
    covers the frame."""
    index = {name: i for i, name in enumerate(labels)}
    out = torch.full((n_frames,), -1, dtype=torch.long)
    for s in segments:
        if s.label not in index:
            raise ValueError(f"segments: label {s.label!r} has no model (known: {list(labels)})")
        out[max(s.start, 0) : min(s.end, n_frames)] = index[s.label]
    return out


@torch.no_grad()
def network_statistics(
    net: Network,
    models: Mapping[str, HMM2],
    x: Tensor,
    labels_of_frames: Tensor | None,
    stats: dict,
    weight: float = 1.0,
) -> float:
    """Accumulate one run's statistics on the compiled network ``net`` into ``stats`` (name ->
    HMM2Stats of each member), its frames clamped by ``labels_of_frames (T,)`` (indices into
    ``net.labels``, -1: unlabelled; None: no clamp). Returns the run's (clamped)
    log-likelihood; -inf: impossible under the clamp, nothing accumulated. ``weight``: the
    factor on the run's expected counts (1: plain EM; below 1 an unlabelled run counts less)."""
    model = net.model
    T = x.shape[0]
    xb = x[None].to(dtype=model.dtype, device=model.device)
    log_obs = model.emission.log_prob(xb)
    if labels_of_frames is not None:
        if tuple(labels_of_frames.shape) != (T,):
            raise ValueError(f"frame_labels: expected shape ({T},), got {tuple(labels_of_frames.shape)}")
        allowed = allowed_states(labels_of_frames.long()[None], net.model_of_state)
        log_obs = clamp_log_obs(log_obs, allowed.to(log_obs.device))
    counts = inference.expected_counts(model.log_params(), log_obs, torch.tensor([T]))
    ll = float(counts.log_lik[0])
    if not np.isfinite(ll):
        return ll
    N = model.n_states
    s = model.structure
    tk = ((s.triples[:, 0] * N + s.triples[:, 1]) * N + s.triples[:, 2]).numpy()
    pk = (s.pairs[:, 0] * N + s.pairs[:, 1]).numpy()
    c64 = lambda t: weight * t.double().cpu().numpy()  # noqa: E731
    _route(net.routes["trans2"], tk, c64(counts.triple_counts), net, stats, models)
    _route(net.routes["start"], np.arange(N), c64(counts.start_counts), net, stats, models)
    _route(net.routes["trans1"], pk, c64(counts.trans1_counts), net, stats, models)
    _route(net.routes["exit1"], np.arange(N), c64(counts.end1_counts), net, stats, models)
    _route(net.routes["exit2"], pk, c64(counts.end2_counts), net, stats, models)
    gamma = weight * counts.state_posteriors[0].double().cpu()  # (T, N)
    frames = x.double().cpu()
    for m, name in enumerate(net.labels):
        cols = torch.nonzero(net.model_of_state == m).flatten()
        g = torch.zeros(T, net.member_sizes[m], dtype=torch.float64)
        g.index_add_(1, net.local_state[cols], gamma[:, cols])
        use = g.sum(1) > 1e-12
        member = models[name]
        member.emission.accumulate(stats[name].emission, frames[use].to(member.dtype), g[use].to(member.device))
        st = stats[name]
        st.log_lik += ll
        st.n_frames += float(use.sum())
        st.n_seqs += 1.0
    return ll


def _remap(frame_idx: Tensor | None, from_labels: Sequence[str], to_labels: Sequence[str]) -> Tensor | None:
    """Frame labels as indices of ``from_labels`` -> indices of ``to_labels`` (-1 where the
    label is not among them: such a frame cannot be explained, the run is impossible)."""
    if frame_idx is None:
        return None
    pos = {n: i for i, n in enumerate(to_labels)}
    table = torch.tensor([pos.get(n, -2) for n in from_labels] + [-1], dtype=torch.long)
    out = table[frame_idx.long().clamp_min(-1)]
    return out


def semi_supervised_iteration(
    models: Mapping[str, HMM2],
    grammar: Grammar,
    runs: Sequence[LabelledRun],
    cfg: EMConfig,
    floor,
    iteration: int,
    unlabelled_weight: float = 1.0,
) -> tuple[float, int]:
    """One pass: every run's statistics (label-sequence network or the free grammar's, frames
    clamped), then each member's M-step. Returns (total log-likelihood, runs used)."""
    labels = list(models)
    free = compile_network(grammar, models)
    stats = {name: new_stats(m) for name, m in models.items()}
    total, used = 0.0, 0
    for run in runs:
        if run.label_sequence is not None:
            net = compile_network(sequence_grammar(list(run.label_sequence)), models)
        else:
            net = free
        idx = _remap(run.frame_labels, labels, net.labels)
        if idx is not None and bool((idx < -1).any()):
            continue  # a labelled frame of a model this network does not hold
        weight = 1.0 if run.label_sequence is not None or run.frame_labels is not None else unlabelled_weight
        ll = network_statistics(net, models, run.x, idx, stats, weight)
        if np.isfinite(ll):
            total += ll
            used += 1
    log.info("semi-supervised iteration %d: log-likelihood %.3f over %d runs", iteration + 1, total, used)
    for name, m in models.items():
        if float(stats[name].n_seqs) > 0:
            m_step(
                m, stats[name], cfg, floor.to(m.dtype) if floor is not None else None, iteration=iteration, name=name
            )
    return total, used


def semi_supervised_fit(
    models: Mapping[str, HMM2],
    grammar: Grammar,
    runs: Sequence[LabelledRun],
    n_iter: int = 2,
    config: EMConfig | None = None,
    unlabelled_weight: float = 1.0,
    **kw,
) -> SemiSupervisedResult:
    """Re-estimate ``models`` (name -> HMM2, ``end="exit"``) in place on ``runs``; unlabelled
    runs and runs without a label sequence are decoded by ``grammar``'s network of all the
    models. ``unlabelled_weight`` in (0, 1]: the factor on the expected counts of runs without
    any label (1: plain EM). ``config`` / keyword arguments: EMConfig fields (normalization,
    variance_floor, ...)."""
    w = unlabelled_weight
    if isinstance(w, bool) or not isinstance(w, (int, float)) or not 0.0 < float(w) <= 1.0:
        raise ValueError(f"unlabelled_weight: expected a number in (0, 1], got {w!r}")
    if isinstance(n_iter, bool) or not isinstance(n_iter, int) or n_iter < 1:
        raise ValueError(f"n_iter: expected a positive integer, got {n_iter!r}")
    if not runs:
        raise ValueError("runs: no training runs")
    for k, run in enumerate(runs):
        if run.label_sequence is not None and set(run.label_sequence) - set(models):
            raise ValueError(
                f"runs: run {k} uses labels {sorted(set(run.label_sequence) - set(models))} without a model"
            )
        if run.frame_labels is not None and tuple(run.frame_labels.shape) != (run.x.shape[0],):
            raise ValueError(
                f"runs: run {k}: frame_labels of shape {tuple(run.frame_labels.shape)} for {run.x.shape[0]} frames"
            )
    cfg = config or EMConfig(**kw)
    allx = torch.cat([r.x for r in runs]).double()
    floor = compute_floor(allx[None], torch.tensor([allx.shape[0]]), cfg)
    lls, t0, used = [], time.perf_counter(), 0
    for it in range(n_iter):
        total, used = semi_supervised_iteration(models, grammar, runs, cfg, floor, it, float(w))
        lls.append(total)
    return SemiSupervisedResult(lls, used, (time.perf_counter() - t0) / n_iter)
