"""Training of hybrid HMM2 / network recognisers (one shared network scores every state of every
label's HMM2), three ways:

* frame level (:func:`frame_train`): cross-entropy on state targets from a Viterbi forced
  alignment of the labelled segments with the current HMM2s, alternating align and train;
  mini-batches of run chunks through a ``DataLoader``, a Lightning module
  (:class:`FrameModule`) with a validation split, early stopping and TensorBoard curves
  (``train/loss``, ``train/frame_accuracy``, ``val/loss``, ``val/frame_accuracy``);
* sequence level, end to end (:func:`sequence_train`): MMI (numerator: the labelled network of
  each run chunk, denominator: the free grammar network) or maximum likelihood of the labelled
  network, with gradients from the fused forward-backward (``inference.FusedLogLikelihood``:
  the state posteriors) into the network;
* transitions and exits by EM with the network fixed (:func:`fit_transitions`).

Both network trainings run through :func:`~hmm2torch.training.lightning.build_trainer`, so they
run where the job places its Trainers (``trainer=ddp``: several processes). A batch is a global
batch of ``batch_size`` items (run chunks), each process computing its share ``rank::world_size``
of it (:class:`GlobalBatchShards`: every process runs as many batches, a share may be empty);
losses are normalised by the global batch's frames and the logged metrics are those of the
global batch, so P processes train the network one process trains (to round-off, without
dropout: each process draws its own dropout masks).

Runs are ``(x (T, D), segments)`` with segments carrying ``.start``, ``.end`` (half-open) and
``.label``; frames of labels without a model are not trained on (target -1).
"""

from __future__ import annotations

import copy
import logging
import math
import os
import warnings
from dataclasses import dataclass, field
from typing import Any, Mapping, NamedTuple, Sequence

import torch
from torch import Tensor, nn
from torch.utils.data import DataLoader, Dataset, Sampler

from .. import inference
from ..emissions import Emission
from ..emissions.views import EmissionView, IndexedEmission
from ..inference import HMM2Params, TransitionProbs
from .build import build_model
from .lightning import build_trainer, quiet_lightning
from .lightning.modules import world_sum
from .stats import HMM2Stats, mstep_transitions, with_pseudocounts

__all__ = [
    "HybridModels",
    "Seg",
    "build_hybrid_models",
    "align",
    "uniform_alignment",
    "fit_transitions",
    "FrameChunks",
    "FrameModule",
    "GlobalBatchShards",
    "SequenceModule",
    "ValidatedSequenceModule",
    "train_frames",
    "frame_train",
    "sequence_train",
    "SequenceTarget",
    "chunk_runs",
    "label_log_posteriors",
    "split_runs",
    "state_counts",
    "run_log_obs",
    "transition_probs",
]

log = logging.getLogger("hmm2torch.training")


class Seg(NamedTuple):
    start: int
    end: int
    label: str


@dataclass
class HybridModels:
    """labels (in state order), offsets (label -> first shared state), the shared emission
    (N_total states) and one HMM2 per label (``end="exit"``, emission an :class:`EmissionView`)."""

    labels: list[str]
    offsets: dict[str, int]
    shared: Emission
    models: dict[str, Any]
    sizes: dict[str, int] = field(default_factory=dict)

    @property
    def n_states(self) -> int:
        return self.shared.n_states

    def state_labels(self) -> list[str]:
        return [lab for lab in self.labels for _ in range(self.sizes[lab])]

    def composite_index(self, network) -> Tensor:
        """Shared state of every composite state of a compiled network (recognition.network)."""
        offs = torch.tensor([self.offsets[lab] for lab in network.labels])
        return offs[network.model_of_state] + network.local_state

    def attach(self, network):
        """Make a compiled network's composite HMM2 score all its states with one network call."""
        network.model.emission = IndexedEmission(self.shared, self.composite_index(network))
        return network


def build_hybrid_models(
    shared: Emission,
    labels: Sequence[str],
    n_states: int | Mapping[str, int],
    topology: str = "left_right",
    skip: bool = False,
    init_from: Mapping | None = None,
) -> HybridModels:
    """One HMM2 per label over ``shared``'s states (label order = state order). Transitions are
    uniform on the topology, or copied from ``init_from`` (label -> HMM2 of the same size, e.g.
    the Gaussian recogniser's models)."""
    labels = list(labels)
    sizes = {lab: int(n_states[lab] if isinstance(n_states, Mapping) else n_states) for lab in labels}
    if sum(sizes.values()) != shared.n_states:
        raise ValueError(f"shared: has {shared.n_states} states, the labels' models {sum(sizes.values())}")
    offsets, off, models = {}, 0, {}
    for lab in labels:
        offsets[lab] = off
        m = build_model(EmissionView(shared, off, sizes[lab]), sizes[lab], topology=topology, skip=skip, end="exit")
        if init_from is not None and lab in init_from and init_from[lab].n_states == sizes[lab]:
            m.set_params(**transition_probs(init_from[lab]))
        models[lab] = m
        off += sizes[lab]
    return HybridModels(labels, offsets, shared, models, sizes)


# ----------------------------------------------------------------------------- alignment
@torch.no_grad()
def run_log_obs(hm: HybridModels, x: Tensor, models: Mapping | None = None) -> Tensor:
    """(T, N_total) float64 emission scores of one run: the shared emission's, or those of other
    per-label ``models`` (e.g. Gaussian HMM2s) stacked in the shared state order."""
    if models is None:
        return hm.shared.log_prob(x[None])[0].double()
    return torch.cat([models[lab].emission.log_prob(x.to(models[lab].dtype)).double() for lab in hm.labels], -1)


def _params64(model) -> HMM2Params:
    p = model.log_params()
    return HMM2Params(*[t.detach().double().cpu() for t in p[:5]], p.structure.to("cpu"))


def _label_batches(hm: HybridModels, runs, log_obs: Sequence[Tensor]):
    """label -> (padded log_obs (S, Lmax, n), lengths (S,), [(run, start, end)])."""
    out: dict[str, list] = {lab: [] for lab in hm.labels}
    for r, ((x, segs), lo) in enumerate(zip(runs, log_obs)):
        for s in segs:
            if s.label in out and s.end > s.start:
                o, n = hm.offsets[s.label], hm.sizes[s.label]
                out[s.label].append((r, s.start, s.end, lo[s.start : s.end, o : o + n]))
    batches = {}
    for lab, items in out.items():
        if not items:
            continue
        L = torch.tensor([it[3].shape[0] for it in items])
        X = torch.zeros(len(items), int(L.max()), hm.sizes[lab], dtype=torch.float64)
        for b, it in enumerate(items):
            X[b, : L[b]] = it[3]
        batches[lab] = (X, L, [it[:3] for it in items])
    return batches


def _uniform(n_frames: int, n_states: int) -> Tensor:
    return (torch.arange(n_frames) * n_states // max(n_frames, 1)).clamp(max=n_states - 1)


def uniform_alignment(hm: HybridModels, runs) -> list[Tensor]:
    """State targets (T,) per run: each segment spread evenly over its model's states."""
    out = []
    for x, segs in runs:
        y = torch.full((x.shape[0],), -1, dtype=torch.long)
        for s in segs:
            if s.label in hm.offsets and s.end > s.start:
                y[s.start : s.end] = hm.offsets[s.label] + _uniform(s.end - s.start, hm.sizes[s.label])
        out.append(y)
    return out


@torch.no_grad()
def align(hm: HybridModels, runs, models: Mapping | None = None) -> list[Tensor]:
    """Viterbi forced alignment of every labelled segment with its label's HMM2 (transitions of
    ``hm.models``; emissions scored on the whole run, so context windows see across segment
    edges; ``models`` other per-label HMM2s whose emissions score instead). Segments the model
    cannot generate (shorter than its chain) are spread evenly. -> targets (T,) per run."""
    log_obs = [run_log_obs(hm, x, models) for x, _ in runs]
    out = [torch.full((x.shape[0],), -1, dtype=torch.long) for x, _ in runs]
    for lab, (X, L, where) in _label_batches(hm, runs, log_obs).items():
        vit = inference.viterbi(_params64(hm.models[lab]), X, L)
        for b, (r, a, e) in enumerate(where):
            path = vit.states[b, : e - a]
            if bool((path < 0).any()) or not math.isfinite(float(vit.log_prob[b])):
                path = _uniform(e - a, hm.sizes[lab])
            out[r][a:e] = hm.offsets[lab] + path.cpu()
    return out


def state_counts(hm: HybridModels, targets: Sequence[Tensor]) -> Tensor:
    y = torch.cat([t[t >= 0] for t in targets])
    return torch.bincount(y, minlength=hm.n_states).double()


@torch.no_grad()
def transition_probs(model) -> dict[str, Tensor]:
    """float64 probabilities of an ``end="exit"`` HMM2: start_probs, trans1, trans2 (dense), exit1, exit2."""
    e2 = model.exit2.double().cpu()
    return {
        "start_probs": model.start_probs.double().cpu(),
        "trans1": model.trans1.double().cpu(),
        "trans2": model.trans2.double().cpu(),
        "exit1": model.exit1.double().cpu(),
        "exit2": torch.where(torch.isfinite(e2), e2, torch.zeros_like(e2)),
    }


@torch.no_grad()
def fit_transitions(
    hm: HybridModels, runs, n_iter: int = 5, normalization: str = "second_order", pseudocount: float = 0.0
) -> dict[str, list[float]]:
    """Baum-Welch on the labelled segments with the emission fixed: start, transitions and exits
    of every label's HMM2 are re-estimated by the EM M-step (``training.stats``) from the
    expected counts on each model's structure (the shared network's scores are computed once,
    on whole runs). Returns label -> total log-likelihood before each M-step."""
    log_obs = [run_log_obs(hm, x) for x, _ in runs]
    history: dict[str, list[float]] = {}
    for lab, (X, L, _) in _label_batches(hm, runs, log_obs).items():
        model, hist = hm.models[lab], []
        s = model.structure
        exits = model.end == "exit"
        for _ in range(int(n_iter)):
            c = inference.expected_counts(_params64(model), X, L)
            ok = torch.isfinite(c.log_lik)
            if not bool(ok.any()):
                break
            hist.append(float(c.log_lik[ok].sum()))
            stats = HMM2Stats.zeros(s, {})
            stats.start += c.start_counts.cpu()
            stats.trans1 += s.dense_pairs(c.trans1_counts.cpu())
            stats.trans2 += c.triple_counts.cpu()
            stats.end1 += c.end1_counts.cpu()
            stats.end2 += c.end2_counts.cpu()
            old = model.transition_probs()
            old = TransitionProbs(*[t.cpu() for t in old])
            if pseudocount > 0:
                stats = with_pseudocounts(stats, old, pseudocount, exits)
            new, _ = mstep_transitions(stats, old, s, normalization, exits=exits)
            model.write_transitions(TransitionProbs(*[t.to(model.device) for t in new]))
        history[lab] = hist
    return history


# ----------------------------------------------------------------------------- frame training
class FrameChunks(Dataset):
    """Chunks of ``chunk`` target frames of every run, with ``margin`` extra frames either side
    (target -1) so context windows see the real neighbours: items (x (L, D), y (L,))."""

    def __init__(self, xs: Sequence[Tensor], targets: Sequence[Tensor], chunk: int = 64, margin: int = 0) -> None:
        if chunk < 1:
            raise ValueError(f"chunk: expected a positive integer, got {chunk}")
        self.items = []
        for x, y in zip(xs, targets):
            T = x.shape[0]
            for s in range(0, T, chunk):
                e = min(T, s + chunk)
                a, b = max(0, s - margin), min(T, e + margin)
                yy = torch.full((b - a,), -1, dtype=torch.long)
                yy[s - a : e - a] = y[s:e]
                if bool((yy >= 0).any()):
                    self.items.append((x[a:b], yy))

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int):
        return self.items[i]

    def collate(self, items):
        """A batch of items (:func:`collate_chunks`); no item (an empty share of a global
        batch): ``x (0, 0, D)``, ``y (0, 0)``, ``lengths (0,)``."""
        if not items:
            x0 = self.items[0][0] if self.items else torch.zeros(0, 0)
            return (
                x0.new_zeros(0, 0, x0.shape[-1]),
                torch.zeros(0, 0, dtype=torch.long),
                torch.zeros(0, dtype=torch.long),
            )
        return collate_chunks(items)


def collate_chunks(items):
    """Items ``(x (L_b, D), y (L_b,))`` -> ``X (B, L, D)`` zero-padded, ``Y (B, L)`` padded with
    -1, ``lengths (B,)``."""
    L = torch.tensor([x.shape[0] for x, _ in items])
    X = torch.zeros(len(items), int(L.max()), items[0][0].shape[1], dtype=items[0][0].dtype)
    Y = torch.full((len(items), int(L.max())), -1, dtype=torch.long)
    for b, (x, y) in enumerate(items):
        X[b, : L[b]] = x
        Y[b, : L[b]] = y
    return X, Y, L


class GlobalBatchShards(Sampler):
    """Batches of item indices: global batches of ``batch_size`` items (in order, or a new
    permutation from ``generator`` every epoch, the same on every process given the same seed),
    of which this process takes its share ``batch[rank::world_size]``. Every process yields as
    many batches (``ceil(n_items / batch_size)``; a share may be empty), and the shares of the
    k-th batch over the processes make up the k-th batch of one process."""

    def __init__(
        self,
        n_items: int,
        batch_size: int,
        rank: int = 0,
        world_size: int = 1,
        generator: torch.Generator | None = None,
    ) -> None:
        if int(batch_size) < 1:
            raise ValueError(f"batch_size: expected a positive integer, got {batch_size!r}")
        if not 0 <= int(rank) < int(world_size):
            raise ValueError(f"rank: expected 0 <= rank < world_size ({world_size}), got {rank!r}")
        self.n_items, self.batch_size = int(n_items), int(batch_size)
        self.rank, self.world_size, self.generator = int(rank), int(world_size), generator

    def __len__(self) -> int:
        return -(-self.n_items // self.batch_size)

    def __iter__(self):
        if self.generator is not None:
            order = torch.randperm(self.n_items, generator=self.generator).tolist()
        else:
            order = list(range(self.n_items))
        for s in range(0, self.n_items, self.batch_size):
            yield order[s : s + self.batch_size][self.rank :: self.world_size]


def _sharded_loader(dataset, trainer, batch_size: int, generator=None, collate=None) -> DataLoader:
    """This process's loader of global batches (:class:`GlobalBatchShards`) under ``trainer``."""
    sampler = GlobalBatchShards(len(dataset), batch_size, trainer.global_rank, trainer.world_size, generator)
    return DataLoader(dataset, batch_sampler=sampler, collate_fn=collate or dataset.collate)


def _zero_touching(module: nn.Module) -> Tensor:
    """0 times every trainable parameter: a term that puts each of them in the loss (DDP waits
    for a gradient of every parameter, also on a process whose share of the batch is empty)."""
    return sum((p.sum() for p in module.parameters() if p.requires_grad), torch.zeros(())) * 0.0


def _world(module) -> int:
    return module.trainer.world_size if module._trainer is not None else 1


def _lightning():
    import lightning as L

    return L


class FrameModule(_lightning().LightningModule):
    """Cross-entropy of the network's state scores against aligned targets (-1 ignored); an
    ensemble network fits one cross-entropy per member (their mean is the loss), its frame
    accuracy is that of the members' mean posterior."""

    def __init__(
        self,
        emission,
        lr: float = 3e-3,
        weight_decay: float = 1e-4,
        max_epochs: int = 100,
        label_smoothing: float = 0.0,
    ) -> None:
        super().__init__()
        self.emission = emission
        # max_epochs: the length of the cosine learning-rate schedule
        self.lr, self.weight_decay, self.max_epochs = float(lr), float(weight_decay), int(max_epochs)
        self.label_smoothing = float(label_smoothing)

    def _step(self, batch, stage: str):
        """The loss of this process's share of a global batch: its frames' cross-entropy over
        the global batch's frame count, times the number of processes (DDP averages the
        gradients). The logged loss and frame accuracy are those of the global batch."""
        x, y, lengths = batch
        zero = _zero_touching(self.emission)
        if len(lengths):
            members = (
                self.emission.member_logits(x, lengths).float()
                if hasattr(self.emission, "member_logits")
                else self.emission.logits(x, lengths).float().unsqueeze(0)
            )
            keep = y >= 0
            target = y[keep]
            ce = torch.stack(
                [
                    nn.functional.cross_entropy(m[keep], target, reduction="sum", label_smoothing=self.label_smoothing)
                    for m in members
                ]
            ).mean()
            post = torch.logsumexp(torch.log_softmax(members[:, keep], -1), 0)  # the members' mean posterior
            correct, n = float((post.argmax(-1) == target).sum()), float(keep.sum())
        else:  # an empty share of the global batch
            ce, correct, n = zero, 0.0, 0.0
        local = torch.tensor([n, float(ce.detach()), correct], dtype=torch.float64)
        n_all, ce_all, correct_all = world_sum(self, local).tolist()
        if n_all == 0:
            raise ValueError("train_targets: a batch without any target frame on any process")
        size = int(n_all)
        self.log(
            f"{stage}/loss", ce_all / n_all, on_epoch=True, on_step=False, batch_size=size, prog_bar=stage == "val"
        )
        self.log(f"{stage}/frame_accuracy", correct_all / n_all, on_epoch=True, on_step=False, batch_size=size)
        return ce / n_all * _world(self) + zero

    def training_step(self, batch, batch_idx):
        return self._step(batch, "train")

    def validation_step(self, batch, batch_idx):
        return self._step(batch, "val")

    def configure_optimizers(self):
        opt = torch.optim.AdamW(
            [p for p in self.emission.parameters() if p.requires_grad], lr=self.lr, weight_decay=self.weight_decay
        )
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, self.max_epochs))
        return {"optimizer": opt, "lr_scheduler": sched}


class _BestWeights(_lightning().Callback):
    """Keeps ``emission``'s weights of the epoch with the best ``monitor`` (lowest with
    ``mode="min"``, highest with ``"max"``; every process sees the same value)."""

    def __init__(self, emission, monitor: str = "val/loss", mode: str = "min") -> None:
        self.emission, self.monitor, self.sign = emission, monitor, 1.0 if mode == "min" else -1.0
        self.best, self.state, self.epoch = float("inf"), None, -1

    def on_validation_epoch_end(self, trainer, module) -> None:
        if trainer.sanity_checking:
            return
        v = trainer.callback_metrics.get(self.monitor)
        if v is not None and self.sign * float(v) < self.best:
            self.best, self.epoch = self.sign * float(v), int(trainer.current_epoch)
            self.state = copy.deepcopy(self.emission.state_dict())

    @property
    def best_value(self) -> float:
        return self.sign * self.best

    def state_dict(self) -> dict:
        return {"best": self.best, "epoch": self.epoch, "state": self.state}

    def load_state_dict(self, state_dict: dict) -> None:
        self.best, self.epoch, self.state = state_dict["best"], state_dict["epoch"], state_dict["state"]


class _RandomState(_lightning().Callback):
    """The loader's shuffle generator and torch's random state in every checkpoint (restored on
    resume, so the resumed epochs draw what an uninterrupted run draws)."""

    def __init__(self, generator: torch.Generator) -> None:
        self.generator = generator

    def state_dict(self) -> dict:
        return {"generator": self.generator.get_state(), "torch": torch.get_rng_state()}

    def load_state_dict(self, state_dict: dict) -> None:
        self.generator.set_state(state_dict["generator"])
        torch.set_rng_state(state_dict["torch"])


def train_frames(
    emission,
    train_xs,
    train_targets,
    val_xs=None,
    val_targets=None,
    *,
    max_epochs: int = 100,
    patience: int = 10,
    batch_size: int = 16,
    chunk: int = 64,
    lr: float = 3e-3,
    weight_decay: float = 1e-4,
    log_dir: str | None = None,
    name: str = "frames",
    seed: int = 0,
    schedule_epochs: int | None = None,
    label_smoothing: float = 0.0,
    checkpoint_dir: str | None = None,
) -> dict[str, Any]:
    """Train ``emission.network`` on frame targets with Lightning (early stopping on val/loss
    when a validation split is given; the best epoch's weights are restored), where the job
    places its Trainers: ``batch_size`` chunks per step over all processes, each process its
    share (:class:`GlobalBatchShards`), so the result does not depend on the number of
    processes. schedule_epochs: the length of the cosine learning-rate schedule (default
    ``max_epochs``; longer: the first ``max_epochs`` epochs of that schedule, as a run stopped
    early trains). label_smoothing: of the cross-entropy, in [0, 1). checkpoint_dir: a checkpoint
    after every epoch there (``last.ckpt``: weights, optimiser, schedule, early stopping, the best
    epoch so far, the shuffle generator's and torch's random state) and ``done.pt`` at the end; a
    call with the same arguments and folder resumes from ``last.ckpt`` or, after ``done.pt``,
    returns its result without training. Returns best_epoch, best_val_loss, epochs_run."""
    from lightning.pytorch.callbacks import EarlyStopping

    margin = max(emission.left, emission.right)
    ds = FrameChunks(train_xs, train_targets, chunk, margin)
    if len(ds) == 0:
        raise ValueError("train_targets: no frame has a target")
    vds = FrameChunks(val_xs, val_targets, chunk, margin) if val_xs else None
    if vds is not None and not len(vds):
        vds = None
    best = _BestWeights(emission)
    callbacks: list = [best]
    if vds is not None:
        callbacks.append(EarlyStopping(monitor="val/loss", patience=int(patience), mode="min"))
    logger: Any = False
    if log_dir:
        from lightning.pytorch.loggers import TensorBoardLogger

        logger = TensorBoardLogger(log_dir, name=name, default_hp_metric=False)
    if schedule_epochs is not None and int(schedule_epochs) < int(max_epochs):
        raise ValueError(f"schedule_epochs: expected at least max_epochs ({max_epochs}), got {schedule_epochs}")
    if not 0.0 <= float(label_smoothing) < 1.0:
        raise ValueError(f"label_smoothing: expected a value in [0, 1), got {label_smoothing}")
    schedule = int(max_epochs if schedule_epochs is None else schedule_epochs)
    module = FrameModule(
        emission, lr=lr, weight_decay=weight_decay, max_epochs=schedule, label_smoothing=label_smoothing
    )
    torch.manual_seed(int(seed))
    done = os.path.join(checkpoint_dir, "done.pt") if checkpoint_dir else None
    # what a resumed training must share with the one that wrote the folder
    settings = {
        "max_epochs": int(max_epochs),
        "schedule_epochs": schedule,
        "patience": int(patience),
        "batch_size": int(batch_size),
        "chunk": int(chunk),
        "lr": float(lr),
        "weight_decay": float(weight_decay),
        "seed": int(seed),
        "label_smoothing": float(label_smoothing),
        "train_chunks": len(ds),
        "val_chunks": len(vds) if vds is not None else 0,
    }
    if checkpoint_dir:
        _check_settings(checkpoint_dir, settings)
    if done and os.path.exists(done):
        from ..checkpoint import load_checkpoint

        st = load_checkpoint(done, "frame training result")
        emission.load_state_dict(st["state"])
        emission.eval()
        return dict(st["result"])
    g = torch.Generator().manual_seed(int(seed))
    resume = None
    if checkpoint_dir:
        from lightning.pytorch.callbacks import ModelCheckpoint

        callbacks += [_RandomState(g), ModelCheckpoint(dirpath=checkpoint_dir, save_last=True, save_top_k=1)]
        last = os.path.join(checkpoint_dir, "last.ckpt")
        resume = last if os.path.exists(last) else None
    with quiet_lightning():
        # the logged values are already those of every process's frames; no validation split: no val loop
        warnings.filterwarnings("ignore", message=".*sync_dist=True.*")
        warnings.filterwarnings("ignore", message=".*have no `val_dataloader`.*")
        trainer = build_trainer(
            max_epochs=int(max_epochs),
            **_placement(emission),
            logger=logger,
            callbacks=callbacks,
            enable_progress_bar=False,
            enable_checkpointing=bool(checkpoint_dir),
            log_every_n_steps=1,
        )
        train_dl = _sharded_loader(ds, trainer, batch_size, generator=g)
        val_dl = _sharded_loader(vds, trainer, batch_size) if vds is not None else None
        emission.train()
        trainer.fit(module, train_dl, val_dl, ckpt_path=resume)
    emission.eval()
    if best.state is not None:
        emission.load_state_dict(best.state)
    result = {"best_epoch": best.epoch, "best_val_loss": best.best, "epochs_run": int(trainer.current_epoch)}
    if done and not trainer.interrupted and trainer.global_rank == 0:
        from ..checkpoint import save_checkpoint

        save_checkpoint({"state": emission.state_dict(), "result": result}, done)
    return result


def _check_settings(checkpoint_dir: str, settings: dict) -> None:
    """Write ``settings.json`` into a new checkpoint folder, or refuse a folder written by a
    training with other settings (``ValueError`` naming it)."""
    import json

    from ..io_utils import atomic_write_text, read_json

    path = os.path.join(checkpoint_dir, "settings.json")
    if os.path.exists(path):
        old = read_json(path, "frame training settings")
        if old != settings:
            diff = sorted(k for k in set(old) | set(settings) if old.get(k) != settings.get(k))
            raise ValueError(
                f"checkpoint_dir: {checkpoint_dir} holds a frame training with other settings ({', '.join(diff)}); "
                "use another folder to train anew"
            )
        return
    os.makedirs(checkpoint_dir, exist_ok=True)
    atomic_write_text(path, json.dumps(settings, indent=1))


def _placement(emission) -> dict[str, str]:
    """A Trainer's accelerator for ``emission``: on the CPU, where the job places its Trainers
    (``trainer_defaults``), else that of the emission's device."""
    return {} if _emission_device(emission) == "cpu" else {"accelerator": "auto"}


def _emission_device(emission) -> str:
    p = next(iter(emission.parameters()), None)
    return p.device.type if p is not None else "cpu"


def frame_train(
    hm: HybridModels,
    runs,
    val_runs=None,
    *,
    n_rounds: int = 2,
    initial: str | Mapping = "uniform",
    transition_iter: int = 3,
    normalization: str = "second_order",
    log_dir: str | None = None,
    checkpoint_dir: str | None = None,
    **train_kw: Any,
) -> list[dict]:
    """Alternate forced alignment and frame training (hybrid speech-recognition style).

    initial: ``"uniform"`` (segments spread evenly over their model's states) or per-label
    HMM2s (e.g. Gaussian ones) whose Viterbi alignment gives the first targets. Every round:
    priors from the targets, input normalisation (first round), network training (early
    stopping on ``val_runs``), re-alignment with the hybrid models, then ``transition_iter``
    EM iterations of the transitions with the network fixed. checkpoint_dir: each round's
    network training checkpointed (and resumed) in ``checkpoint_dir/round<r>`` (``train_frames``).
    Returns one record per round."""
    shared = hm.shared
    if isinstance(initial, str):
        if initial != "uniform":
            raise ValueError(f"initial: expected 'uniform' or per-label models, got {initial!r}")
        targets = uniform_alignment(hm, runs)
        val_targets = uniform_alignment(hm, val_runs) if val_runs else None
    else:
        targets = align(hm, runs, models=initial)
        val_targets = align(hm, val_runs, models=initial) if val_runs else None
    frames = torch.cat([x for x, _ in runs])
    if hasattr(shared, "fit_normalization"):  # the tree bins of a ple encoding read the first targets
        shared.fit_normalization(frames, torch.cat(targets))
    history = []
    for r in range(int(n_rounds)):
        shared.set_priors(state_counts(hm, targets))
        rep = train_frames(
            shared,
            [x for x, _ in runs],
            targets,
            [x for x, _ in val_runs] if val_runs else None,
            val_targets,
            log_dir=log_dir,
            name=f"round{r}",
            checkpoint_dir=os.path.join(checkpoint_dir, f"round{r}") if checkpoint_dir else None,
            **train_kw,
        )
        new = align(hm, runs)
        changed = float(
            sum(int(((a != b) & (b >= 0)).sum()) for a, b in zip(new, targets))
            / max(1, sum(int((b >= 0).sum()) for b in targets))
        )
        targets = new
        if val_runs:
            val_targets = align(hm, val_runs)
        shared.set_priors(state_counts(hm, targets))
        trans = fit_transitions(hm, runs, transition_iter, normalization) if transition_iter > 0 else {}
        history.append(
            {
                "round": r,
                **rep,
                "alignment_changed": changed,
                "transition_log_lik": {k: v[-1] for k, v in trans.items() if v},
            }
        )
        log.info("hybrid round %d: %s", r, history[-1])
    return history


def split_runs(runs, fraction: float):
    """A validation split of training runs: the last ``fraction`` of the runs when there are at
    least 4, else the last ``fraction`` of every run in time (segments clipped)."""
    if not 0 < fraction < 1:
        raise ValueError(f"fraction: expected a value in (0, 1), got {fraction}")
    if len(runs) >= 4:
        k = max(1, int(round(fraction * len(runs))))
        return list(runs[:-k]), list(runs[-k:])
    tr, va = [], []
    for x, segs in runs:
        cut = int(round((1 - fraction) * x.shape[0]))
        tr.append((x[:cut], [Seg(s.start, min(s.end, cut), s.label) for s in segs if s.start < cut]))
        va.append((x[cut:], [Seg(max(s.start, cut) - cut, s.end - cut, s.label) for s in segs if s.end > cut]))
    return tr, va


# ----------------------------------------------------------------------------- sequence training
def _chunks(runs, chunk_frames: int):
    """Cut runs at segment boundaries into pieces of about ``chunk_frames`` frames: (x, segs)."""
    out = []
    for x, segs in runs:
        segs = sorted(segs, key=lambda s: s.start)
        cur, a = [], None
        for s in segs:
            if a is None:
                a = s.start
            cur.append(s)
            if s.end - a >= chunk_frames:
                out.append((x[a : s.end], [Seg(t.start - a, t.end - a, t.label) for t in cur]))
                cur, a = [], None
        if cur:
            e = cur[-1].end
            out.append((x[a:e], [Seg(t.start - a, t.end - a, t.label) for t in cur]))
    return out


def _detached(params: HMM2Params, dtype) -> HMM2Params:
    return HMM2Params(*[p.detach().to(dtype) for p in params[:5]], params.structure)


class SequenceTarget(NamedTuple):
    """One run chunk for sequence training: frames (T, D), its labelled network's parameters,
    the shared state of every numerator state (N_num,) and, for the boost and the frame term,
    the label number of every frame (T,) long (-1: no label; None: not given)."""

    x: Tensor
    numerator: HMM2Params
    numerator_index: Tensor
    frame_labels: Tensor | None = None


def label_log_posteriors(log_post: Tensor, state_labels: Tensor, n_labels: int) -> Tensor:
    """(..., N) state log-posteriors -> (..., n_labels) label log-posteriors (log of the summed
    posteriors of each label's states; ``state_labels (N,)`` long)."""
    top = log_post.detach().amax(-1, keepdim=True)
    top = torch.where(torch.isfinite(top), top, torch.zeros_like(top))
    p = torch.exp(log_post - top)
    tot = p.new_zeros(*p.shape[:-1], n_labels).index_add(-1, state_labels.to(p.device), p)
    return torch.log(tot) + top


def _params_to(params: HMM2Params, device) -> HMM2Params:
    return HMM2Params(*[p.to(device) for p in params[:5]], params.structure.to(device))


class SequenceModule(_lightning().LightningModule):
    """Sequence training of a shared network emission (:func:`sequence_train`, whose arguments
    it takes): every step this process's share of a global batch of chunks (kept chunks only,
    a new order every epoch from ``seed``), the objective over the global batch's frames times
    the number of processes (DDP averages the gradients); ``history`` per epoch from sums over
    the processes. With ``val_targets`` (:class:`ValidatedSequenceModule`) every epoch ends
    with the objective of the validation chunks, ``val/objective_per_frame`` (the trained
    objective, boost and frame term included) and ``val/mmi_per_frame`` (numerator minus the
    boosted denominator), those of all validation frames on every process."""

    def __init__(
        self,
        shared,
        targets: Sequence[SequenceTarget],
        numerators: Sequence[HMM2Params],
        denominator: HMM2Params | None,
        denominator_index: Tensor | None,
        *,
        objective: str,
        lr: float,
        batch_size: int,
        weight_decay: float,
        seed: int,
        boost: float,
        frame_weight: float,
        state_labels: Tensor | None,
        writer=None,
        val_targets: Sequence[SequenceTarget] = (),
    ) -> None:
        super().__init__()
        self.shared = shared
        self.targets, self.numerators = list(targets), list(numerators)
        self.val_targets = list(val_targets)
        self.val_numerators = [_detached(t.numerator, shared.dtype) for t in self.val_targets]
        self.denominator, self.denominator_index = denominator, denominator_index
        self.objective, self.lr, self.weight_decay = objective, float(lr), float(weight_decay)
        self.batch_size, self.seed = int(batch_size), int(seed)
        self.boost, self.frame_weight, self.state_labels = float(boost), float(frame_weight), state_labels
        self.n_labels = int(state_labels.max()) + 1 if state_labels is not None else 0
        self.writer = writer
        self.history: list[dict] = []
        self._totals = torch.zeros(4, dtype=torch.float64)  # frames, numerator, denominator, frame term

    def _kept(self, targets: list[SequenceTarget], numerators: list[HMM2Params], what: str) -> list[int]:
        """The chunks their labelled network can generate (each process scores its share
        ``rank::world_size``; the verdicts summed over the processes)."""
        rank, world = (self.trainer.global_rank, self.trainer.world_size) if self._trainer is not None else (0, 1)
        ok = torch.zeros(len(targets), dtype=torch.float64)
        was = self.shared.training
        self.shared.eval()
        with torch.no_grad():
            for k in range(rank, len(targets), world):
                t = targets[k]
                lo = self.shared.log_prob(t.x[None].to(self.device))[..., t.numerator_index.to(self.device)]
                ll = inference.log_likelihood(numerators[k], lo, torch.tensor([t.x.shape[0]]))
                ok[k] = float(bool(torch.isfinite(ll).all()))
        self.shared.train(was)
        ok = world_sum(self, ok)
        keep = [k for k in range(len(targets)) if ok[k] > 0]
        if len(keep) < len(targets):
            log.warning(
                "sequence training: %d of %d %s chunks cannot be generated by their labelled network; left out",
                len(targets) - len(keep),
                len(targets),
                what,
            )
        if not keep:
            raise ValueError(f"{what}: no chunk can be generated by its labelled network")
        return keep

    def train_dataloader(self) -> DataLoader:
        dev = self.device
        self.numerators = [_params_to(p, dev) for p in self.numerators]
        if self.denominator is not None:
            self.denominator = _params_to(self.denominator, dev)
            self.denominator_index = self.denominator_index.to(dev)
        g = torch.Generator().manual_seed(self.seed)
        keep = self._kept(self.targets, self.numerators, "targets")
        return _sharded_loader(keep, self.trainer, self.batch_size, generator=g, collate=list)

    def configure_optimizers(self):
        params = [p for p in self.shared.parameters() if p.requires_grad]
        return torch.optim.Adam(params, lr=self.lr, weight_decay=self.weight_decay)

    def on_train_epoch_start(self) -> None:
        self._totals.zero_()

    def _objective(self, batch: list[int], targets, numerators) -> tuple[Tensor, Tensor]:
        """The objective of this process's chunks ``batch`` (indices into ``targets``) and the
        sums of the global batch: frames, numerator, denominator, frame term (float64)."""
        shared, dev = self.shared, self.device
        obj, num_sum, den_sum, frame_sum, n_frames = _zero_touching(shared), 0.0, 0.0, 0.0, 0.0
        if batch:
            idx = batch
            Ls = torch.tensor([targets[k].x.shape[0] for k in idx])
            X = torch.zeros(len(idx), int(Ls.max()), targets[idx[0]].x.shape[1], dtype=targets[idx[0]].x.dtype)
            for b, k in enumerate(idx):
                X[b, : Ls[b]] = targets[k].x
            lo = shared.log_prob(X.to(dev), Ls)  # (B, T, N_total), with grad
            num = torch.stack(
                [
                    inference.log_likelihood(
                        numerators[k], lo[b : b + 1, : Ls[b]][..., targets[k].numerator_index.to(dev)], Ls[b : b + 1]
                    )[0]
                    for b, k in enumerate(idx)
                ]
            )
            obj = num.sum()
            num_sum = float(num.detach().sum())
            ref = None
            if self.boost > 0 or self.frame_weight > 0:
                ref = torch.full((len(idx), X.shape[1]), -1, dtype=torch.long)
                for b, k in enumerate(idx):
                    ref[b, : Ls[b]] = targets[k].frame_labels
                ref = ref.to(dev)
            if self.objective == "mmi":
                den_obs = lo[..., self.denominator_index]
                if self.boost > 0:
                    den_lab = self.state_labels.to(dev)[self.denominator_index]
                    wrong = (den_lab[None, None, :] != ref[:, :, None]) & (ref[:, :, None] >= 0)
                    den_obs = den_obs + self.boost * wrong.to(den_obs.dtype)
                d = inference.log_likelihood(self.denominator, den_obs, Ls)
                obj = obj - d.sum()
                den_sum = float(d.detach().sum())
            if self.frame_weight > 0:
                prior = shared.log_prior.to(device=lo.device, dtype=lo.dtype)
                lab_lp = label_log_posteriors(lo + shared.alpha * prior, self.state_labels, self.n_labels)
                on = ref >= 0
                picked = lab_lp.gather(-1, ref.clamp_min(0)[..., None])[..., 0]
                frame_term = torch.where(on, picked, torch.zeros_like(picked)).sum()
                obj = obj + self.frame_weight * frame_term
                frame_sum = float(frame_term.detach())
            n_frames = float(Ls.sum())
        total = world_sum(self, torch.tensor([n_frames, num_sum, den_sum, frame_sum], dtype=torch.float64))
        return obj, total

    def training_step(self, batch: list[int], batch_idx: int):
        zero = _zero_touching(self.shared)
        obj, total = self._objective(batch, self.targets, self.numerators)
        self._totals += total
        return -obj / float(total[0]) * _world(self) + zero

    def on_train_epoch_end(self) -> None:
        frames, num, den, frame_term = self._totals.tolist()
        ep = int(self.current_epoch)
        rec = {
            "epoch": ep,
            "numerator_per_frame": num / frames,
            "denominator_per_frame": den / frames if self.objective == "mmi" else float("nan"),
        }
        rec["mmi_per_frame"] = rec["numerator_per_frame"] - rec["denominator_per_frame"]
        if self.frame_weight > 0:
            rec["frame_log_posterior"] = frame_term / frames
        for key in ("val/objective_per_frame", "val/mmi_per_frame"):
            if key in self.trainer.callback_metrics:
                rec[key.replace("/", "_")] = float(self.trainer.callback_metrics[key])
        self.history.append(rec)
        if self.writer is not None:
            for k, v in rec.items():
                if k != "epoch" and math.isfinite(v):
                    self.writer.add_scalar(f"{self.objective}/{k}", v, ep)
        log.info("sequence training (%s) epoch %d: %s", self.objective, ep, rec)


class ValidatedSequenceModule(SequenceModule):
    """:class:`SequenceModule` with a validation pass over ``val_targets`` after every epoch
    (each process its share of every batch of ``batch_size`` chunks)."""

    def val_dataloader(self) -> DataLoader:
        self.val_numerators = [_params_to(p, self.device) for p in self.val_numerators]
        keep = self._kept(self.val_targets, self.val_numerators, "val_targets")
        return _sharded_loader(keep, self.trainer, self.batch_size, collate=list)

    def validation_step(self, batch: list[int], batch_idx: int) -> None:
        _, total = self._objective(batch, self.val_targets, self.val_numerators)
        frames, num, den, frame_term = total.tolist()
        mmi = num - den if self.objective == "mmi" else num
        size = int(frames)
        self.log("val/objective_per_frame", (mmi + self.frame_weight * frame_term) / frames, batch_size=size)
        self.log("val/mmi_per_frame", mmi / frames, batch_size=size)


def sequence_train(
    shared,
    targets: Sequence[SequenceTarget],
    denominator: HMM2Params | None = None,
    denominator_index: Tensor | None = None,
    *,
    objective: str = "mmi",
    n_epochs: int = 5,
    lr: float = 1e-3,
    batch_size: int = 8,
    weight_decay: float = 0.0,
    seed: int = 0,
    log_dir: str | None = None,
    name: str = "sequence",
    boost: float = 0.0,
    frame_weight: float = 0.0,
    state_labels: Tensor | None = None,
    val_targets: Sequence[SequenceTarget] | None = None,
    patience: int | None = None,
) -> list[dict]:
    """End-to-end training of the shared emission's network: the gradient of each
    log-likelihood with respect to the emission log-densities is its state posteriors
    (``inference.FusedLogLikelihood``), back-propagated into the network.

    objective ``"mmi"``: maximise sum_c [log p(x_c | numerator of c) - log p(x_c | denominator)]
    over the chunks c (numerator: the labelled network of the chunk, denominator: the free
    grammar network, both compiled by the caller, e.g. ``experiments.hybrid``); ``"ml"``: the
    numerator term only. Transitions stay fixed (their parameters are detached; re-estimate
    them with :func:`fit_transitions`). Chunks whose numerator is -inf are left out.

    ``boost`` > 0 (boosted MMI): the denominator's log-densities are raised by ``boost`` at every
    frame whose state's label (``state_labels (N_total,)``, label numbers) differs from the
    frame's reference label (``SequenceTarget.frame_labels``). ``frame_weight`` > 0 adds
    ``frame_weight`` times the frames' label log-posterior (the per-frame cross-entropy on the
    reference labels, the network's log-posteriors ``log_prob + alpha * log_prior``) to the
    objective. Returns per epoch the mean numerator and denominator log-likelihood per frame
    (and the frame term's mean log-posterior when used).

    A Lightning fit of :class:`SequenceModule` (Adam), where the job places its Trainers: a step
    is a global batch of ``batch_size`` chunks, each process computing its share, the objective
    normalised by the global batch's frames, so the result does not depend on the number of
    processes.

    ``val_targets`` (chunks of held-out runs): after every epoch their objective per frame
    (``val_objective_per_frame``, boost and frame term included; ``val_mmi_per_frame`` without
    the frame term, for ``"ml"`` the numerator) goes into the history, and the network of the
    epoch with the highest validation objective is restored at the end (every record's
    ``best_epoch``); ``patience``: stop after that many epochs without a better one."""
    if objective not in ("mmi", "ml"):
        raise ValueError(f"objective: expected 'mmi' or 'ml', got {objective!r}")
    if objective == "mmi" and (denominator is None or denominator_index is None):
        raise ValueError("denominator: MMI needs the free grammar network's parameters and state index")
    if not (boost >= 0 and math.isfinite(boost)):
        raise ValueError(f"boost: expected a finite number >= 0, got {boost!r}")
    if not (frame_weight >= 0 and math.isfinite(frame_weight)):
        raise ValueError(f"frame_weight: expected a finite number >= 0, got {frame_weight!r}")
    if boost > 0 and objective != "mmi":
        raise ValueError("boost: only the mmi objective has a denominator to boost")
    targets = list(targets)
    if not targets:
        raise ValueError("targets: no chunk to train on")
    if boost > 0 or frame_weight > 0:
        if state_labels is None:
            raise ValueError("state_labels: the boost and the frame term need the label of every shared state")
        state_labels = torch.as_tensor(state_labels, dtype=torch.long)
        if state_labels.shape != (shared.n_states,):
            raise ValueError(f"state_labels: expected ({shared.n_states},), got {tuple(state_labels.shape)}")
        for what, chunks in (("targets", targets), ("val_targets", val_targets or ())):
            missing = [
                k for k, t in enumerate(chunks) if t.frame_labels is None or t.frame_labels.shape[0] != t.x.shape[0]
            ]
            if missing:
                raise ValueError(f"{what}: chunk(s) {missing[:5]} lack frame_labels of their length")
        if frame_weight > 0 and not hasattr(shared, "log_prior"):
            raise ValueError("frame_weight: the emission has no state priors (log_prob + alpha * log_prior)")
    if patience is not None and (val_targets is None or int(patience) < 1):
        raise ValueError(f"patience: expected a positive integer with val_targets, got {patience!r}")
    dt = shared.dtype
    if int(n_epochs) < 1:
        return []
    writer = None
    if log_dir:
        import os

        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(os.path.join(log_dir, name))
    validated = bool(val_targets)
    module = (ValidatedSequenceModule if validated else SequenceModule)(
        shared,
        targets,
        [_detached(t.numerator, dt) for t in targets],
        _detached(denominator, dt) if denominator is not None else None,
        denominator_index,
        objective=objective,
        lr=lr,
        batch_size=batch_size,
        weight_decay=weight_decay,
        seed=seed,
        boost=boost,
        frame_weight=frame_weight,
        state_labels=state_labels,
        writer=writer,
        val_targets=list(val_targets or ()),
    )
    from lightning.pytorch.callbacks import EarlyStopping

    callbacks: list = []
    best = _BestWeights(shared, "val/objective_per_frame", "max")
    if validated:
        callbacks.append(best)
        if patience is not None:
            callbacks.append(EarlyStopping(monitor="val/objective_per_frame", patience=int(patience), mode="max"))
    try:
        with quiet_lightning():
            trainer = build_trainer(
                max_epochs=int(n_epochs),
                **_placement(shared),
                logger=False,
                callbacks=callbacks,
                enable_progress_bar=False,
                enable_checkpointing=False,
            )
            shared.train()
            trainer.fit(module)
    finally:
        shared.eval()
        if writer is not None:
            writer.close()
    if validated and best.state is not None:
        shared.load_state_dict(best.state)
        for rec in module.history:
            rec["best_epoch"] = best.epoch
    return module.history


def chunk_runs(runs, chunk_frames: int = 200):
    """Public alias of the chunking used for sequence training (cut at segment boundaries)."""
    return _chunks(runs, chunk_frames)
