"""Embedded training (HTK HERest style): re-estimate all feature models together on
unsegmented runs from their label sequences only.

For every run the models of its known label sequence are concatenated into one linear
network (:func:`~hmm2torch.recognition.grammar.sequence_grammar` compiled with the boundary
rule of :mod:`~hmm2torch.recognition.network`), Baum-Welch posteriors are computed over the
whole run, and every expected count is routed back to the member parameter it came from
(``Network.routes``): inside-model triples to ``trans2``, the step after an entry to the
entered model's ``trans1``, the leaving triples to the left model's ``exit2`` (``end2``
counts) and the right model's ``start``, one-frame visits to ``exit1``. The member M-steps
are the training package's (``hmm2torch.training.em.m_step``) on those statistics.

On several processes (:class:`EmbeddedModule` under Lightning DDP, or ``share`` of
:func:`embedded_fit`) each process accumulates the statistics of its own runs (the shard
``runs[rank::world_size]``), the statistics and the total log-likelihood are summed over the
processes (one all-reduce) before the one M-step, and the variance floor comes from frame sums
reduced the same way: the members equal those of one process to float round-off.
"""

from __future__ import annotations

import logging
import time
import warnings
from typing import Mapping, NamedTuple, Sequence

import lightning as L
import numpy as np
import torch
from torch import Tensor

from ..model import HMM2
from ..training.em import EMConfig, compute_floor, m_step, new_stats
from ..training.reduced import ONE_PROCESS, ProcessShare, ReduceSum, reduce_statistics, reduced_floor, trainer_share
from .grammar import sequence_grammar
from .network import END1, END2, START, TRANS1, TRANS2, Network, Routes, compile_network

__all__ = [
    "EmbeddedModule",
    "EmbeddedResult",
    "embedded_fit",
    "embedded_fit_lightning",
    "embedded_iteration",
    "embedded_statistics",
    "label_sequence",
]

log = logging.getLogger("hmm2torch.recognition")


class EmbeddedResult(NamedTuple):
    """log_likelihoods[k]: total log-likelihood of the runs given their label sequences in
    iteration k (before its M-step); seconds per iteration; runs used."""

    log_likelihoods: list[float]
    seconds_per_iter: float
    n_runs: int


def label_sequence(segments: Sequence) -> list[str]:
    """The consecutive labels of a track (repeated labels of adjacent segments merged)."""
    out: list[str] = []
    for s in segments:
        if not out or out[-1] != s.label:
            out.append(str(s.label))
    return out


_FIELDS = {START: "start", TRANS1: "trans1", TRANS2: "trans2", END1: "end1", END2: "end2"}


def _member_position(member: HMM2, kind: int, idx: np.ndarray) -> np.ndarray:
    """Member statistics live on the member's structure: dense triple keys -> triple numbers,
    dense pair keys -> pair numbers (other kinds are dense already)."""
    s = member.structure
    N = member.n_states
    if kind == TRANS2:
        t = s.triples
        tkey = ((t[:, 0] * N + t[:, 1]) * N + t[:, 2]).numpy()
        pos = np.searchsorted(tkey, idx)
        if not np.array_equal(tkey[np.clip(pos, 0, max(len(tkey) - 1, 0))], idx):
            raise ValueError("routes: a composite triple maps to no triple of its member")
        return pos
    if kind == END2:
        pos = s.pair_index.reshape(-1).numpy()[idx]
        if (pos < 0).any():
            raise ValueError("routes: a composite exit maps to no pair of its member")
        return pos
    return idx


def _route(
    routes: Routes, comp_keys: np.ndarray, counts: np.ndarray, net: Network, stats: dict, models: Mapping[str, HMM2]
) -> None:
    """Split the expected count of each composite entry over its contributions (in proportion
    to their probabilities) and add them to the member statistics."""
    if routes.comp.size == 0:
        return
    tot = {}
    keys, inv = np.unique(routes.comp, return_inverse=True)
    total = np.bincount(inv, weights=routes.value, minlength=keys.shape[0])
    order = np.argsort(comp_keys)
    pos = np.searchsorted(comp_keys[order], keys)
    pos = np.clip(pos, 0, max(len(order) - 1, 0))
    found = (comp_keys[order][pos] == keys) if len(order) else np.zeros(len(keys), bool)
    key_count = np.where(found, counts[order][pos] if len(order) else 0.0, 0.0)
    share = key_count[inv] * routes.value / np.where(total[inv] > 0, total[inv], 1.0)
    for col in range(2):
        kind, model, idx = routes.kind[:, col], routes.model[:, col], routes.index[:, col]
        ok = (model >= 0) & (share > 0)
        for m in np.unique(model[ok]):
            name = net.labels[m]
            for k in np.unique(kind[ok & (model == m)]):
                sel = ok & (model == m) & (kind == k)
                t = getattr(stats[name], _FIELDS[int(k)]).view(-1)
                pos = _member_position(models[name], int(k), idx[sel])
                t.index_add_(0, torch.from_numpy(pos).to(t.device), torch.from_numpy(share[sel]).to(t.device))
    del tot


@torch.no_grad()
def embedded_statistics(
    models: Mapping[str, HMM2], x: Tensor, labels: Sequence[str], stats: dict, missing: str = "error"
) -> float:
    """Accumulate one run's statistics into ``stats`` (name -> HMM2Stats); returns its
    log-likelihood given the label sequence (-inf: the run is too short for it, skipped).
    The core's posteriors are exact log-space on any dynamic range, so long forced alignments
    need no fallback. ``missing="marginalise"``: NaN readings of ``x (T, D)`` are integrated out
    of the alignment and each member adds their expected statistics (``score_missing``)."""
    net = compile_network(sequence_grammar(list(labels)), models)
    model = net.model
    T = x.shape[0]
    xb = x[None].to(dtype=model.dtype, device=model.device)
    counts = model.expected_counts(xb, torch.tensor([T]), missing=missing)
    ll = float(counts.log_lik[0])
    if not np.isfinite(ll):
        return ll
    N = model.n_states
    s = model.structure
    tk = ((s.triples[:, 0] * N + s.triples[:, 1]) * N + s.triples[:, 2]).numpy()
    pk = (s.pairs[:, 0] * N + s.pairs[:, 1]).numpy()
    c64 = lambda t: t.double().cpu().numpy()  # noqa: E731
    _route(net.routes["trans2"], tk, c64(counts.triple_counts), net, stats, models)
    _route(net.routes["start"], np.arange(N), c64(counts.start_counts), net, stats, models)
    _route(net.routes["trans1"], pk, c64(counts.trans1_counts), net, stats, models)
    _route(net.routes["exit1"], np.arange(N), c64(counts.end1_counts), net, stats, models)
    _route(net.routes["exit2"], pk, c64(counts.end2_counts), net, stats, models)
    gamma = counts.state_posteriors[0].double().cpu()  # (T, N)
    frames = x.double().cpu()
    for m, name in enumerate(net.labels):
        cols = torch.nonzero(net.model_of_state == m).flatten()
        g = torch.zeros(T, net.member_sizes[m], dtype=torch.float64)
        g.index_add_(1, net.local_state[cols], gamma[:, cols])
        use = g.sum(1) > 1e-12
        member = models[name]
        used = frames[use].to(dtype=member.dtype, device=member.device)
        scores = member.emission.score_missing(used) if bool(torch.isnan(used).any()) else None
        member.emission.accumulate(stats[name].emission, used, g[use].to(member.device), scores)
        st = stats[name]
        st.log_lik += ll
        st.n_frames += float(use.sum())
        st.n_seqs += 1.0
    return ll


def _check_runs(models: Mapping[str, HMM2], runs: Sequence[tuple[Tensor, Sequence[str]]], n_iter: int) -> None:
    if not isinstance(n_iter, int) or n_iter < 1:
        raise ValueError(f"n_iter: expected a positive integer, got {n_iter!r}")
    if not runs:
        raise ValueError("runs: no training runs")
    for k, (x, labels) in enumerate(runs):
        unknown = set(labels) - set(models)
        if unknown:
            raise ValueError(f"runs: run {k} uses labels {sorted(unknown)} without a model")


def _variance_floor(runs: Sequence[tuple[Tensor, Sequence[str]]], cfg: EMConfig, share: ProcessShare = ONE_PROCESS):
    """The variance floor of the frames of ``runs`` (the whole list, held by every process);
    on several processes from the frame sums of each one's shard, reduced."""
    if share.world_size == 1:
        allx = torch.cat([x for x, _ in runs]).double()
        return compute_floor(allx[None], torch.tensor([allx.shape[0]]), cfg)
    return reduced_floor([x for x, _ in share.take(runs)], int(runs[0][0].shape[-1]), cfg, share.reduce_sum)


def embedded_iteration(
    models: Mapping[str, HMM2],
    runs: Sequence[tuple[Tensor, Sequence[str]]],
    cfg: EMConfig,
    floor,
    iteration: int,
    reduce_sum: ReduceSum | None = None,
) -> tuple[float, int]:
    """One embedded re-estimation pass: statistics of every run routed to the members, then
    each member's M-step. Returns (total log-likelihood before the M-step, runs used).
    ``reduce_sum`` (a sum over processes, see ``training.reduced.ProcessShare``): ``runs`` are
    this process's shard, and the statistics, total and count are those of every process's
    runs, summed before the M-step."""
    stats = {name: new_stats(m) for name, m in models.items()}
    total, used = 0.0, 0
    for x, labels in runs:
        ll = embedded_statistics(models, x, labels, stats, cfg.missing)
        if np.isfinite(ll):
            total += ll
            used += 1
    if reduce_sum is not None:
        total, n = reduce_statistics(list(stats.values()), reduce_sum, [total, used])
        used = int(round(n))
    log.info("embedded iteration %d: log-likelihood %.3f over %d runs", iteration + 1, total, used)
    for name, m in models.items():
        if float(stats[name].n_seqs) > 0:
            m_step(
                m, stats[name], cfg, floor.to(m.dtype) if floor is not None else None, iteration=iteration, name=name
            )
    return total, used


def embedded_fit(
    models: Mapping[str, HMM2],
    runs: Sequence[tuple[Tensor, Sequence[str]]],
    n_iter: int = 2,
    config: EMConfig | None = None,
    share: ProcessShare | None = None,
    **kw,
) -> EmbeddedResult:
    """Re-estimate ``models`` (name -> HMM2, ``end="exit"``) in place on whole runs
    ``[(x (T, D), label sequence), ...]``. ``config`` / keyword arguments: EMConfig fields
    (normalization, variance_floor, min_occupancy, ...). ``share``
    (``training.reduced.distributed_share()``, called on every process with the same ``runs``):
    each process computes the statistics of its shard of the runs, summed over the processes
    (default: one process, every run here)."""
    _check_runs(models, runs, n_iter)
    cfg = config or EMConfig(**kw)
    share = share or ONE_PROCESS
    floor = _variance_floor(runs, cfg, share)
    mine, reduce_sum = share.take(runs), (share.reduce_sum if share.world_size > 1 else None)
    lls, t0, used = [], time.perf_counter(), 0
    for it in range(n_iter):
        total, used = embedded_iteration(models, mine, cfg, floor, it, reduce_sum)
        lls.append(total)
    return EmbeddedResult(lls, (time.perf_counter() - t0) / n_iter, used)


class EmbeddedModule(L.LightningModule):
    """Embedded re-estimation under Lightning: one epoch is one :func:`embedded_iteration` over
    the whole runs, so a ``ModelCheckpoint`` saves after every iteration and a fit resumes from
    any of them. The members live in ``self.members`` (in ``names`` order); the total
    log-likelihood goes to the loggers as ``train/embedded/loglik[/<scope>]`` at step
    ``step_offset`` + iteration (after the members' own EM iterations). Under DDP every process
    holds the same ``runs``, accumulates the statistics of its shard ``runs[rank::world_size]``
    and the sums are all-reduced before the M-step (the variance floor likewise, at setup)."""

    def __init__(
        self,
        models: Mapping[str, HMM2],
        runs: Sequence[tuple[Tensor, Sequence[str]]],
        config: EMConfig,
        scope: str | None = None,
        step_offset: int = 0,
    ):
        super().__init__()
        _check_runs(models, runs, 1)
        self.em_style = True
        self.automatic_optimization = False
        self.names = list(models)
        self.members = torch.nn.ModuleList([models[n] for n in self.names])
        self.runs, self.cfg, self.scope, self.step_offset = list(runs), config, scope, int(step_offset)
        self.floor = None  # set at setup, from every process's frames
        self.log_likelihoods: list[float] = []
        self.n_runs = 0
        self.n_frames = sum(int(x.shape[0]) for x, _ in self.runs)

    def setup(self, stage: str) -> None:
        self.floor = _variance_floor(self.runs, self.cfg, trainer_share(self.trainer))

    def train_dataloader(self):
        return torch.utils.data.DataLoader([0], batch_size=1)  # one step per epoch: the pass itself

    def configure_optimizers(self):
        return None

    def training_step(self, batch, batch_idx):
        return None

    def on_train_epoch_end(self) -> None:
        from ..training.lightning import advance_step_counter, log_to_loggers

        it = self.current_epoch
        share = trainer_share(self.trainer)
        total, self.n_runs = embedded_iteration(
            dict(zip(self.names, self.members)),
            share.take(self.runs),
            self.cfg,
            self.floor,
            it,
            share.reduce_sum if share.world_size > 1 else None,
        )
        self.log_likelihoods.append(total)
        self.log("train/embedded/loglik", total, logger=False)
        # the checkpoint callbacks of the EM iterations monitor the per-frame log-likelihood
        self.log("train/loglik_per_frame", total / max(self.n_frames, 1), logger=False)
        tag = "/".join(p for p in ("train/embedded/loglik", self.scope) if p)
        log_to_loggers(self, {tag: total}, self.step_offset + it + 1)
        advance_step_counter(self.trainer)

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["embedded_log_likelihoods"] = list(self.log_likelihoods)

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        self.log_likelihoods = list(checkpoint.get("embedded_log_likelihoods", []))


def embedded_fit_lightning(
    models: Mapping[str, HMM2],
    runs: Sequence[tuple[Tensor, Sequence[str]]],
    n_iter: int,
    config: EMConfig | None = None,
    *,
    scope: str | None = None,
    step_offset: int = 0,
    callbacks=(),
    logger=None,
    ckpt_path: str | None = None,
    progress_bar: bool = True,
    **kw,
) -> EmbeddedResult:
    """:func:`embedded_fit` through a Lightning Trainer (:class:`EmbeddedModule`): one epoch
    per embedded iteration, ``callbacks`` (a checkpoint after each), ``logger``, resume from
    ``ckpt_path``. Returns the same :class:`EmbeddedResult`."""
    from ..training.lightning import fit_module

    if not isinstance(n_iter, int) or n_iter < 1:
        raise ValueError(f"n_iter: expected a positive integer, got {n_iter!r}")
    module = EmbeddedModule(models, runs, config or EMConfig(**kw), scope=scope, step_offset=step_offset)
    t0 = time.perf_counter()
    with warnings.catch_warnings():  # the logged totals are reduced over the processes already
        warnings.filterwarnings("ignore", message=".*sync_dist=True.*")
        trainer = fit_module(
            module,
            max_epochs=n_iter,
            scope=scope,
            callbacks=callbacks,
            logger=logger,
            ckpt_path=ckpt_path,
            progress_bar=progress_bar,
            what="embedded",
        )
    done = max(int(trainer.current_epoch), 1)
    return EmbeddedResult(list(module.log_likelihoods), (time.perf_counter() - t0) / done, module.n_runs)
