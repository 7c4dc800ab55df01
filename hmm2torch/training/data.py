"""Data for training: padded batches of sequences with class labels.

``SimulatedDataModule`` samples every class from a known HMM2 (the default data until the corpora
land); ``NpzDataModule`` reads ``x (B, T, D)``, ``lengths (B,)``, ``labels (B,)`` from a file
(memory-mapped). Data larger than memory: :class:`~hmm2torch.training.lightning.ShardedSequenceDataModule`.

Under DDP every rank reads its own shard; ``trainer.equal_batches`` (set by ``trainer=ddp`` and
``trainer=slurm``) ends the shorter shards with empty batches. ``pad_shards`` (both), which
repeated sequences instead, is refused when set.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
import torch

from ..model import HMM2
from .lightning import PaddedSequenceDataModule


def known_hmm2(
    n_states: int = 3,
    dim: int = 2,
    n_components: int = 1,
    topology: str = "left_right",
    separation: float = 3.0,
    seed: int = 0,
    covariance_type: str = "diag",
    dtype: torch.dtype = torch.float64,
    stay_enter: float = 0.7,
    stay: float = 0.9,
):
    """A reproducible HMM2 with genuinely second-order durations: after entering a state the
    chain stays with probability ``stay_enter``, after staying with probability ``stay``
    (so a state lasts 1 + stay_enter / (1 - stay) frames on average)."""
    from ..emissions import GaussianMixture
    from ..topology import Topology

    g = torch.Generator().manual_seed(seed)
    topo = Topology.resolve(topology, n_states)
    N, D, M = n_states, dim, n_components
    t2 = topo.trans2_mask.double().clone()
    for i in range(N):
        for j in range(N):
            row = topo.trans2_mask[i, j].double()
            if row.sum() == 0:
                continue
            st = stay if i == j else stay_enter
            others = row.clone()
            others[j] = 0
            if others.sum() == 0:
                p = row.clone()
            elif row[j] > 0:
                p = others / others.sum() * (1 - st)
                p[j] = st
            else:
                p = others / others.sum()
            t2[i, j] = p
    t1 = topo.trans1_mask.double() * (1 + torch.rand(N, N, generator=g, dtype=torch.float64))
    for j in range(N):  # the first step behaves like entering a state
        others = t1[j].clone()
        others[j] = 0
        if others.sum() > 0 and topo.trans1_mask[j, j]:
            t1[j] = others / others.sum() * (1 - stay_enter)
            t1[j, j] = stay_enter
    t1 = t1 / t1.sum(-1, keepdim=True).clamp_min(1e-300)
    start = topo.start_mask.double()
    start = start / start.sum()
    dirs = torch.randn(N, D, generator=g, dtype=torch.float64)
    dirs = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    means = separation * dirs[:, None, :] + 0.5 * torch.randn(N, M, D, generator=g, dtype=torch.float64)
    w = torch.full((N, M), 1.0 / M, dtype=torch.float64)
    var = 0.3 + 0.4 * torch.rand(N, M, D, generator=g, dtype=torch.float64)
    cov = {"diag": var, "spherical": var.mean(-1), "full": torch.diag_embed(var)}[covariance_type]
    em = GaussianMixture.from_params(w, means, cov, covariance_type=covariance_type, dtype=dtype)
    return HMM2.from_params(start, t1, t2, em, end="free")


def sample_padded(model, n: int, min_length: int, max_length: int, seed: int = 0):
    """``n`` sequences with lengths uniform in [min_length, max_length] (padded with zeros)."""
    g = torch.Generator().manual_seed(seed)
    x, _ = model.sample(n, max_length, generator=g)
    lengths = torch.randint(min_length, max_length + 1, (n,), generator=g)
    mask = torch.arange(max_length)[None, :] < lengths[:, None]
    x = torch.where(mask[..., None], x, torch.zeros_like(x))
    return x, lengths


class SimulatedDataModule(PaddedSequenceDataModule):
    """Sequences of ``n_classes`` classes, class c sampled from ``known_hmm2(seed=seed + c)``."""

    def __init__(
        self,
        n_classes: int = 2,
        n_states: int = 3,
        dim: int = 2,
        n_components: int = 1,
        topology: str = "left_right",
        n_train: int = 40,
        n_val: int = 10,
        min_length: int = 20,
        max_length: int = 40,
        separation: float = 3.0,
        batch_size: int = 16,
        seed: int = 1234,
        pad_shards: bool = False,
    ):
        for name, v in (
            ("n_classes", n_classes),
            ("n_train", n_train),
            ("min_length", min_length),
            ("batch_size", batch_size),
        ):
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}: expected a positive integer, got {v!r}")
        if max_length < min_length:
            raise ValueError(f"max_length: must be >= min_length ({min_length}), got {max_length}")
        self.truth = [known_hmm2(n_states, dim, n_components, topology, separation, seed + c) for c in range(n_classes)]
        xs, ls, ys, vx, vl, vy = [], [], [], [], [], []
        for c, m in enumerate(self.truth):
            x, ln = sample_padded(m, n_train + n_val, min_length, max_length, seed + 100 + c)
            xs.append(x[:n_train])
            ls.append(ln[:n_train])
            ys.append(torch.full((n_train,), c))
            vx.append(x[n_train:])
            vl.append(ln[n_train:])
            vy.append(torch.full((n_val,), c))
        val = (torch.cat(vx), torch.cat(vl), torch.cat(vy)) if n_val > 0 else None
        super().__init__(
            torch.cat(xs),
            torch.cat(ls),
            torch.cat(ys),
            batch_size=batch_size,
            val=val,
            n_classes=n_classes,
            pad_shards=pad_shards,
        )


class NpzDataModule(PaddedSequenceDataModule):
    """``x (B, T, D)``, ``lengths (B,)`` and optional ``labels (B,)`` of an ``.npz`` file.

    ``x`` stored without compression (``numpy.savez``) is memory-mapped read-only: batches read
    their rows from disk, and only the validation split (``val_fraction`` > 0: both splits) is
    copied into memory. Integer ``x`` is cast to float64 (a copy). EM's floors and
    initialisation still see each class whole; for the statistics summed over ranks and reading
    per shard, see :class:`~hmm2torch.training.lightning.ShardedSequenceDataModule`."""

    def __init__(
        self, path: str, batch_size: int = 32, val_fraction: float = 0.0, seed: int = 0, pad_shards: bool = False
    ):
        from ..corpora.sharded import npz_member

        p = Path(path)
        x_np = npz_member(p, "x")
        lengths = torch.as_tensor(np.array(npz_member(p, "lengths"))).long()
        try:
            labels = torch.as_tensor(np.array(npz_member(p, "labels"))).long()
        except KeyError:
            labels = torch.zeros(len(lengths), dtype=torch.long)
        if x_np.dtype in (np.float32, np.float64):
            with warnings.catch_warnings():  # read-only memory map: the module never writes to x
                warnings.simplefilter("ignore", UserWarning)
                x = torch.as_tensor(x_np)
        else:
            x = torch.as_tensor(np.asarray(x_np, dtype=np.float64))
        val = None
        if val_fraction > 0:
            g = torch.Generator().manual_seed(seed)
            perm = torch.randperm(len(lengths), generator=g)
            nv = int(math.ceil(val_fraction * len(lengths)))
            vi, ti = perm[:nv].sort().values, perm[nv:].sort().values
            val = (x[vi], lengths[vi], labels[vi])
            x, lengths, labels = x[ti], lengths[ti], labels[ti]
        super().__init__(x, lengths, labels, batch_size=batch_size, val=val, pad_shards=pad_shards)
