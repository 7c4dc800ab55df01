"""Lightning data modules of padded sequence batches: one or several classes per batch
(:class:`PaddedSequenceDataModule`, its shard sampler under DDP), one class per batch
(:class:`ClassBatchDataModule`), or read lazily from disk, each rank its own shard
(:class:`ShardedSequenceDataModule`)."""

from __future__ import annotations

import math
import os
from typing import Iterator, Sequence

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler, TensorDataset

from ...corpora.sharded import SequenceShards

UNEVEN = ("pad", "drop")


class ShardSampler(Sampler[int]):
    """Indices ``rank::world_size`` of ``range(n)`` (optionally shuffled per epoch with a fixed
    seed): disjoint shards whose union is ``range(n)``, each index once. Shards of unequal size
    get as many batches under DDP through empty batches (``trainer.equal_batches``,
    :func:`~hmm2torch.training.lightning.equalise_batches`), never through repeated indices."""

    def __init__(self, n: int, rank: int = 0, world_size: int = 1, shuffle: bool = False, seed: int = 0):
        self.n, self.rank, self.world, self.shuffle, self.seed = n, rank, world_size, shuffle, seed
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def _indices(self) -> list[int]:
        if self.shuffle:
            g = torch.Generator().manual_seed(self.seed + self.epoch)
            idx = torch.randperm(self.n, generator=g).tolist()
        else:
            idx = list(range(self.n))
        return idx[self.rank :: self.world]

    def __iter__(self):
        return iter(self._indices())

    def __len__(self) -> int:
        return len(self._indices())


def check_pad_shards(pad_shards: object) -> None:
    """``pad_shards`` is gone: a true value is a ``ValueError`` that names what replaced it (the
    shorter shards repeated sequences, which EM counted twice)."""
    if pad_shards:
        raise ValueError(
            "pad_shards: repeating sequences to even out the shards is no longer supported (EM counted the "
            "repeats twice); under DDP trainer.equal_batches=true (set by trainer=ddp and trainer=slurm) ends "
            "the shorter shards with empty batches instead, which is exact; drop data.pad_shards"
        )


def collate_padded(items):
    x = torch.stack([it[0] for it in items])
    lengths = torch.stack([it[1] for it in items])
    labels = torch.stack([it[2] for it in items])
    T = int(lengths.max())
    return x[:, :T], lengths, labels


class PaddedSequenceDataModule(L.LightningDataModule):
    """Padded sequences ``x (B, T, D)`` with ``lengths (B,)`` and class ``labels (B,)``; under
    DDP each process reads its shard (:class:`ShardSampler`). ``pad_shards``: kept only to refuse
    a true value (:func:`check_pad_shards`)."""

    def __init__(
        self,
        x: torch.Tensor,
        lengths: torch.Tensor,
        labels: torch.Tensor | None = None,
        batch_size: int = 32,
        val: tuple | None = None,
        n_classes: int | None = None,
        shuffle: bool = False,
        seed: int = 0,
        pad_shards: bool = False,
    ):
        super().__init__()
        check_pad_shards(pad_shards)
        if not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size: expected a positive integer, got {batch_size!r}")
        lengths = torch.as_tensor(lengths).long()
        if x.dim() != 3 or lengths.shape != (x.shape[0],):
            raise ValueError(
                f"x: expected (B, T, D) with lengths (B,), got {tuple(x.shape)} and {tuple(lengths.shape)}"
            )
        labels = torch.zeros(len(lengths), dtype=torch.long) if labels is None else torch.as_tensor(labels).long()
        self.x, self.lengths, self.labels = x, lengths, labels
        self.val = val
        self.n_classes = int(n_classes if n_classes is not None else int(labels.max()) + 1)
        self.batch_size, self.shuffle, self.seed = batch_size, shuffle, seed

    @property
    def dim(self) -> int:
        return int(self.x.shape[-1])

    def train_tensors(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return self.x, self.lengths, self.labels

    def class_data(self, c: int, split: str = "train"):
        x, ln, lab = self.train_tensors() if split == "train" else self.val
        sel = lab == c
        xs, ls = x[sel], ln[sel]
        if xs.shape[0]:
            xs = xs[:, : int(ls.max())]
        return xs, ls

    def _loader(self, x, lengths, labels, shuffle: bool):
        trainer = getattr(self, "trainer", None)
        rank = trainer.global_rank if trainer is not None else 0
        world = trainer.world_size if trainer is not None else 1
        sampler = ShardSampler(len(lengths), rank, world, shuffle, self.seed)
        return DataLoader(
            TensorDataset(x, lengths, labels), batch_size=self.batch_size, sampler=sampler, collate_fn=collate_padded
        )

    def train_dataloader(self):
        return self._loader(self.x, self.lengths, self.labels, self.shuffle)

    def val_dataloader(self):
        if self.val is None:
            return []
        return self._loader(*self.val, shuffle=False)


class ClassBatchDataModule(L.LightningDataModule):
    """One training set per class: ``xs[c] (B_c, T_c, D_c)`` with ``lengths[c] (B_c,)``, each
    padded to its own longest sequence. Every batch holds sequences of one class only (at most
    ``batch_size`` of them, all of the class by default), so EM runs one E-step per class and
    batch without padding to another class's length; classes may differ in feature dimension.
    ``val``: per class ``(x, lengths)`` or None (the validation log-likelihood of EMModule).
    Under DDP every process reads its own share of the batches."""

    def __init__(
        self,
        xs: Sequence[torch.Tensor],
        lengths: Sequence[torch.Tensor],
        val: Sequence[tuple | None] | None = None,
        batch_size: int | None = None,
    ):
        super().__init__()
        if len(xs) == 0 or len(xs) != len(lengths):
            raise ValueError(
                f"xs: expected one (B, T, D) tensor per class and as many lengths, got {len(xs)} and {len(lengths)}"
            )
        if batch_size is not None and (not isinstance(batch_size, int) or batch_size < 1):
            raise ValueError(f"batch_size: expected a positive integer or None, got {batch_size!r}")
        if val is not None and len(val) != len(xs):
            raise ValueError(f"val: expected one (x, lengths) or None per class ({len(xs)}), got {len(val)}")
        self.xs, self.lengths = [], []
        for c, (x, ln) in enumerate(zip(xs, lengths)):
            ln = torch.as_tensor(ln).long()
            if x.dim() != 3 or ln.shape != (x.shape[0],):
                raise ValueError(
                    f"xs[{c}]: expected (B, T, D) with lengths (B,), got {tuple(x.shape)} and {tuple(ln.shape)}"
                )
            self.xs.append(x)
            self.lengths.append(ln)
        self.val = None if val is None else [None if v is None else (v[0], torch.as_tensor(v[1]).long()) for v in val]
        self.n_classes = len(self.xs)
        self.batch_size = batch_size

    @property
    def dim(self) -> int:
        return int(self.xs[0].shape[-1])

    def class_data(self, c: int, split: str = "train"):
        if split == "train":
            return self.xs[c], self.lengths[c]
        v = self.val[c] if self.val is not None else None
        if v is None:
            return self.xs[c][:0], self.lengths[c][:0]
        return v

    def _chunks(self) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        out = []
        for c, (x, ln) in enumerate(zip(self.xs, self.lengths)):
            bs = len(ln) if self.batch_size is None else self.batch_size
            for s0 in range(0, len(ln), max(bs, 1)):
                lb = ln[s0 : s0 + bs]
                out.append((x[s0 : s0 + bs, : int(lb.max())], lb, torch.full((len(lb),), c, dtype=torch.long)))
        return out

    def train_dataloader(self):
        chunks = self._chunks()
        trainer = getattr(self, "trainer", None)
        rank = trainer.global_rank if trainer is not None else 0
        world = trainer.world_size if trainer is not None else 1
        return DataLoader(chunks, batch_size=None, sampler=ShardSampler(len(chunks), rank, world))


def _rank_world(module: L.LightningDataModule) -> tuple[int, int]:
    trainer = getattr(module, "trainer", None)
    return (trainer.global_rank, trainer.world_size) if trainer is not None else (0, 1)


class _ShardBatches(Dataset):
    """Batch ``b`` of a rank: the sequences ``batches[b]`` read from disk and padded to the
    batch's longest (an empty index array gives the empty batch ``(0, 1, D)``)."""

    def __init__(self, data: SequenceShards, batches: list[np.ndarray], dtype: torch.dtype | None):
        self.data, self.batches, self.dtype = data, batches, dtype

    def __len__(self) -> int:
        return len(self.batches)

    def __getitem__(self, b: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return read_batch(self.data, self.batches[b], self.dtype)


def read_batch(
    data: SequenceShards, indices: np.ndarray, dtype: torch.dtype | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``x (B, T, D)`` zero-padded to the longest of the sequences ``indices`` (in the stored
    dtype, or ``dtype``), ``lengths (B,)``, ``labels (B,)``; B = 0 gives ``x (0, 1, D)``."""
    idx = np.asarray(indices, dtype=np.int64)
    lengths = torch.as_tensor(data.lengths[idx])
    labels = torch.as_tensor(data.labels[idx])
    T = int(lengths.max()) if len(idx) else 1
    np_dtype = data.dtype if dtype is None else torch.empty((), dtype=dtype).numpy().dtype
    x = np.zeros((len(idx), T, data.dim), dtype=np_dtype)
    for k, i in enumerate(idx):
        x[k, : lengths[k]] = data.read(int(i))
    return torch.from_numpy(x), lengths, labels


class ShardedSequenceDataModule(L.LightningDataModule):
    """Sequences read from disk batch by batch, each rank only its shard.

    ``train`` / ``val``: :class:`~hmm2torch.corpora.sharded.SequenceShards` or a path that
    :meth:`SequenceShards.open` reads (a sequence directory, an ``.npz`` file, a corpus
    directory). Rank r of w reads the sequences r, r + w, ... (in that order, the shard of
    :class:`ShardSampler`) in batches of ``batch_size`` consecutive ones, each padded to its own
    longest sequence, in the stored dtype (``dtype``: cast each batch). No rank holds more than
    one batch (``num_workers`` > 0: that many more, read ahead).

    Every rank gets the same number of batches, so nothing waits on a rank that has finished:
    ``uneven="pad"`` (default) ends the shorter shards with empty batches ``x (0, 1, D)`` (EM
    skips them, so its statistics stay those of the whole corpus); ``uneven="drop"`` cuts every
    shard to the shortest one's batch count (the sequences of the cut batches are not used).

    ``reduced_setup`` (default): :class:`EMModule` computes the variance floors and the
    initialisation from statistics of each rank's shard summed over the ranks
    (:mod:`hmm2torch.training.reduced`), never from the whole set on one rank; ``False``: from
    each class read whole (``class_data``, one class at a time on every rank: the in-memory
    initialisation, k-means, restarts and mixtures included). Either way the validation and
    the final log-likelihoods are summed over the ranks' shards. ``class_data`` (for the modules
    that need it) reads every sequence of a class into memory.

    ``in_memory=True``: each rank reads its own shard once, into one array in the stored dtype
    (:meth:`SequenceShards.in_memory`), and serves every epoch from it: a rank holds its shard,
    not the corpus, and reads the disk once rather than every epoch (for EM over many epochs
    when the shards fit the ranks' memory but the corpus does not fit one process)."""

    def __init__(
        self,
        train: SequenceShards | str,
        val: SequenceShards | str | None = None,
        batch_size: int = 32,
        n_classes: int | None = None,
        dtype: torch.dtype | str | None = None,
        uneven: str = "pad",
        num_workers: int = 0,
        in_memory: bool = False,
        reduced_setup: bool = True,
    ):
        super().__init__()
        if not isinstance(reduced_setup, bool):
            raise ValueError(f"reduced_setup: expected true or false, got {reduced_setup!r}")
        self.reduced_setup = reduced_setup
        if not isinstance(batch_size, int) or isinstance(batch_size, bool) or batch_size < 1:
            raise ValueError(f"batch_size: expected a positive integer, got {batch_size!r}")
        if uneven not in UNEVEN:
            raise ValueError(f"uneven: expected one of {UNEVEN}, got {uneven!r}")
        if not isinstance(num_workers, int) or num_workers < 0:
            raise ValueError(f"num_workers: expected a non-negative integer, got {num_workers!r}")
        for name, v in (("train", train), ("val", val)):
            if not (isinstance(v, (SequenceShards, str, os.PathLike)) or (name == "val" and v is None)):
                raise ValueError(f"{name}: expected SequenceShards or a path, got {type(v).__name__}")
        self.train = train if isinstance(train, SequenceShards) else SequenceShards.open(train)
        if isinstance(val, (str, os.PathLike)):
            val = SequenceShards.open(val, split="validation")
        self.val = val
        if len(self.train) == 0:
            raise ValueError("train: no sequence")
        if val is not None and val.dim != self.train.dim:
            raise ValueError(f"val: dimension {val.dim}, the training sequences have {self.train.dim}")
        self.n_classes = int(n_classes if n_classes is not None else int(self.train.labels.max()) + 1)
        if isinstance(dtype, str):
            if not isinstance(getattr(torch, dtype, None), torch.dtype) or not getattr(torch, dtype).is_floating_point:
                raise ValueError(f"dtype: expected a torch floating dtype name (float32, float64), got {dtype!r}")
            dtype = getattr(torch, dtype)
        if not isinstance(in_memory, bool):
            raise ValueError(f"in_memory: expected true or false, got {in_memory!r}")
        self.batch_size, self.dtype, self.uneven, self.num_workers = batch_size, dtype, uneven, num_workers
        self.in_memory = in_memory
        self._loaded: dict[tuple[str, int, int], SequenceShards] = {}

    @property
    def dim(self) -> int:
        return self.train.dim

    def _split(self, split: str) -> SequenceShards | None:
        if split not in ("train", "val"):
            raise ValueError(f"split: expected 'train' or 'val', got {split!r}")
        return self.train if split == "train" else self.val

    def _data(self, split: str) -> SequenceShards | None:
        data = self._split(split)
        if not self.in_memory or data is None:
            return data
        rank, world_size = _rank_world(self)
        key = (split, rank, world_size)
        if key not in self._loaded:  # this rank's shard, read once
            self._loaded[key] = data.in_memory(data.shard(rank, world_size))
        return self._loaded[key]

    def shard_batches(self, split: str = "train", rank: int | None = None, world_size: int | None = None):
        """This rank's batches as index arrays into the split's sequences, as many on every
        rank (see ``uneven``)."""
        data = self._split(split)
        if rank is None or world_size is None:
            rank, world_size = _rank_world(self)
        if data is None:
            return []
        own = data.shard(rank, world_size)
        bs = self.batch_size
        batches = [own[s : s + bs] for s in range(0, len(own), bs)]
        n = len(data)
        most = math.ceil(math.ceil(n / world_size) / bs)  # rank 0 holds the largest shard
        fewest = math.ceil((n // world_size) / bs)
        if self.uneven == "drop":
            return batches[:fewest]
        return batches + [own[:0]] * (most - len(batches))

    def iter_batches(self, split: str = "train") -> Iterator[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """This rank's batches ``(x, lengths, labels)``, read one at a time (empty ones skipped)."""
        data = self._data(split)
        for idx in self.shard_batches(split):
            if len(idx):
                yield read_batch(data, idx, self.dtype)

    def _loader(self, split: str):
        data = self._data(split)
        ds = _ShardBatches(data, self.shard_batches(split), self.dtype)
        return DataLoader(ds, batch_size=None, shuffle=False, num_workers=self.num_workers)

    def train_dataloader(self):
        return self._loader("train")

    def val_dataloader(self):
        return [] if self.val is None else self._loader("val")

    def class_data(self, c: int, split: str = "train") -> tuple[torch.Tensor, torch.Tensor]:
        """Every sequence of class ``c`` (all ranks' shards) read into one padded batch."""
        data = self._data(split)
        if data is None:
            return torch.zeros(0, 1, self.dim), torch.zeros(0, dtype=torch.long)
        x, ln, _ = read_batch(data, np.flatnonzero(data.labels == c), self.dtype)
        return x, ln
