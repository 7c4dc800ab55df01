"""The recognition job's place-model EM reads its segments batch by batch: views of the runs'
features (nothing copied), padded per batch, each rank its own shard. Oracle: the earlier path,
which padded every label's segments into one float64 tensor (``fit_em`` on them): the same
parameters, fit results and validation curves to float round-off, with the pipeline's features
or the job's, the floors and initialisation from summed shard statistics or (mixtures, missing
readings marginalised) from each label read whole; and two gloo processes with unequal shards
equal one process (1e-10), each rank reading only segments of its own disjoint shard, as many
batches on each.

Run as a script (``python tests/test_recognize_segment_data.py OUT --devices N``), this file is
the worker the two-process test starts."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from lightning.pytorch.loggers.logger import Logger

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

LEVELS = {"a": 0.0, "b": 3.0, "c": -2.5}


def _corpus(n_runs: int = 6, seed: int = 0, nan_fraction: float = 0.0):
    """Runs of places a / b / c (means 0, 3, -2.5 on two sensors), segments 4-16 frames long
    (some below the job's minimum length); splits train (4 runs), validation, test."""
    from hmm2torch.corpora import Corpus, Run, Segment, SensorSpec

    rng = np.random.default_rng(seed)
    sensors = [SensorSpec("s0", "m"), SensorSpec("s1", "m")]
    runs = []
    for i in range(n_runs):
        segs, t = [], 0
        while t < 90:
            n = int(rng.integers(4, 17))
            segs.append(Segment(t, min(90, t + n), str(rng.choice(list(LEVELS)))))
            t += n
        level = np.concatenate([np.full(s.length, LEVELS[s.label]) for s in segs])
        x = level[:, None] + rng.normal(scale=0.5, size=(90, 2))
        if nan_fraction:
            x[rng.random(x.shape) < nan_fraction] = np.nan
        runs.append(Run(f"r{i}", x, np.arange(90) * 0.1, sensors, tracks={"place": segs}))
    ids = [r.run_id for r in runs]
    splits = {"train": ids[:4], "validation": ids[4:5], "test": ids[5:]}
    return Corpus("segments", sensors, {"place": list(LEVELS)}, runs, splits=splits)


def _pipeline(corpus):
    from hmm2torch.features import Derivative, FeaturePipeline, Normalize, SelectSensors

    pipe = FeaturePipeline([SelectSensors(["s0", "s1"]), Derivative(window=2, keep=True), Normalize()])
    return pipe.fit(corpus.split_runs("train"))


def _configs(missing: str = "error"):
    from hmm2torch.experiments.config import HMMConfig, PlaceEMConfig

    return HMMConfig(n_states=2), PlaceEMConfig(n_iter=3, tol=0.0, embedded_iter=0, missing=missing)


def _padded_path(corpus, track, pipeline, hmm, em, min_length, val_split, logger):
    """The oracle: the earlier data path, one padded float64 tensor per label."""
    from hmm2torch.corpora import SegmentDataset, pad_collate
    from hmm2torch.experiments.recognize.train import place_emission
    from hmm2torch.training.build import build_model
    from hmm2torch.training.lightning import fit_em

    labels = [lab for lab in corpus.label_sets[track]]
    xs, lens, models, val = [], [], [], []
    for i, lab in enumerate(labels):
        ds = SegmentDataset(corpus, lab, track, "train", pipeline, min_length=min_length)
        batch = pad_collate([ds[k] for k in range(len(ds))])
        xs.append(batch.x.double())
        lens.append(batch.lengths)
        vs = SegmentDataset(corpus, lab, track, val_split, pipeline, min_length=min_length)
        vb = pad_collate([vs[k] for k in range(len(vs))]) if len(vs) else None
        val.append((vb.x.double(), vb.lengths) if vb is not None else None)
        emission = place_emission(hmm, batch.x.shape[-1], seed=i)
        models.append(build_model(emission, hmm.n_states, topology=hmm.topology, skip=hmm.skip, end="exit"))
    _, res = fit_em(
        models,
        xs,
        lens,
        names=labels,
        max_epochs=em.n_iter,
        em=em.options(),
        val=val,
        scope=track,
        logger=logger,
        progress_bar=False,
    )
    return dict(zip(labels, models)), dict(zip(labels, res))


class _Metrics(Logger):
    """A Lightning logger that keeps what it is given (step -> metrics)."""

    def __init__(self):
        super().__init__()
        self.logged: dict[int, dict[str, float]] = {}

    name = property(lambda self: "keep")
    version = property(lambda self: 0)

    def log_hyperparams(self, params, *args, **kwargs):
        pass

    def log_metrics(self, metrics, step=None):
        self.logged.setdefault(int(step), {}).update(metrics)


def _assert_models_close(a: dict, b: dict, tol: float) -> None:
    assert list(a) == list(b)
    for label in a:
        sa, sb = a[label].state_dict(), b[label].state_dict()
        for k in sa:
            if sa[k].is_floating_point():
                torch.testing.assert_close(sb[k], sa[k], rtol=tol, atol=tol, msg=f"{label}: {k}")


@pytest.mark.parametrize(
    "case, from_shards",
    [("pipeline", True), ("job_features", True), ("two_components", False), ("marginalise", False)],
)
def test_segment_batches_equal_the_padded_path(case, from_shards, monkeypatch):
    """Floors and initialisation from the summed shard statistics (one diagonal Gaussian per
    state, complete readings) or from each label read whole (mixtures, missing readings)."""
    import dataclasses

    from hmm2torch.experiments.recognize.data import TrackFeatures
    from hmm2torch.experiments.recognize.train import job_run_features, train_track_models
    from hmm2torch.training.lightning import modules

    missing = "marginalise" if case == "marginalise" else "error"
    corpus = _corpus(nan_fraction=0.05 if case == "marginalise" else 0.0)
    pipe = None if case == "marginalise" else _pipeline(corpus)
    hmm, em = _configs(missing)
    if case == "two_components":
        hmm = dataclasses.replace(hmm, n_components=2)
    calls = []
    real = modules.initialise_from_shards
    monkeypatch.setattr(modules, "initialise_from_shards", lambda *a, **k: calls.append(1) or real(*a, **k))
    features = None
    if case == "job_features":  # the job's float64 copy of every run's features, as prepare_data holds it
        frames, prepared = {}, {}
        for r in corpus.runs:
            x, prepared[r.run_id] = pipe.transform_run(r)
            frames[r.run_id] = x.to(torch.float64)
        features = job_run_features(TrackFeatures(pipe, frames, prepared, {}))
    old_log, new_log = _Metrics(), _Metrics()
    torch.manual_seed(0)
    old, old_res = _padded_path(corpus, "place", pipe, hmm, em, 5, "validation", old_log)
    torch.manual_seed(0)
    new, new_res = train_track_models(
        corpus,
        "place",
        pipe,
        hmm,
        em,
        labels=list(LEVELS),
        min_length=5,
        val_split="validation",
        logger=new_log,
        progress_bar=False,
        run_features=features,
        batch_size=3,  # several batches per label, some holding two labels
    )
    assert bool(calls) == from_shards
    _assert_models_close(old, new, 1e-10)
    for label in old_res:
        o, n = old_res[label], new_res[label]
        assert (n.n_frames, n.n_sequences, n.n_sequences_used, n.n_iter) == (
            o.n_frames,
            o.n_sequences,
            o.n_sequences_used,
            o.n_iter,
        )
        assert n.log_likelihoods == pytest.approx(o.log_likelihoods, rel=1e-10)
    assert old_log.logged.keys() == new_log.logged.keys() and {1, 2, 3} <= old_log.logged.keys()
    for step, metrics in old_log.logged.items():
        assert any(k.startswith("val/loglik_per_frame/place/") for k in metrics)
        assert new_log.logged[step].keys() == metrics.keys()
        for k, v in metrics.items():
            assert new_log.logged[step][k] == pytest.approx(v, rel=1e-10, abs=1e-10), (step, k)


def test_segments_are_views_of_the_run_features_class_by_class():
    from hmm2torch.corpora import SegmentDataset
    from hmm2torch.corpora.datasets import segment_shards

    corpus = _corpus()
    pipe = _pipeline(corpus)
    features = {r.run_id: pipe.transform_run(r) for r in corpus.runs}
    data = segment_shards(corpus, "place", ["c", "a"], "train", pipe, min_length=5, features=features)
    assert data.dtype == np.float32 and data.dim == 4
    k = 0
    for c, lab in enumerate(["c", "a"]):
        ds = SegmentDataset(corpus, lab, "place", "train", pipe, min_length=5)
        assert len(ds) > 0
        for i in range(len(ds)):
            assert int(data.labels[k]) == c
            np.testing.assert_array_equal(data.read(k), ds[i]["x"].numpy())
            run = ds[i]["id"].split(":")[0]
            assert np.shares_memory(data.sources[k], features[run][0].numpy())  # a view, not a copy
            k += 1
    assert k == len(data)  # b is not asked for
    corpus_nan = _corpus(nan_fraction=0.05)
    strict = segment_shards(corpus_nan, "place", ["a"], "train")
    with pytest.raises(ValueError, match="segments \\(train\\): sequence .*not a finite number"):
        for i in range(len(strict)):
            strict.read(i)
    marg = segment_shards(corpus_nan, "place", ["a"], "train", allow_nan=True)
    assert any(np.isnan(marg.read(i)).any() for i in range(len(marg)))


def run_worker(out: str, devices: int) -> None:
    """Train the place models of :func:`_corpus` on ``devices`` processes; every rank records
    its training batches and every segment it reads (``out.rank<r>.json``), rank 0 saves the
    parameters."""
    from hmm2torch.corpora.sharded import SequenceShards
    from hmm2torch.experiments.recognize.train import train_track_models
    from hmm2torch.training.lightning import ShardedSequenceDataModule, trainer_defaults

    record: dict = {"batches": None, "reads": []}
    make, read = ShardedSequenceDataModule.train_dataloader, SequenceShards.read

    def recording_loader(self):
        record["batches"] = [[int(i) for i in b] for b in self.shard_batches("train")]
        record["n_segments"] = len(self.train)
        record["reduced_setup"] = self.reduced_setup
        return make(self)

    def recording_read(self, i):
        record["reads"].append([self.origin, int(i)])
        return read(self, i)

    ShardedSequenceDataModule.train_dataloader = recording_loader
    SequenceShards.read = recording_read
    corpus = _corpus(seed=3)
    hmm, em = _configs()
    placement = {"strategy": "ddp", "devices": devices} if devices > 1 else {}
    with trainer_defaults(**placement):
        models, res = train_track_models(
            corpus,
            "place",
            _pipeline(corpus),
            hmm,
            em,
            min_length=5,
            val_split="validation",
            progress_bar=False,
            batch_size=1,  # unequal shards: the shorter one ends with an empty batch
        )
    rank = int(os.environ.get("LOCAL_RANK", "0"))
    with open(f"{out}.rank{rank}.json", "w") as fh:
        json.dump(record, fh)
    if rank == 0:
        torch.save(
            {
                "params": {k: {n: v.detach().clone() for n, v in m.state_dict().items()} for k, m in models.items()},
                "log_likelihoods": {k: r.log_likelihoods for k, r in res.items()},
                "n_frames": {k: r.n_frames for k, r in res.items()},
            },
            out,
        )


@pytest.mark.slow
def test_two_gloo_processes_with_unequal_shards_equal_one(tmp_path):
    """Slow: the default suite keeps DDP exactness in
    ``test_ddp_training.py::test_every_module_under_ddp_equals_one_process`` and the segment
    batches read from shard statistics in ``test_segment_batches_equal_the_padded_path``."""
    sys.path.insert(0, os.path.join(ROOT, "tests"))
    from ddp_launch import worker_env

    outs = {}
    for name, devices in (("one", 1), ("two", 2)):
        out = tmp_path / f"{name}.pt"
        r = subprocess.run(
            [sys.executable, __file__, str(out), "--devices", str(devices)],
            env=worker_env(),
            capture_output=True,
            text=True,
            timeout=300,  # a hang fails the test instead of waiting
        )
        assert r.returncode == 0, r.stderr[-4000:]
        outs[name] = torch.load(out, weights_only=False)
    for label, sd in outs["one"]["params"].items():
        for k, a in sd.items():
            if a.is_floating_point():
                torch.testing.assert_close(outs["two"]["params"][label][k], a, rtol=1e-10, atol=1e-10, msg=k)
        assert outs["two"]["log_likelihoods"][label] == pytest.approx(outs["one"]["log_likelihoods"][label], rel=1e-10)
        assert outs["two"]["n_frames"][label] == outs["one"]["n_frames"][label]
    ranks = [json.loads((tmp_path / f"two.pt.rank{r}.json").read_text()) for r in range(2)]
    one = json.loads((tmp_path / "one.pt.rank0.json").read_text())
    shards = [[i for b in rk["batches"] for i in b] for rk in ranks]
    n = one["n_segments"]
    assert n % 2 == 1 and sorted(len(s) for s in shards) == [n // 2, n // 2 + 1]  # unequal shards
    assert not set(shards[0]) & set(shards[1]) and sorted(shards[0] + shards[1]) == list(range(n))
    assert len(ranks[0]["batches"]) == len(ranks[1]["batches"])  # as many batches on each rank
    assert ranks[1]["batches"][-1] == [] and [] not in ranks[0]["batches"]  # an empty one evens them out
    # floors, initialisation, EM, validation and the final log-likelihoods: every segment a
    # rank reads (training and validation) is one of its own shard
    assert one["reduced_setup"] and all(rk["reduced_setup"] for rk in ranks)
    for rank, rk in enumerate(ranks):
        read = {(origin, i) for origin, i in rk["reads"]}
        assert {i for origin, i in read if origin.endswith("(train)")} == set(shards[rank])
        assert any(origin.endswith("(validation)") for origin, _ in read)
        assert all(i % 2 == rank for _, i in read)


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--devices", type=int, default=1)
    a = ap.parse_args()
    run_worker(a.out, a.devices)
