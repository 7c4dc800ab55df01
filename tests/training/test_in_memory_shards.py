"""Shards held in memory: each rank reads its own shard once into one array and serves the same
batches as the lazy reader; nothing outside its shard is read into memory."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from hmm2torch.corpora.sharded import SequenceShards, write_sequences
from hmm2torch.training.data import known_hmm2
from hmm2torch.training.lightning import EMModule, ShardedSequenceDataModule, build_trainer


def _corpus(path: Path, n: int = 11, D: int = 3, seed: int = 0, dtype=np.float32) -> SequenceShards:
    rng = np.random.default_rng(seed)
    seqs = [(rng.standard_normal((int(rng.integers(3, 15)), D)).astype(dtype), i % 2) for i in range(n)]
    return SequenceShards.open(write_sequences(path, iter(seqs), dtype=dtype))


def _on_rank(dm: ShardedSequenceDataModule, rank: int, world: int) -> ShardedSequenceDataModule:
    dm.trainer = SimpleNamespace(global_rank=rank, world_size=world)  # what a Trainer tells it
    return dm


@pytest.mark.parametrize("world", [1, 2, 3])
def test_in_memory_shards_serve_the_lazy_batches_and_hold_only_their_shard(tmp_path, world):
    data = _corpus(tmp_path / "seq")
    for rank in range(world):
        lazy = _on_rank(ShardedSequenceDataModule(data, batch_size=2), rank, world)
        held = _on_rank(ShardedSequenceDataModule(data, batch_size=2, in_memory=True), rank, world)
        pairs = list(zip(lazy.iter_batches(), held.iter_batches(), strict=True))
        assert pairs
        for (lx, ll, ly), (hx, hl, hy) in pairs:
            assert hx.dtype == torch.float32 and torch.equal(lx, hx)
            assert torch.equal(ll, hl) and torch.equal(ly, hy)
        loaded = held._data("train")
        own = set(data.shard(rank, world).tolist())
        in_memory = {i for i, s in enumerate(loaded.sources) if isinstance(s, np.ndarray)}
        assert in_memory == own  # the rank's shard, nothing else
        base = {s.base.__array_interface__["data"][0] for i, s in enumerate(loaded.sources) if i in own}
        assert len(base) == 1  # one contiguous array for the shard
        assert sum(loaded.sources[i].nbytes for i in own) == int(data.lengths[sorted(own)].sum()) * data.dim * 4
        assert held._data("train") is loaded  # read once


def test_em_over_in_memory_shards_equals_the_lazy_reader(tmp_path):
    data = _corpus(tmp_path / "seq", n=9, dtype=np.float64)
    fitted = []
    for in_memory in (False, True):
        dm = ShardedSequenceDataModule(data, batch_size=4, in_memory=in_memory)
        module = EMModule([known_hmm2(2, data.dim, seed=0)], init="left_right", init_iter=0, tol=0.0)
        trainer = build_trainer(max_epochs=2, enable_checkpointing=False, enable_progress_bar=False, logger=False)
        trainer.fit(module, datamodule=dm)
        assert bool(dm._loaded) == in_memory  # the shard was read into memory, or never
        fitted.append(module.models[0].state_dict())
    for k, v in fitted[0].items():
        if torch.is_floating_point(v):
            assert torch.equal(v, fitted[1][k]), k


def test_in_memory_takes_only_a_boolean(tmp_path):
    data = _corpus(tmp_path / "seq", n=3)
    with pytest.raises(ValueError, match="in_memory"):
        ShardedSequenceDataModule(data, in_memory="yes")


def test_in_memory_refuses_an_index_outside_the_sequences(tmp_path):
    data = _corpus(tmp_path / "seq", n=3)
    with pytest.raises(ValueError, match="indices"):
        data.in_memory([0, 3])
