"""Semi-supervised embedded training of the place models: runs with their label sequence,
runs with labels on some frames only and unlabelled runs re-estimate the models together.

Each run is ``(x (T, D), frame_labels, label_sequence)``:

* with a label sequence, the run is aligned on the linear network of that sequence (embedded
  training, :mod:`~hmm2torch.recognition.embedded`), its labelled frames clamped to their
  model; fully labelled, the clamp fixes every boundary, so the statistics are exactly those of
  segment EM on the run's segments;
* without one, on the free grammar network of all place models, labelled frames clamped.

A run with no label at all (unlabelled) can instead be self-trained: each pass decodes it on
the free network (Viterbi, :func:`decode_with_confidence`) and aligns it on the linear network
of the decoded label sequence (``pseudo_labels="sequence"``: the posteriors stay soft within
that sequence); only the most confident share of the unlabelled runs may be used
(``confidence_keep``, a share that may grow from pass to pass), their counts weighted by a
factor that may change from pass to pass.

With few labelled runs a state's variances rest on a few segments (many at the variance
floor); ``variance_prior`` adds, before each M-step, that many pseudo-frames to every state
(and mixture component) of every model, at the state's own mean and with the place models'
pooled within-state variance (of all models' states, or with ``variance_pool="model"`` of the
model's own states): the means stay the maximum-likelihood ones, each variance becomes
``(n var + w pooled) / (n + w)`` for a state of occupancy ``n`` (a conjugate prior of weight
``w``; mixture weights get ``w`` pseudo-counts per component).

``tied_means`` (groups of models and feature columns) ties, before each M-step, the means of
state k of every model of a group in those features to the group's occupancy-weighted mean of
state k (over the models and their mixture components); each (co)variance becomes its own
frames' scatter about the tied mean, the other features keep their own estimates.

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
from ..training.semi_supervised import (
    PSEUDO_LABELS,
    VARIANCE_POOLS,
    allowed_states,
    check_prior_weight,
    check_share,
    check_weight,
    clamp_log_obs,
    pass_weights,
)
from ..training.stats import HMM2Stats
from .decode import recognize
from .embedded import _route, label_sequence
from .grammar import Grammar, sequence_grammar
from .network import Network, compile_network

__all__ = [
    "Decoded",
    "LabelledRun",
    "SemiSupervisedResult",
    "decode_with_confidence",
    "frame_labels",
    "most_confident",
    "network_statistics",
    "semi_supervised_fit",
    "semi_supervised_iteration",
    "tie_mean_statistics",
    "variance_prior_statistics",
]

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
    penalties: bool = False,
) -> float:
    """Accumulate one run's statistics on the compiled network ``net`` into ``stats`` (name ->
    HMM2Stats of each member), its frames clamped by ``labels_of_frames (T,)`` (indices into
    ``net.labels``, -1: unlabelled; None: no clamp). Returns the run's (clamped)
    log-likelihood; -inf: impossible under the clamp, nothing accumulated. ``weight``: the
    factor on the run's expected counts (1: plain EM; below 1 an unlabelled run counts less).
    ``penalties``: align on the network's decoding weights (its entry penalty and grammar
    scale; the log-likelihood returned is then that of those weights)."""
    model = net.model
    T = x.shape[0]
    xb = x[None].to(dtype=model.dtype, device=model.device)
    log_obs = model.emission.log_prob(xb)
    if labels_of_frames is not None:
        if tuple(labels_of_frames.shape) != (T,):
            raise ValueError(f"frame_labels: expected shape ({T},), got {tuple(labels_of_frames.shape)}")
        allowed = allowed_states(labels_of_frames.long()[None], net.model_of_state)
        log_obs = clamp_log_obs(log_obs, allowed.to(log_obs.device))
    params = net.decode_params if penalties else model.log_params()
    counts = inference.expected_counts(params, log_obs, torch.tensor([T]))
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


class Decoded(NamedTuple):
    """An unlabelled run decoded on the free network: its label sequence (consecutive labels,
    repeats merged) and its confidence, the per-frame log posterior of its best path,
    ``(log p(x, best path) - log p(x)) / T`` on that network (<= 0; 0: one path explains it)."""

    label_sequence: list[str]
    confidence: float


@torch.no_grad()
def decode_with_confidence(net: Network, x: Tensor) -> Decoded:
    """The best path of one run ``x (T, D)`` on ``net`` (its decoding weights, as
    :func:`~hmm2torch.recognition.decode.recognize`) and the path's per-frame log posterior."""
    model = net.model
    T = x.shape[0]
    xb = x[None].to(dtype=model.dtype, device=model.device)
    lengths = torch.tensor([T])
    rec = recognize(net, xb, lengths)
    log_px = float(inference.log_likelihood(net.decode_params, model.emission.log_prob(xb), lengths)[0])
    best = float(rec.log_prob[0])
    confidence = (best - log_px) / T if np.isfinite(best) and np.isfinite(log_px) else float("-inf")
    return Decoded(label_sequence(rec.segments[0]), min(confidence, 0.0))


def most_confident(decoded: Mapping[int, Decoded], keep: float) -> list[int]:
    """The ``max(1, round(keep * n))`` run indices of ``decoded`` with the highest confidence
    (ties: the earlier run), in their original order; runs with no finite path are never kept."""
    finite = [k for k, d in decoded.items() if np.isfinite(d.confidence)]
    if not finite:
        return []
    n = min(len(finite), max(1, int(round(float(keep) * len(decoded)))))
    ranked = sorted(finite, key=lambda k: (-decoded[k].confidence, k))
    return sorted(ranked[:n])


@torch.no_grad()
def variance_prior_statistics(
    stats: Mapping[str, HMM2Stats], weight: float, pool: str = "all"
) -> dict[str, Tensor] | None:
    """Add the variance prior's pseudo-statistics to the Gaussian emission statistics of every
    model in ``stats`` (name -> HMM2Stats; in place): to each state and component of occupancy
    ``n > 0``, ``weight`` frames at its mean ``sum_x / n`` with a pooled within-state
    (co)variance, ``sum over states of (sum_xx - n mean mean') / sum of n``, (D,) diagonal /
    spherical or (D, D) full, pooled over the states of every model (``pool="all"``) or of the
    state's own model only (``pool="model"``). Returns name -> the pooled variance that model's
    states were shrunk toward (None: weight 0 or nothing accumulated, the statistics unchanged)."""
    weight = check_prior_weight("variance_prior", weight)
    if pool not in VARIANCE_POOLS:
        raise ValueError(f"variance_pool: expected one of {list(VARIANCE_POOLS)}, got {pool!r}")
    if weight == 0.0:
        return None
    ems = {}
    for name, st in stats.items():
        em = st.emission
        if not {"occupancy", "sum_x", "sum_xx"} <= set(em):
            raise ValueError(
                f"variance_prior: model {name!r} has no Gaussian emission statistics "
                f"(occupancy, sum_x, sum_xx; got {sorted(em)}); set variance_prior to 0"
            )
        ems[name] = em
    scatters: dict[str, tuple[Tensor, float]] = {}  # name -> (within-state scatter, occupancy)
    for name, em in ems.items():
        n = em["occupancy"]  # (N, M)
        live = n > 0
        if not bool(live.any()):
            continue
        nl = n[live]
        mean = em["sum_x"][live] / nl[:, None]  # (L, D)
        if em["sum_xx"].dim() == 4:  # full: (N, M, D, D)
            sc = (em["sum_xx"][live] - nl[:, None, None] * mean[:, :, None] * mean[:, None, :]).sum(0)
        else:
            sc = (em["sum_xx"][live] - nl[:, None] * mean * mean).clamp_min(0.0).sum(0)
        scatters[name] = (sc, float(nl.sum()))
    total = sum(t for _, t in scatters.values())
    if not scatters or total <= 0.0:
        return None
    if pool == "all":
        every = sum(sc for sc, _ in scatters.values()) / total
        pooled = {name: every for name in scatters}
    else:
        pooled = {name: sc / t for name, (sc, t) in scatters.items() if t > 0.0}
    for name, target in pooled.items():
        em = ems[name]
        n = em["occupancy"]
        live = n > 0
        mean = em["sum_x"][live] / n[live][:, None]
        if em["sum_xx"].dim() == 4:
            second = target[None] + mean[:, :, None] * mean[:, None, :]
        else:
            second = target[None] + mean * mean
        em["sum_xx"][live] += weight * second
        em["sum_x"][live] += weight * mean
        em["occupancy"][live] += weight
    return pooled


@torch.no_grad()
def tie_mean_statistics(
    stats: Mapping[str, HMM2Stats], groups: Sequence[tuple[Sequence[str], Sequence[int]]]
) -> dict[str, Tensor]:
    """Tie the means of the Gaussian emission statistics in ``stats`` (name -> HMM2Stats; in
    place) for each group ``(model names, feature columns)``: in the group's columns, every
    component of state k of every model gets the mean ``sum over the group's models and
    components of sum_x / the same sum of occupancy`` (the maximum-likelihood mean shared
    under equal variances), and ``sum_xx`` becomes its scatter about that mean plus the mean's
    square, so the M-step's (co)variance is the component's own scatter about the tied mean.
    Models of a group absent from ``stats`` are skipped; the models present must have the same
    number of states. Returns ``"<first model>"`` -> the (N, F) tied means of each group tied
    (states without occupancy keep their own statistics)."""
    tied: dict[str, Tensor] = {}
    for models, cols in groups:
        present = [m for m in models if m in stats]
        if len(present) < 2 or not len(cols):
            continue
        ems = []
        for name in present:
            em = stats[name].emission
            if not {"occupancy", "sum_x", "sum_xx"} <= set(em):
                raise ValueError(
                    f"tie_means: model {name!r} has no Gaussian emission statistics "
                    f"(occupancy, sum_x, sum_xx; got {sorted(em)})"
                )
            ems.append(em)
        shapes = {tuple(em["sum_x"].shape[:1]) for em in ems}
        if len(shapes) != 1:
            raise ValueError(f"tie_means: models {present} differ in their number of states ({sorted(shapes)})")
        D = ems[0]["sum_x"].shape[-1]
        idx = torch.as_tensor(list(cols), dtype=torch.long)
        if bool(((idx < 0) | (idx >= D)).any()):
            raise ValueError(f"tie_means: feature columns {list(cols)} out of range for {D} features")
        occ = sum(em["occupancy"].sum(1) for em in ems)  # (N,)
        sx = sum(em["sum_x"][..., idx].sum(1) for em in ems)  # (N, F)
        live = occ > 0
        mean = torch.where(live[:, None], sx / torch.where(live, occ, torch.ones_like(occ))[:, None], sx)
        for em in ems:
            n = em["occupancy"]  # (N, M)
            own = em["sum_x"]  # (N, M, D)
            new = own.clone()
            use = (live[:, None] & (n > 0))[..., None]  # (N, M, 1)
            new[..., idx] = torch.where(use, n[..., None] * mean[:, None, :], own[..., idx])
            mu = new / torch.where(n > 0, n, torch.ones_like(n))[..., None]
            shift = new - own  # nonzero in the tied columns only
            # sum_xx' = sum_xx - s mu' - mu s' + 2 n mu mu' = sum_xx + (new - s) mu' + mu (new - s)'
            if em["sum_xx"].dim() == 4:
                em["sum_xx"] += shift[..., :, None] * mu[..., None, :] + mu[..., :, None] * shift[..., None, :]
            else:
                em["sum_xx"] += 2.0 * shift * mu
            em["sum_x"].copy_(new)
        tied[present[0]] = mean
    return tied


def semi_supervised_iteration(
    models: Mapping[str, HMM2],
    grammar: Grammar,
    runs: Sequence[LabelledRun],
    cfg: EMConfig,
    floor,
    iteration: int,
    unlabelled_weight: float = 1.0,
    pseudo_labels: str = "none",
    entry_penalty: float = 0.0,
    confidence_keep: float = 1.0,
    variance_prior: float = 0.0,
    variance_pool: str = "all",
    tied_means: Sequence[tuple[Sequence[str], Sequence[int]]] = (),
) -> tuple[float, int]:
    """One pass: every run's statistics (label-sequence network or the free grammar's, frames
    clamped), then each member's M-step. Unlabelled runs (no label at all): weighted by
    ``unlabelled_weight`` (0: left out); with ``confidence_keep`` below 1 only that share of
    them, the most confident on the free network; with ``pseudo_labels="sequence"`` each on
    the network of its decoded label sequence. The free network carries ``entry_penalty``.
    ``variance_prior``: the weight in frames of the prior toward the pooled within-state
    variance (:func:`variance_prior_statistics`; 0: maximum likelihood), pooled over every
    model's states (``variance_pool="all"``) or each model's own (``"model"``).
    ``tied_means``: (model names, feature columns) groups whose state means are tied before
    the prior (:func:`tie_mean_statistics`; empty: none). Returns (total log-likelihood, runs
    used)."""
    if pseudo_labels not in PSEUDO_LABELS:
        raise ValueError(f"pseudo_labels: expected one of {list(PSEUDO_LABELS)}, got {pseudo_labels!r}")
    labels = list(models)
    free = compile_network(grammar, models, entry_penalty=float(entry_penalty))
    penalised = float(entry_penalty) != 0.0
    unlabelled = {k for k, r in enumerate(runs) if r.label_sequence is None and r.frame_labels is None}
    decoded: dict[int, Decoded] = {}
    use = set(unlabelled) if unlabelled_weight > 0 else set()
    if use and (pseudo_labels == "sequence" or confidence_keep < 1.0):
        decoded = {k: decode_with_confidence(free, runs[k].x) for k in sorted(unlabelled)}
        use = set(most_confident(decoded, confidence_keep))
    stats = {name: new_stats(m) for name, m in models.items()}
    total, used = 0.0, 0
    for k, run in enumerate(runs):
        weight, on_free = 1.0, run.label_sequence is None
        if k in unlabelled:
            if k not in use:
                continue
            weight = float(unlabelled_weight)
            if pseudo_labels == "sequence":
                run, on_free = run._replace(label_sequence=decoded[k].label_sequence), False
        net = compile_network(sequence_grammar(list(run.label_sequence)), models) if not on_free else free
        idx = _remap(run.frame_labels, labels, net.labels)
        if idx is not None and bool((idx < -1).any()):
            continue  # a labelled frame of a model this network does not hold
        ll = network_statistics(net, models, run.x, idx, stats, weight, penalties=on_free and penalised)
        if np.isfinite(ll):
            total += ll
            used += 1
    conf = [decoded[k].confidence for k in sorted(use) if k in decoded]
    log.info(
        "semi-supervised iteration %d: log-likelihood %.3f over %d runs (%d of %d unlabelled, weight %.3g%s)",
        iteration + 1,
        total,
        used,
        len(use),
        len(unlabelled),
        unlabelled_weight,
        f", mean confidence {np.mean(conf):.4f}" if conf else "",
    )
    trained = {n: st for n, st in stats.items() if float(st.n_seqs) > 0}
    if tied_means:
        tie_mean_statistics(trained, tied_means)
    variance_prior_statistics(trained, variance_prior, pool=variance_pool)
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
    unlabelled_weight_end: float | None = None,
    pseudo_labels: str = "none",
    entry_penalty: float = 0.0,
    confidence_keep: float = 1.0,
    confidence_keep_end: float | None = None,
    variance_prior: float = 0.0,
    variance_pool: str = "all",
    tied_means: Sequence[tuple[Sequence[str], Sequence[int]]] = (),
    **kw,
) -> SemiSupervisedResult:
    """Re-estimate ``models`` (name -> HMM2, ``end="exit"``) in place on ``runs``; unlabelled
    runs and runs without a label sequence are decoded by ``grammar``'s network of all the
    models. ``unlabelled_weight`` in [0, 1]: the factor on the expected counts of runs without
    any label (1: plain EM; 0: they are left out, and the variance floor comes from the other
    runs); ``unlabelled_weight_end``: the last pass's factor (linear in between; None: constant).
    ``pseudo_labels``, ``entry_penalty``, ``confidence_keep``, ``variance_prior``,
    ``variance_pool``, ``tied_means`` (model names, feature columns): see
    :func:`semi_supervised_iteration`; ``confidence_keep_end``: the last pass's share (linear
    in between; None: constant). ``config`` / keyword arguments: EMConfig fields
    (normalization, variance_floor, ...)."""
    w0 = check_weight("unlabelled_weight", unlabelled_weight)
    w1 = None if unlabelled_weight_end is None else check_weight("unlabelled_weight_end", unlabelled_weight_end)
    if isinstance(n_iter, bool) or not isinstance(n_iter, int) or n_iter < 1:
        raise ValueError(f"n_iter: expected a positive integer, got {n_iter!r}")
    if pseudo_labels not in PSEUDO_LABELS:
        raise ValueError(f"pseudo_labels: expected one of {list(PSEUDO_LABELS)}, got {pseudo_labels!r}")
    keep = confidence_keep
    if isinstance(keep, bool) or not isinstance(keep, (int, float)) or not 0.0 < float(keep) <= 1.0:
        raise ValueError(f"confidence_keep: expected a number in (0, 1], got {keep!r}")
    keep_end = None if confidence_keep_end is None else check_share("confidence_keep_end", confidence_keep_end)
    check_prior_weight("variance_prior", variance_prior)
    if variance_pool not in VARIANCE_POOLS:
        raise ValueError(f"variance_pool: expected one of {list(VARIANCE_POOLS)}, got {variance_pool!r}")
    for models_of_group, _ in tied_means:
        if set(models_of_group) - set(models):
            raise ValueError(f"tied_means: models {sorted(set(models_of_group) - set(models))} are not place models")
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
    weights = pass_weights(w0, w1, n_iter)
    keeps = pass_weights(float(keep), keep_end, n_iter)
    cfg = config or EMConfig(**kw)
    training = [r for r in runs if max(weights) > 0 or r.label_sequence is not None or r.frame_labels is not None]
    if not training:
        raise ValueError("runs: no labelled run, and unlabelled_weight 0 leaves the unlabelled ones out")
    allx = torch.cat([r.x for r in training]).double()
    floor = compute_floor(allx[None], torch.tensor([allx.shape[0]]), cfg)
    lls, t0, used = [], time.perf_counter(), 0
    for it in range(n_iter):
        total, used = semi_supervised_iteration(
            models,
            grammar,
            runs,
            cfg,
            floor,
            it,
            weights[it],
            pseudo_labels=pseudo_labels,
            entry_penalty=float(entry_penalty),
            confidence_keep=keeps[it],
            variance_prior=float(variance_prior),
            variance_pool=variance_pool,
            tied_means=tied_means,
        )
        lls.append(total)
    return SemiSupervisedResult(lls, used, (time.perf_counter() - t0) / n_iter)
