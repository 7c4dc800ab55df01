"""EM training of HMM2s: Baum-Welch (``algorithm="baum_welch"``) with the paper's second- or
first-order normalisation, and Viterbi / segmental k-means training (``"viterbi"``).

The E-step accumulates :class:`~hmm2torch.training.stats.HMM2Stats` (float64) over any number
of batches; the M-step re-estimates every parameter from them, with the safeguards of
:mod:`hmm2torch.training.robust`. ``fit`` runs the loop on one model, ``fit_many`` runs several
class models in lock-step as one job; the Lightning module reuses ``e_step``/``m_step``.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import torch
from torch import Tensor

from . import _core
from .init import counts_from_paths, gmm_from_frames, uniform_segmentation
from .robust import (NonFiniteError, StepReport, check_finite, global_variance,
                     split_components, validate_nonneg, valid_frames, variance_floor_vector)
from .stats import (NORMALIZATIONS, HMM2Stats,
                    mstep_transitions)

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

    def __post_init__(self) -> None:
        if self.algorithm not in ALGORITHMS:
            raise ValueError(f"algorithm: expected one of {ALGORITHMS}, got {self.algorithm!r}")
        if self.normalization not in NORMALIZATIONS:
            raise ValueError(
                f"normalization: expected one of {NORMALIZATIONS}, got {self.normalization!r}")
        _pos_int("n_iter", self.n_iter)
        _pos_int("n_init", self.n_init)
        _pos_int("split_every", self.split_every)
        if not isinstance(self.init_iter, int) or self.init_iter < 0:
            raise ValueError(f"init_iter: expected a non-negative integer, got {self.init_iter!r}")
        for name in ("tol", "variance_floor", "min_variance", "min_occupancy",
                     "min_component_occupancy", "split_perturb"):
            setattr(self, name, validate_nonneg(name, getattr(self, name)))
        if self.dead_components not in DEAD:
            raise ValueError(
                f"dead_components: expected one of {DEAD}, got {self.dead_components!r}")
        if self.init not in INITS:
            raise ValueError(f"init: expected one of {INITS}, got {self.init!r}")
        if self.batch_size is not None:
            _pos_int("batch_size", self.batch_size)
        if self.transition_pseudocount is None:
            # hard (Viterbi) counts leave allowed transitions at exactly 0, and a zero never
            # comes back: keep them alive with a small Dirichlet pseudo-count
            self.transition_pseudocount = 0.0 if self.algorithm == "baum_welch" else 0.1
        self.transition_pseudocount = validate_nonneg("transition_pseudocount",
                                                      self.transition_pseudocount)
        if self.mixture_schedule is not None:
            s = list(self.mixture_schedule)
            if not s or any(not isinstance(m, int) or m < 1 for m in s) or s != sorted(s):
                raise ValueError(f"mixture_schedule: expected increasing positive integers, "
                                 f"got {self.mixture_schedule!r}")
            self.mixture_schedule = s


def _pos_int(name: str, v) -> None:
    if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
        raise ValueError(f"{name}: expected a positive integer, got {v!r}")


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

    @property
    def per_frame(self) -> list[float]:
        return [ll / max(self.n_frames, 1) for ll in self.log_likelihoods]


# --------------------------------------------------------------------------------- E-step

def _batches(x: Tensor, lengths: Tensor, batch_size: int | None):
    B = x.shape[0]
    bs = B if batch_size is None else batch_size
    for s in range(0, B, bs):
        lb = lengths[s:s + bs]
        T = int(lb.max())
        yield x[s:s + bs, :T], lb


def new_stats(model) -> HMM2Stats:
    return HMM2Stats.zeros(model.n_states, model.emission.init_stats())


@torch.no_grad()
def accumulate(model, stats: HMM2Stats, x: Tensor, lengths: Tensor,
               algorithm: str = "baum_welch") -> HMM2Stats:
    """Add the sufficient statistics of one padded batch to ``stats`` (in place).

    Sequences the model cannot generate (log-likelihood -inf, e.g. shorter than a left-right
    model with ``end="final"``) are left out with a logged warning."""
    lengths = _core.default_lengths(x, lengths)
    if x.shape[0] == 0:
        return stats
    x = x[:, : int(lengths.max())]
    N = model.n_states
    M = model.emission.n_components
    mask = torch.arange(x.shape[1])[None, :] < lengths[:, None]
    if algorithm == "baum_welch":
        post = _core.posteriors(model, x, lengths)
        ll = post["log_lik"].double()
        ok = torch.isfinite(ll)
        stats.start += post["start"][ok].sum(0)
        stats.trans1 += post["trans1"][ok].sum(0)
        stats.trans2 += post["trans2"][ok].sum(0)
        stats.end1 += post["end1"][ok].sum(0)
        stats.end2 += post["end2"][ok].sum(0)
        gamma = post["gamma"][mask].double()
        frames, comp = post["frames"], (post["comp"] if M > 1 else None)
    else:
        states, ll = _core.viterbi(model, x, lengths)
        ll = ll.double()
        ok = torch.isfinite(ll) & (states[:, 0] >= 0)
        s, t1, t2, e1, e2 = counts_from_paths(states[ok], lengths[ok], N)
        stats.start += s
        stats.trans1 += t1
        stats.trans2 += t2
        stats.end1 += e1
        stats.end2 += e2
        q = states[mask].long()
        gamma = torch.nn.functional.one_hot(q.clamp_min(0), N).double() * (q >= 0)[:, None]
        # soft responsibilities of the components within the aligned state: for a fixed
        # path this is EM on p(x, q), so the best-path score never decreases
        _, frames, lp = _core.log_obs64(model, x, lengths)
        comp = lp if M > 1 else None
    if not bool(ok.all()):
        bad = (~ok).nonzero().flatten().tolist()
        log.warning("%d sequence(s) %s cannot be generated by the model (log-likelihood -inf, "
                    "e.g. shorter than its left-right chain); left out of the statistics",
                    len(bad), bad[:10])
        frame_ok = ok[:, None].expand_as(mask)[mask]
        gamma = gamma * frame_ok[:, None]
    stats.log_lik += ll[ok].sum()
    model.emission.accumulate(stats.emission, frames, gamma, comp)
    stats.n_frames += float(lengths[ok].sum())
    stats.n_seqs += float(ok.sum())
    return stats


def e_step(model, x: Tensor, lengths: Tensor, algorithm: str = "baum_welch",
           batch_size: int | None = None) -> HMM2Stats:
    """Sufficient statistics of a whole data set, accumulated batch by batch."""
    stats = new_stats(model)
    for xb, lb in _batches(x, _core.default_lengths(x, lengths), batch_size):
        accumulate(model, stats, xb, lb, algorithm)
    return stats


# --------------------------------------------------------------------------------- M-step

@torch.no_grad()
def m_step(model, stats: HMM2Stats, cfg: EMConfig, floor: Tensor | None,
           iteration: int = 0, name: str = "model") -> StepReport:
    """Re-estimate all parameters of ``model`` from ``stats`` (in place)."""
    check_finite("total log-likelihood", stats.log_lik, iteration)
    tp = _core.transition_params(model)
    exits = "exit1" in tp
    if cfg.transition_pseudocount > 0:
        stats = stats.clone()
        a = cfg.transition_pseudocount
        stats.start += a * (tp["start_probs"] > 0)
        stats.trans1 += a * (tp["trans1"] > 0)
        stats.trans2 += a * (tp["trans2"] > 0)
        if exits:
            stats.end1 += a * (tp["exit1"] > 0)
            stats.end2 += a * (tp["exit2"] > 0)
    new_t, skipped_rows = mstep_transitions(stats, tp, cfg.normalization, exits=exits)
    for k, v in new_t.items():
        check_finite(f"re-estimated {k}", v, iteration)
    try:
        em_rep = model.emission.update(stats.emission, variance_floor=floor,
                                       min_occupancy=cfg.min_occupancy,
                                       min_component_occupancy=cfg.min_component_occupancy,
                                       dead_components=cfg.dead_components,
                                       perturb=cfg.split_perturb)
    except NonFiniteError as exc:
        raise NonFiniteError(f"EM iteration {iteration}: {exc}") from exc
    _core.set_transitions(model, **new_t)
    rep = StepReport(**em_rep, skipped_rows=skipped_rows)
    rep.log(iteration, name)
    return rep


# --------------------------------------------------------------------------------- init

def compute_floor(x: Tensor, lengths: Tensor, cfg: EMConfig) -> Tensor | None:
    _, var = global_variance(x, lengths)
    if cfg.variance_floor == 0 and cfg.min_variance == 0:
        return None
    return variance_floor_vector(var, cfg.variance_floor, cfg.min_variance)


def is_left_right(model) -> bool:
    tp = _core.transition_params(model)
    t1 = tp["trans1"] > 0
    N = t1.shape[0]
    upper = bool((torch.tril(t1.double(), -1) == 0).all())
    return upper and N > 1 and bool((tp["start_probs"][1:] == 0).all())


@torch.no_grad()
def initialize(model, x: Tensor, lengths: Tensor, method: str = "auto",
               floor: Tensor | None = None, generator: torch.Generator | None = None,
               covariance_type: str | None = None) -> str:
    """Initialise ``model`` from data in place; returns the method used."""
    if method == "none":
        return method
    if method == "auto":
        method = "left_right" if is_left_right(model) else "kmeans"
    lengths = torch.as_tensor(lengths).long()
    em = _core.emission_params(model)
    N, M, D = em["means"].shape
    ctype = covariance_type or em["covariance_type"]
    frames = valid_frames(x, lengths).double()
    g_mean, g_var = global_variance(x, lengths)
    fl = floor if floor is not None else torch.zeros(D, dtype=torch.float64)
    tp = _core.transition_params(model)
    if method == "left_right":
        seg = uniform_segmentation(lengths, N, x.shape[1])
        labels = seg[torch.arange(x.shape[1])[None, :] < lengths[:, None]]
        counts = counts_from_paths(seg, lengths, N)
    elif method == "kmeans":
        from .init import kmeans
        _, labels = kmeans(frames, N, generator=generator)
        counts = None
    else:
        raise ValueError(f"init: expected one of {INITS}, got {method!r}")
    ws, mus, cvs = [], [], []
    for n in range(N):
        w, mu, cv = gmm_from_frames(frames[labels == n], M, ctype, fl, generator,
                                    fallback=(g_mean, g_var))
        ws.append(w)
        mus.append(mu)
        cvs.append(cv)
    _core.set_emission(model, torch.stack(ws), torch.stack(mus), torch.stack(cvs))
    # transitions: data counts (left-right) or a random near-uniform draw (ergodic), plus one
    # pseudo-count on every allowed entry; structural zeros stay zero.
    new = {}
    for key, ckey in (("start_probs", 0), ("trans1", 1), ("trans2", 2)):
        allowed = (tp[key] > 0).double()
        if counts is not None:
            c = counts[ckey] * allowed + allowed
        else:
            g = torch.rand(allowed.shape, generator=generator, dtype=torch.float64)
            c = allowed * (1.0 + 0.5 * g)
        tot = c.sum(-1, keepdim=True)
        new[key] = torch.where(tot > 0, c / tot.clamp_min(1e-300), tp[key])
    if "exit1" in tp:
        # keep the current exit probability; rescale the transitions to the remaining mass
        for key, ekey in (("trans1", "exit1"), ("trans2", "exit2")):
            new[key] = new[key] * (1 - tp[ekey])[..., None]
            new[ekey] = tp[ekey]
    _core.set_transitions(model, **new)
    return method


# --------------------------------------------------------------------------------- fit

def fit(model, x: Tensor, lengths: Tensor, *, callback: Callable | None = None,
        name: str = "model", **kw) -> FitResult:
    """Train ``model`` in place by EM. Keyword arguments: the fields of :class:`EMConfig`
    (``algorithm, normalization, n_iter, tol, variance_floor, min_variance, min_occupancy,
    min_component_occupancy, dead_components, init, n_init, init_iter, mixture_schedule,
    split_every, split_perturb, batch_size, seed``).

    ``callback(iteration, log_lik, report)`` is called after every iteration.
    """
    return fit_many([model], [x], [lengths], callback=callback, names=[name], **kw)[0]


def fit_many(models: Sequence, xs: Sequence[Tensor], lengths: Sequence[Tensor], *,
             callback: Callable | None = None, names: Sequence[str] | None = None,
             **kw) -> list[FitResult]:
    """Train several models (e.g. one per feature class, each on its own data) as one job:
    every EM iteration runs the E-step and M-step of all models in lock-step."""
    cfg = kw.pop("config", None) or EMConfig(**kw)
    if not (len(models) == len(xs) == len(lengths)):
        raise ValueError("models: expected as many models as data sets (xs, lengths)")
    names = list(names) if names is not None else [f"model{c}" for c in range(len(models))]
    lengths = [_core.default_lengths(x, ln) for x, ln in zip(xs, lengths)]
    results, floors = [], []
    for c, (model, x, ln) in enumerate(zip(models, xs, lengths)):
        _core.check_data(model, x, ln)
        floor = compute_floor(x, ln, cfg)
        floors.append(floor)
        gen = torch.Generator().manual_seed(cfg.seed + 7919 * c)
        if cfg.mixture_schedule is not None:
            _resize_mixture(model, cfg.mixture_schedule[0], cfg)
        _initialise_with_restarts(model, x, ln, cfg, floor, gen)
        results.append(FitResult(algorithm=cfg.algorithm, normalization=cfg.normalization,
                                 n_frames=int(ln.sum())))
    stats = [e_step(m, x, ln, cfg.algorithm, cfg.batch_size)
             for m, x, ln in zip(models, xs, lengths)]
    active = [True] * len(models)
    for c, s in enumerate(stats):
        check_finite(f"{names[c]} initial log-likelihood", s.log_lik, 0)
        results[c].initial_log_likelihood = float(s.log_lik)
    t0 = time.perf_counter()
    stage = 0
    for it in range(1, cfg.n_iter + 1):
        split_now = (cfg.mixture_schedule is not None and stage + 1 < len(cfg.mixture_schedule)
                     and it > 1 and (it - 1) % cfg.split_every == 0)
        if split_now:
            stage += 1
        for c, model in enumerate(models):
            if not active[c]:
                continue
            rep = m_step(model, stats[c], cfg, floors[c], it, names[c])
            event = {}
            if split_now:
                _resize_mixture(model, cfg.mixture_schedule[stage], cfg)
                event["split_to"] = cfg.mixture_schedule[stage]
            stats[c] = e_step(model, xs[c], lengths[c], cfg.algorithm, cfg.batch_size)
            ll = float(stats[c].log_lik)
            if not math.isfinite(ll):
                raise NonFiniteError(f"{names[c]}: total log-likelihood became non-finite "
                                     f"({ll}) after EM iteration {it}; stopping")
            res = results[c]
            prev = res.log_likelihoods[-1] if res.log_likelihoods else res.initial_log_likelihood
            res.log_likelihoods.append(ll)
            res.n_iter = it
            res.history.append({"iteration": it, "log_likelihood": ll,
                                "per_frame": ll / max(res.n_frames, 1), **rep.as_dict(), **event})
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


def _initialise_with_restarts(model, x, lengths, cfg: EMConfig, floor, gen) -> None:
    if cfg.init == "none":
        return
    method = cfg.init
    if method == "auto":
        method = "left_right" if is_left_right(model) else "kmeans"
    if method == "left_right":
        # HInit style: uniform segmentation, then a few Viterbi (segmental k-means) passes
        initialize(model, x, lengths, method, floor, gen)
        if cfg.init_iter > 0:
            fit(model, x, lengths, config=EMConfig(**{
                **cfg.__dict__, "algorithm": "viterbi", "init": "none", "tol": 0.0,
                "n_iter": cfg.init_iter, "n_init": 1, "mixture_schedule": None,
                "transition_pseudocount": 1.0}))
        return
    if cfg.n_init == 1:
        initialize(model, x, lengths, method, floor, gen)
        return
    # random restarts: k-means init + a few EM iterations each, keep the best likelihood
    best, best_state = -math.inf, None
    short = EMConfig(**{**cfg.__dict__, "init": "none", "n_iter": max(cfg.init_iter, 1),
                        "n_init": 1, "mixture_schedule": None})
    for r in range(cfg.n_init):
        initialize(model, x, lengths, method, floor, gen)
        if cfg.init_iter > 0:
            res = fit(model, x, lengths, config=short)
            ll = res.log_likelihoods[-1]
        else:
            ll = float(e_step(model, x, lengths, cfg.algorithm, cfg.batch_size).log_lik)
        log.info("init restart %d/%d: log-likelihood %.4f", r + 1, cfg.n_init, ll)
        if ll > best:
            best, best_state = ll, _core.snapshot(model)
    _core.restore(model, best_state)


def _resize_mixture(model, n_components: int, cfg: EMConfig) -> None:
    em = _core.emission_params(model)
    M = em["means"].shape[1]
    if n_components == M:
        return
    if n_components < M:
        raise ValueError(f"mixture_schedule: cannot go from {M} to {n_components} components")
    w, mu, cv = split_components(em["weights"], em["means"], em["covs"], em["covariance_type"],
                                 n_components, cfg.split_perturb)
    _core.replace_emission(model, w, mu, cv)
    log.info("mixtures split from %d to %d components", M, n_components)
