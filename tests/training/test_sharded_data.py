"""Lazy sharded sequences: the lazy reader equals the eager one shard by shard, the CSV reader's
peak memory stays near the bytes it loads, EM over lazy shards under two gloo processes
(unequal shards) equals one process, within a timeout, and gradient training over lazy shards
equals the in-memory module. Unequal shards are evened out by empty batches only
(``pad_shards`` is refused)."""

from __future__ import annotations

import copy
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader, TensorDataset

from hmm2torch.corpora import io
from hmm2torch.corpora.columnar import read_csv_body
from hmm2torch.corpora.sharded import SequenceShards, npz_member, write_sequences
from hmm2torch.training.data import NpzDataModule, SimulatedDataModule, known_hmm2
from hmm2torch.training.lightning import (
    EMModule,
    GradientModule,
    ShardedSequenceDataModule,
    ShardSampler,
    build_trainer,
)
from hmm2torch.training.lightning.data import collate_padded, read_batch

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))


def _ragged(n=13, D=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    lengths = torch.randint(3, 12, (n,), generator=g)
    x = torch.randn(n, int(lengths.max()), D, generator=g, dtype=torch.float64)
    x = x * (torch.arange(x.shape[1])[None, :, None] < lengths[:, None, None])
    labels = torch.arange(n) % 2
    return x, lengths, labels


def _write_dir(path, x, lengths, labels, dtype=np.float64):
    seqs = ((x[i, : lengths[i]].numpy(), int(labels[i])) for i in range(len(lengths)))
    return write_sequences(path, seqs, dtype=dtype)


@pytest.mark.parametrize("world", [1, 2, 3, 5])
def test_lazy_shards_equal_the_eager_sampler_batch_by_batch(tmp_path, world):
    x, lengths, labels = _ragged()
    data = SequenceShards.open(_write_dir(tmp_path / "seq", x, lengths, labels))
    np.savez(tmp_path / "a.npz", x=x.numpy(), lengths=lengths.numpy(), labels=labels.numpy())
    npz = SequenceShards.open(tmp_path / "a.npz")
    seen = []
    counts = set()
    for source in (data, npz):
        dm = ShardedSequenceDataModule(source, batch_size=2)
        for rank in range(world):
            eager = DataLoader(
                TensorDataset(x, lengths, labels),
                batch_size=2,
                sampler=ShardSampler(len(lengths), rank, world),
                collate_fn=collate_padded,
            )
            lazy = dm.shard_batches("train", rank, world)
            counts.add(len(lazy))
            real = [b for b in lazy if len(b)]
            assert len(real) == len(eager)
            for idx, (ex, el, ey) in zip(real, eager):
                lx, ll, ly = read_batch(source, idx)
                assert torch.equal(ll, el) and torch.equal(ly, ey)
                assert lx.dtype == torch.float64 and torch.equal(lx, ex)
                seen.extend(idx.tolist())
            assert all(len(b) == 0 for b in lazy[len(real) :])  # the padding batches come last
    assert counts == {len(dm.shard_batches("train", 0, world))}  # as many batches on every rank
    assert sorted(seen) == sorted(list(range(len(lengths))) * 2)  # the union over ranks is the corpus, once


def test_uneven_drop_cuts_to_the_shortest_shard(tmp_path):
    x, lengths, labels = _ragged(n=7)
    dm = ShardedSequenceDataModule(
        SequenceShards.open(_write_dir(tmp_path, x, lengths, labels)), batch_size=2, uneven="drop"
    )
    # rank 0 holds 4 sequences (2 batches), rank 1 holds 3 (2 batches), rank 2 of 3 holds 2 (1 batch)
    assert [len(dm.shard_batches("train", r, 2)) for r in range(2)] == [2, 2]
    assert [len(dm.shard_batches("train", r, 3)) for r in range(3)] == [1, 1, 1]
    with pytest.raises(ValueError, match="uneven"):
        ShardedSequenceDataModule(dm.train, uneven="wait")


def test_npz_members_are_memory_mapped_when_stored(tmp_path):
    x, lengths, labels = _ragged()
    np.savez(tmp_path / "a.npz", x=x.numpy(), lengths=lengths.numpy())
    np.savez_compressed(tmp_path / "c.npz", x=x.numpy(), lengths=lengths.numpy())
    mapped = npz_member(tmp_path / "a.npz", "x")
    assert isinstance(mapped, np.memmap) and np.array_equal(mapped, x.numpy())
    assert not isinstance(npz_member(tmp_path / "c.npz", "x"), np.memmap)
    with pytest.raises(ValueError, match="compressed"):
        npz_member(tmp_path / "c.npz", "x", mmap_required=True)
    dm = NpzDataModule(str(tmp_path / "a.npz"), batch_size=4)
    assert torch.equal(dm.x, x)
    assert int(dm.labels.sum()) == 0  # no labels stored: one class


def test_lazy_read_refuses_a_file_that_disagrees_with_its_index(tmp_path):
    x, lengths, labels = _ragged(n=3)
    data = SequenceShards.open(_write_dir(tmp_path, x, lengths, labels))
    np.save(data.sources[1], np.zeros((int(lengths[1]) + 1, 3)))
    with pytest.raises(ValueError, match="0000001.npy: frames of shape"):
        data.read(1)
    bad = np.ones((int(lengths[2]), 3))
    bad[1, 2] = np.inf
    np.save(data.sources[2], bad)
    with pytest.raises(ValueError, match="0000002.npy: frame 1, feature 2"):
        data.read(2)


def test_csv_body_reader_equals_the_exact_values(tmp_path):
    rng = np.random.default_rng(1)
    table = rng.standard_normal((2000, 5)) * 10.0 ** rng.integers(-5, 6, (2000, 5))
    path = tmp_path / "t.csv"
    io.write_csv_table(path, list("abcde"), table)
    header, read = io.read_csv_table(path)
    assert header == list("abcde") and read.dtype == np.float64 and np.array_equal(read, table)
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        pass
    else:
        assert np.array_equal(read_csv_body(path, 5, use_pyarrow=True), table)
    with open(path, "a") as fh:
        fh.write("1,2,nan,4,5\n")
    assert read_csv_body(path, 5) is None
    with pytest.raises(io.CorpusFormatError, match=r"t.csv:2002: column 'c': NaN"):
        io.read_csv_table(path)


def test_csv_reader_peak_memory_is_at_most_1_5x_the_file(tmp_path):
    path = tmp_path / "big.csv"
    rng = np.random.default_rng(0)
    io.write_csv_table(path, ["time"] + [f"s{i}" for i in range(7)], rng.standard_normal((100_000, 8)))
    code = textwrap.dedent(
        f"""
        import gc, json, resource, sys
        from pathlib import Path
        from hmm2torch.corpora import io
        io.write_csv_table(Path({str(tmp_path / "tiny.csv")!r}), ["a"], __import__("numpy").zeros((3, 1)))
        io.read_csv_table(Path({str(tmp_path / "tiny.csv")!r}))
        gc.collect()
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        header, table = io.read_csv_table(Path({str(path)!r}))
        after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        print(json.dumps([(after - before) * 1024, table.nbytes]))
        """
    )
    r = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "PYTHONPATH": ROOT},
    )
    assert r.returncode == 0, r.stderr[-2000:]
    import json

    grown, nbytes = json.loads(r.stdout.strip().splitlines()[-1])
    size = path.stat().st_size
    assert nbytes == 100_000 * 8 * 8
    assert grown <= 1.5 * size, f"peak grew by {grown / 2**20:.1f} MiB reading {size / 2**20:.1f} MiB"


def test_em_over_lazy_shards_equals_em_over_the_eager_module(tmp_path):
    """Floors, segment-means initialisation (with Viterbi passes), EM and validation from summed
    shard statistics equal the eager module's, which sees every sequence at once."""
    sim = SimulatedDataModule(n_classes=2, n_train=7, n_val=3, batch_size=4, min_length=8, max_length=16)
    x, ln, lab = sim.train_tensors()
    vx, vl, vy = sim.val
    dm = ShardedSequenceDataModule(
        str(_write_dir(tmp_path / "tr", x, ln, lab)), str(_write_dir(tmp_path / "va", vx, vl, vy)), batch_size=4
    )
    out = {}
    for name, data in (("eager", sim), ("lazy", dm)):
        module = EMModule([known_hmm2(seed=10 + c) for c in range(2)], init="left_right", init_iter=1, tol=0.0)
        trainer = build_trainer(max_epochs=2, enable_checkpointing=False, enable_progress_bar=False)
        trainer.fit(module, datamodule=data)
        out[name] = [copy.deepcopy(m.state_dict()) for m in module.models], module.last_metrics
    for a, b in zip(out["eager"][0], out["lazy"][0]):
        for k in a:
            torch.testing.assert_close(a[k], b[k], rtol=1e-10, atol=1e-12, msg=k)
    assert "val/loglik_per_frame" in out["lazy"][1]
    for k, v in out["eager"][1].items():
        assert out["lazy"][1][k] == pytest.approx(v, rel=1e-10), k


def test_sharded_init_refuses_what_needs_all_frames(tmp_path):
    x, lengths, labels = _ragged(n=4)
    dm = ShardedSequenceDataModule(SequenceShards.open(_write_dir(tmp_path, x, lengths, labels * 0)), batch_size=2)
    for opts, match in (({"init": "kmeans"}, "k-means"), ({"n_init": 2}, "restarts")):
        module = EMModule([known_hmm2(dim=3)], **opts)
        trainer = build_trainer(max_epochs=1, enable_checkpointing=False, enable_progress_bar=False)
        with pytest.raises(ValueError, match=match):
            trainer.fit(module, datamodule=dm)


def _run_train(args, cwd, timeout=240):
    env = dict(os.environ, HMM2_OUTPUT_ROOT=str(cwd / "outputs"), PYTHONPATH=ROOT)
    return subprocess.run(
        [sys.executable, os.path.join(ROOT, "scripts", "train.py"), *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,  # a hang fails the test instead of waiting
    )


@pytest.mark.slow
def test_two_gloo_processes_over_unequal_lazy_shards_equal_one(tmp_path):
    """Slow: the default suite keeps DDP exactness in
    ``tests/test_ddp_training.py::test_every_module_under_ddp_equals_one_process`` and the lazy
    shards of each rank in ``test_lazy_shards_equal_the_eager_sampler_batch_by_batch``."""
    x, lengths, labels = _ragged(n=13, D=2, seed=3)
    x = x + 3.0 * labels[:, None, None]
    train = _write_dir(tmp_path / "tr", x, lengths, labels, dtype=np.float32)
    vx, vl, vy = _ragged(n=5, D=2, seed=4)
    val = _write_dir(tmp_path / "va", vx, vl, vy)
    # 13 sequences, batches of 2: rank 0 reads 7 (4 batches), rank 1 reads 6 (3 batches + 1 empty)
    common = [
        "data=shards",
        f"data.train={train}",
        f"data.val={val}",
        "data.batch_size=2",
        "model.n_states=2",
        "logger=none",
        "trainer.enable_progress_bar=false",
        "trainer.max_epochs=3",
        "training.tol=0",
        "training.init_iter=1",
    ]
    outs = {}
    for name, extra in (("one", []), ("ddp", ["trainer=ddp"])):
        run_dir = tmp_path / name
        r = _run_train([*common, *extra, f"hydra.run.dir={run_dir}"], tmp_path)
        assert r.returncode == 0, r.stderr[-3000:]
        outs[name] = torch.load(run_dir / "models.pt", weights_only=False)
    for a, b in zip(outs["one"]["state_dicts"], outs["ddp"]["state_dicts"]):
        for k in a:
            torch.testing.assert_close(a[k], b[k], rtol=1e-10, atol=1e-12, msg=k)
    for ha, hb in zip(outs["one"]["history"], outs["ddp"]["history"]):
        assert [h["log_likelihood"] for h in ha] == pytest.approx([h["log_likelihood"] for h in hb], rel=1e-12)


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_corpus_runs_are_read_one_file_per_sequence_of_the_shard(tmp_path, fmt, monkeypatch):
    if fmt == "parquet":
        pytest.importorskip("pyarrow")
    sys.path.insert(0, os.path.join(ROOT, "tests", "corpora"))
    from corpora_helpers import small_corpus

    corpus = small_corpus(n_runs=5)
    corpus.splits["train"] = ["r0", "r1", "r2", "r4"]
    io.write_corpus(corpus, tmp_path / "c", fmt=fmt)
    data = SequenceShards.open(tmp_path / "c", split="train")
    assert list(data.lengths) == [corpus.runs[i].n_frames for i in (0, 1, 2, 4)] and data.dim == 2
    opened = []
    real_read_table = io.read_table
    monkeypatch.setattr(io, "read_table", lambda p, req=None: opened.append(p.name) or real_read_table(p, req))
    dm = ShardedSequenceDataModule(data, batch_size=1)
    for rank, names in ((0, ["r0.", "r2."]), (1, ["r1.", "r4."])):
        opened.clear()
        for idx in dm.shard_batches("train", rank, 2):
            x, ln, _ = read_batch(data, idx)
            run = corpus.runs[int(data.sources[int(idx[0])][0].stem[1:])]
            assert np.array_equal(x[0, : ln[0]].numpy(), run.frames)
        assert [n.split(".")[0] + "." for n in opened] == names


def test_pad_shards_is_refused_naming_equal_batches_and_the_shards_module_is_reachable(tmp_path):
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate

    from hmm2torch.experiments.train import register_configs

    register_configs()
    x, lengths, labels = _ragged(n=5)
    train = _write_dir(tmp_path / "tr", x, lengths, labels)
    np.savez(tmp_path / "a.npz", x=x.numpy(), lengths=lengths.numpy())
    with initialize_config_dir(config_dir=os.path.join(ROOT, "conf"), version_base="1.3"):
        on = compose("train", overrides=["data.pad_shards=true", "data.n_train=3"])
        off = compose("train", overrides=["data.pad_shards=false", "data.n_train=3"])
        shards = compose("train", overrides=["data=shards", f"data.train={train}", "data.uneven=drop"])
    with pytest.raises(Exception, match="pad_shards: .* trainer.equal_batches=true"):
        instantiate(on.data)
    dm = instantiate(off.data)  # false is accepted: every sequence once
    assert sorted(dm.train_dataloader().sampler) == list(range(len(dm.lengths)))
    with pytest.raises(ValueError, match="^pad_shards: .*empty batches"):
        SimulatedDataModule(n_train=3, pad_shards=True)
    with pytest.raises(ValueError, match="^pad_shards: .*empty batches"):
        NpzDataModule(str(tmp_path / "a.npz"), pad_shards=True)
    dm = instantiate(shards.data)
    assert isinstance(dm, ShardedSequenceDataModule) and dm.uneven == "drop" and len(dm.train) == 5


def test_unequal_shards_are_evened_out_by_empty_batches_never_by_repeats():
    """The one mechanism: disjoint shards (each sequence once) and, for equal batch counts,
    empty batches after the real ones."""
    from hmm2torch.training.lightning import EqualBatchCounts

    x, lengths, labels = _ragged(n=7)
    shards = [list(ShardSampler(7, r, 2)) for r in range(2)]
    assert shards == [[0, 2, 4, 6], [1, 3, 5]]
    loader = DataLoader(
        TensorDataset(x, lengths, labels), batch_size=2, sampler=ShardSampler(7, 1, 2), collate_fn=collate_padded
    )
    batches = list(EqualBatchCounts(loader, 3))
    assert [b[1].tolist() for b in batches] == [lengths[[1, 3]].tolist(), lengths[[5]].tolist(), []]
    assert batches[-1][0].shape[0] == 0 and batches[-1][2].shape == (0,)


@pytest.mark.parametrize("objective", ["ml", "mmi"])
def test_gradient_training_over_lazy_shards_equals_the_eager_module(tmp_path, objective):
    """GradientModule over the lazy data module (batches read from disk) takes the steps it
    takes over the in-memory module with the same batches: initialisation from class_data,
    then the same losses and parameters."""
    sim = SimulatedDataModule(n_classes=2, n_train=7, n_val=0, batch_size=4, min_length=8, max_length=16)
    x, ln, lab = sim.train_tensors()
    lazy = ShardedSequenceDataModule(str(_write_dir(tmp_path / "tr", x, ln, lab)), batch_size=4)
    out = {}
    for name, data in (("eager", sim), ("lazy", lazy)):
        torch.manual_seed(0)
        module = GradientModule([known_hmm2(seed=10 + c) for c in range(2)], objective=objective, lr=0.05)
        trainer = build_trainer(max_epochs=2, enable_checkpointing=False, enable_progress_bar=False)
        trainer.fit(module, datamodule=data)
        out[name] = [copy.deepcopy(m.state_dict()) for m in module.models], module.history
    assert int(trainer.global_step) == 2 * 4  # 14 sequences, batches of 4: 4 steps an epoch
    for a, b in zip(out["eager"][0], out["lazy"][0]):
        for k in a:
            torch.testing.assert_close(b[k], a[k], rtol=1e-12, atol=1e-12, msg=k)
    for ha, hb in zip(out["eager"][1], out["lazy"][1]):
        assert hb["train/loss"] == pytest.approx(ha["train/loss"], rel=1e-12)
