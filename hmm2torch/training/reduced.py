"""Variance floors, initialisation and validation from statistics summed over ranks: each rank
reads only its shard (the batches of a data module's ``iter_batches(split)``), adds the
sufficient statistics of its sequences, and ``reduce_sum`` (an all-reduce; the identity on one
process) sums them before anything is estimated, as in split-accumulate-sum EM. The results
equal one process reading everything up to float round-off of the sums.

* floors: per class the frame count, sum and sum of squares per dimension (float64), then
  ``variance_floor_vector`` of the global variance (:func:`shard_floors`);
* initialisation (:func:`initialise_from_shards`): segment means, every sequence cut into N
  equal segments (the uniform segmentation of a left-right model, for any topology); its hard
  state statistics give the emissions through the M-step, its transition counts the
  transitions (one pseudo-count on every allowed entry; an exit-ended model keeps its exit
  probabilities), as the in-memory left-right initialisation does, then ``init_iter`` Viterbi
  passes (segmental k-means) over the shards. Restarts (``n_init > 1``) and k-means
  (``init="kmeans"``) need the frames in one place and are refused;
* validation (:func:`shard_validation`): per class the log-likelihood and frames of the
  sequences the model can generate.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Sequence

import torch
from torch import Tensor, nn

from ..inference import TransitionProbs
from .em import EMConfig, accumulate, m_step, new_stats
from .init import counts_from_paths, uniform_segmentation
from .robust import variance_floor_vector

ReduceSum = Callable[[Tensor], Tensor]


def _identity(t: Tensor) -> Tensor:
    return t


def _dtype(model: nn.Module) -> torch.dtype:
    return next(model.parameters()).dtype


def _class_batches(dm, split: str, n_classes: int):
    """(c, x (B_c, T_c, D), lengths (B_c,)) of this rank's batches, class by class."""
    for x, lengths, labels in dm.iter_batches(split):
        for c in range(n_classes):
            sel = labels == c
            if bool(sel.any()):
                ln = lengths[sel]
                yield c, x[sel][:, : int(ln.max())], ln


def _reduce_stats(stats: list, reduce_sum: ReduceSum) -> None:
    flat = reduce_sum(torch.cat([s.flatten() for s in stats]))
    off = 0
    for s in stats:
        n = s.flatten().numel()
        s.load_flat(flat[off : off + n])
        off += n


def shard_floors(
    n_classes: int, dim: int, dm, cfg: EMConfig, reduce_sum: ReduceSum = _identity
) -> tuple[list[Tensor | None], list[int]]:
    """Per class the variance floor (D,) (None when both switches are off) and the frame count,
    from the frames of every rank's shard; a ``ValueError`` for a class without frames or a
    constant feature with the floor switched off."""
    acc = torch.zeros(n_classes, 1 + 2 * dim, dtype=torch.float64)
    for c, x, ln in _class_batches(dm, "train", n_classes):
        mask = torch.arange(x.shape[1])[None, :] < ln[:, None]
        frames = x[mask].double()
        acc[c, 0] += frames.shape[0]
        acc[c, 1 : 1 + dim] += frames.sum(0)
        acc[c, 1 + dim :] += (frames * frames).sum(0)
    acc = reduce_sum(acc)
    floors, n_frames = [], []
    for c in range(n_classes):
        n = float(acc[c, 0])
        if n == 0:
            raise ValueError(f"datamodule: no training sequence of class {c}")
        mean = acc[c, 1 : 1 + dim] / n
        var = (acc[c, 1 + dim :] / n - mean * mean).clamp_min(0.0) if n > 1 else torch.zeros(dim, dtype=torch.float64)
        n_frames.append(int(n))
        if cfg.variance_floor == 0 and cfg.min_variance == 0:
            const = (var <= 0).nonzero().flatten().tolist()
            if const:
                raise ValueError(
                    f"x: feature(s) {const} of class {c} are constant (zero variance) and variance_floor=0, "
                    "min_variance=0 switch the variance floor off; set min_variance > 0 or drop the feature(s)"
                )
            floors.append(None)
        else:
            floors.append(variance_floor_vector(var, cfg.variance_floor, cfg.min_variance))
    return floors, n_frames


def _segment_stats(model, stats, x: Tensor, lengths: Tensor) -> None:
    """Add the hard statistics of the uniform segmentation of ``x (B, T, D)`` to ``stats``."""
    B, T, D = x.shape
    N = model.n_states
    seg = uniform_segmentation(lengths, N, T)
    counts = counts_from_paths(seg, lengths, model.structure_on(model.device))
    stats.start += counts.start
    stats.trans1 += counts.trans1
    stats.trans2 += counts.trans2
    stats.end1 += counts.exit1
    stats.end2 += counts.exit2
    stats.n_frames += lengths.sum().double()
    stats.n_seqs += float(B)
    gamma = torch.nn.functional.one_hot(seg.clamp_min(0), N).double() * (seg >= 0)[..., None]
    valid = (torch.arange(T)[None, :] < lengths[:, None])[..., None]
    frames = torch.where(valid, x, torch.zeros_like(x)).reshape(B * T, D)
    model.emission.accumulate(stats.emission, frames, gamma.reshape(B * T, N))


@torch.no_grad()
def _segment_transitions(model, old: TransitionProbs, stats) -> None:
    """The transitions of the in-memory left-right initialisation from the uniform
    segmentation's summed counts (``stats``): one pseudo-count on every entry allowed in
    ``old``, structural zeros kept; a model with ``end="exit"`` keeps its exit probabilities
    ``old.exit1`` / ``old.exit2`` and its transitions share the remaining mass."""
    s = model.structure_on(model.device)
    new = []
    for old_p, c in zip(old[:3], (stats.start, stats.trans1, stats.trans2)):
        allowed = (old_p > 0).double()
        new.append(c.double() * allowed + allowed)
    start = new[0] / new[0].sum().clamp_min(1e-300)
    tot1 = new[1].sum(-1, keepdim=True)
    trans1 = torch.where(tot1 > 0, new[1] / tot1.clamp_min(1e-300), old.trans1)
    tot2 = torch.zeros(s.n_pairs, dtype=torch.float64, device=s.src.device).index_add(0, s.src, new[2])[s.src]
    trans2 = torch.where(tot2 > 0, new[2] / tot2.clamp_min(1e-300), old.trans2)
    if model.end == "exit":
        trans1 = trans1 * (1 - old.exit1)[:, None]
        trans2 = trans2 * (1 - old.exit2)[s.src]
    model.write_transitions(TransitionProbs(start, trans1, trans2, old.exit1, old.exit2))


def initialise_from_shards(
    models: Sequence[nn.Module],
    dm,
    cfg: EMConfig,
    reduce_sum: ReduceSum = _identity,
    names: Sequence[str] | None = None,
) -> tuple[list[Tensor | None], list[int]]:
    """Floors and initialisation of one model per class from every rank's shard (in place).
    Returns the floors and the frames per class (see the module docstring)."""
    names = list(names) if names is not None else [f"class{c}" for c in range(len(models))]
    floors, n_frames = shard_floors(len(models), dm.dim, dm, cfg, reduce_sum)
    if cfg.init == "none":
        return floors, n_frames
    if cfg.init == "kmeans":
        raise ValueError("init: k-means is not run over sharded data (init=auto or left_right: segment means)")
    if cfg.n_init != 1:
        raise ValueError(f"n_init: restarts are not run over sharded data, got n_init={cfg.n_init} (use 1)")
    seg_cfg = dataclasses.replace(cfg, transition_pseudocount=1.0)
    stats = [new_stats(m) for m in models]
    for c, x, ln in _class_batches(dm, "train", len(models)):
        _segment_stats(models[c], stats[c], x.to(_dtype(models[c])), ln)
    _reduce_stats(stats, reduce_sum)
    for c, model in enumerate(models):
        old = model.transition_probs()
        m_step(model, stats[c], seg_cfg, floors[c], 0, names[c])
        _segment_transitions(model, old, stats[c])
    viterbi_cfg = dataclasses.replace(seg_cfg, algorithm="viterbi")
    for _ in range(cfg.init_iter):
        stats = [new_stats(m) for m in models]
        for c, x, ln in _class_batches(dm, "train", len(models)):
            accumulate(models[c], stats[c], x.to(_dtype(models[c])), ln, "viterbi")
        _reduce_stats(stats, reduce_sum)
        for c, model in enumerate(models):
            m_step(model, stats[c], viterbi_cfg, floors[c], 0, names[c])
    return floors, n_frames


@torch.no_grad()
def shard_validation(
    models: Sequence[nn.Module],
    dm,
    names: Sequence[str],
    reduce_sum: ReduceSum = _identity,
    missing: str = "error",
) -> dict[tuple[str, str | None], float]:
    """``val/loglik_per_frame`` per class and in total over the validation sequences of every
    rank's shard that the models can generate (the metric keys of ``EMModule``); ``missing``:
    the missing-reading policy of the log-likelihood."""
    if getattr(dm, "val", None) is None:
        return {}
    acc = torch.zeros(len(models), 2, dtype=torch.float64)
    for c, x, ln in _class_batches(dm, "val", len(models)):
        ll = models[c].log_likelihood(x.to(_dtype(models[c])), ln, missing=missing).double().cpu()
        ok = torch.isfinite(ll)
        acc[c, 0] += ll[ok].sum()
        acc[c, 1] += ln[ok].sum().double()
    acc = reduce_sum(acc)
    out: dict[tuple[str, str | None], float] = {}
    for c in range(len(models)):
        if acc[c, 1] > 0:
            out[("val/loglik_per_frame", names[c])] = float(acc[c, 0] / acc[c, 1])
    frames = float(acc[:, 1].sum())
    if frames > 0:
        out[("val/loglik_per_frame", None)] = float(acc[:, 0].sum()) / frames
    return out
