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

The same split-accumulate-sum for computations over a list of items (runs) that every process
holds: :class:`ProcessShare` (this process's rank, the world size and the sum over the
processes; :func:`trainer_share` from a Lightning trainer, :func:`distributed_share` from the
default ``torch.distributed`` group) takes the process's shard ``items[rank::world_size]``;
:func:`reduce_statistics` sums ``HMM2Stats`` in one all-reduce, :func:`reduced_mean_var` and
:func:`reduced_floor` give the two-pass global mean / variance and EM's variance floor of the
frames of every process's shard.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple, Sequence, TypeVar

import torch
from torch import Tensor, nn

from ..inference import TransitionProbs
from .em import EMConfig, accumulate, floor_of_variance, m_step, new_stats
from .init import counts_from_paths, uniform_segmentation

ReduceSum = Callable[[Tensor], Tensor]
Item = TypeVar("Item")


def _identity(t: Tensor) -> Tensor:
    return t


class ProcessShare(NamedTuple):
    """This process's place among the ``world_size`` processes that share a computation:
    ``rank`` (0 .. world_size - 1) and ``reduce_sum`` (a float64 tensor on the host summed over
    the processes, returned as a new tensor on the host; the identity on one process). Every
    process must call ``reduce_sum`` at the same points, in the same order."""

    rank: int = 0
    world_size: int = 1
    reduce_sum: ReduceSum = _identity

    def take(self, items: Sequence[Item]) -> list[Item]:
        """This process's shard of ``items``: ``items[rank::world_size]`` (disjoint over the
        processes, their union is ``items``; a process may get none)."""
        return list(items[self.rank :: self.world_size])


ONE_PROCESS = ProcessShare()


def trainer_share(trainer: Any) -> ProcessShare:
    """The processes of a Lightning trainer (its ``global_rank``, ``world_size`` and
    ``strategy.reduce``, on its root device); :data:`ONE_PROCESS` for None or one process."""
    if trainer is None or int(trainer.world_size) <= 1:
        return ONE_PROCESS
    strategy = trainer.strategy

    def reduce_sum(t: Tensor) -> Tensor:
        # strategy.reduce all-reduces in place: reduce a copy
        out = strategy.reduce(t.detach().to(strategy.root_device, copy=True), reduce_op="sum")
        return out.to("cpu", torch.float64)

    return ProcessShare(int(trainer.global_rank), int(trainer.world_size), reduce_sum)


def distributed_share() -> ProcessShare:
    """The default ``torch.distributed`` process group when it is initialised (``all_reduce``:
    gloo on host tensors, NCCL on the current GPU), else :data:`ONE_PROCESS`."""
    dist = torch.distributed
    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() <= 1:
        return ONE_PROCESS
    device = torch.device("cuda", torch.cuda.current_device()) if dist.get_backend() == "nccl" else torch.device("cpu")

    def reduce_sum(t: Tensor) -> Tensor:
        out = t.detach().to(device, copy=True)
        dist.all_reduce(out, op=dist.ReduceOp.SUM)
        return out.to("cpu", torch.float64)

    return ProcessShare(dist.get_rank(), dist.get_world_size(), reduce_sum)


def reduce_statistics(stats: Sequence, reduce_sum: ReduceSum, extra: Sequence[float] = ()) -> list[float]:
    """Sum ``stats`` (``HMM2Stats``, in place) and the numbers ``extra`` over the processes in
    one all-reduce; returns the summed ``extra``."""
    parts = [s.flatten().double().cpu() for s in stats]
    flat = reduce_sum(torch.cat(parts + [torch.tensor([float(v) for v in extra], dtype=torch.float64)]))
    off = 0
    for s, part in zip(stats, parts):
        n = part.numel()
        s.load_flat(flat[off : off + n])
        off += n
    return flat[off:].tolist()


def reduced_mean_var(
    frames: Sequence[Tensor], dim: int, reduce_sum: ReduceSum = _identity, skip_missing: bool = False
) -> tuple[Tensor, Tensor]:
    """Per-dimension mean and (population) variance, float64 (dim,), of the frames of every
    process's shard (``frames``: this process's ``(T_k, dim)`` blocks, maybe none), in two
    passes (the sums, then the squared deviations from the global mean: no cancellation), each
    summed over the processes. ``skip_missing``: NaN readings are left out per dimension (as
    ``observed_mean_var``). A ``ValueError`` when no process has a frame (or a dimension has
    no reading)."""
    blocks = [f.reshape(-1, dim).double().cpu() for f in frames]
    observed = [~torch.isnan(b) if skip_missing else torch.ones_like(b, dtype=torch.bool) for b in blocks]
    first = torch.zeros(2, dim, dtype=torch.float64)
    for b, obs in zip(blocks, observed):
        first[0] += obs.sum(0)
        first[1] += torch.where(obs, b, torch.zeros_like(b)).sum(0)
    first = reduce_sum(first)
    count = first[0]
    if dim == 0 or bool((count == 0).all()):
        raise ValueError("lengths: no valid frame in the data")
    if bool((count == 0).any()):
        d = int((count == 0).nonzero()[0])
        raise ValueError(f"x: feature {d} has no reading in any valid frame (every one is missing)")
    mean = first[1] / count
    second = torch.zeros(dim, dtype=torch.float64)
    for b, obs in zip(blocks, observed):
        dev = torch.where(obs, b - mean, torch.zeros_like(b))
        second += (dev * dev).sum(0)
    return mean, reduce_sum(second) / count


def reduced_floor(
    frames: Sequence[Tensor], dim: int, cfg: EMConfig, reduce_sum: ReduceSum = _identity
) -> Tensor | None:
    """EM's per-dimension variance floor (as ``em.compute_floor``) of the frames of every
    process's shard (``frames``: this process's ``(T_k, dim)`` blocks), from
    :func:`reduced_mean_var`: readings missing under ``cfg.missing="marginalise"`` left out."""
    _, var = reduced_mean_var(frames, dim, reduce_sum, skip_missing=cfg.missing == "marginalise")
    return floor_of_variance(var, cfg)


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
        floors.append(floor_of_variance(var, cfg, of=f" of class {c}"))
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
