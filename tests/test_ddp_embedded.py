"""The recognition training stages on several processes (2 CPU processes, gloo) equal one process,
with unequal shards: the embedded passes (:class:`EmbeddedModule` under DDP, and ``embedded_fit``
with ``share=distributed_share()``: each process accumulates its runs, the statistics summed
before the M-step, the variance floor from reduced frame sums) to 1e-10, and the discriminative
fine-tuning (MMI / bMMI under DDP: each process its share of every mini-batch, the objective
normalised over the mini-batch's frames, gradients averaged by DDP) after full-batch and
mini-batch steps to 1e-6, with its logged terms, validation objectives and chosen epoch. Each
process is checked to have computed only its own runs.

Run as a script (``python tests/test_ddp_embedded.py OUT --devices N``), this file is the worker
the test starts: every process saves what it computed to ``OUT`` (rank 0) or ``OUT.rank<k>``."""

from __future__ import annotations

import argparse
import copy
import os
import subprocess
import sys
import time

import pytest
import torch
from ddp_launch import ROOT, worker_env

if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

GRAMMAR = "a (b a)* b?"
N_TRAIN, N_VAL = 5, 3  # two processes: training shards of 3 and 2 runs, validation of 2 and 1
# name: discriminative options (every run: bMMI with an ML term, a binding variance floor)
DISCRIMINATIVE = {
    "full_batch_sgd": {"optimizer": "sgd", "lr": 0.3, "batch_runs": 8, "epochs": 3, "patience": 1},
    # a large step: the validation objective falls at epoch 3 and early stopping ends the fit there
    "full_batch_adam": {"optimizer": "adam", "lr": 1.0, "batch_runs": 8, "epochs": 5, "patience": 1},
    # batches of 2, 2 and 1 runs: the second process's share of the last one is empty
    "minibatch_sgd": {"optimizer": "sgd", "lr": 0.3, "batch_runs": 2, "epochs": 2, "patience": 0},
}


def _members() -> dict:
    from hmm2torch.training.build import build_emission, build_model

    out = {}
    for name, n, mean, seed in (("a", 2, 0.0, 1), ("b", 2, 2.0, 2)):
        em = build_emission(n, 2, seed=seed)
        m = build_model(em, n, end="exit")
        g = torch.Generator().manual_seed(seed)
        with torch.no_grad():
            em.means.copy_(mean + 0.5 * torch.randn(em.means.shape, generator=g, dtype=torch.float64))
            for p in (m.trans1_logits, m.trans2_logits, m.exit1_logits, m.exit2_logits):
                p.add_(0.5 * torch.randn(p.shape, generator=g, dtype=torch.float64))
        out[name] = m
    return out


def _items(members: dict, n_runs: int, seed: int) -> list:
    """Runs (frames (T, 2), label sequence a b a [b], reference segments) of 12-20 frames around
    the members' means, the second feature on a smaller scale (so the floor binds there)."""
    from hmm2torch.corpora.core import Segment

    g = torch.Generator().manual_seed(seed)
    out = []
    for k in range(n_runs):
        labels = ["a", "b", "a"] if k % 2 else ["a", "b", "a", "b"]
        xs, segs, t = [], [], 0
        for j, lab in enumerate(labels):
            length = 3 + (k + j) % 3
            mu = members[lab].emission.means.detach()[:, 0, :]
            st = torch.linspace(0, mu.shape[0] - 1e-6, length).long()
            noise = torch.randn(length, 2, generator=g, dtype=torch.float64) * torch.tensor([0.6, 0.05])
            xs.append(mu[st] + noise)
            segs.append(Segment(t, t + length, lab))
            t += length
        out.append((torch.cat(xs), labels, segs))
    return out


def _state(models: dict) -> dict:
    return {n: {k: v.detach().clone() for k, v in m.state_dict().items()} for n, m in models.items()}


def _counting(calls: dict):
    """Wrap the per-run computations to count the runs this process computes."""
    from hmm2torch.recognition import discriminative, embedded

    stats = embedded.embedded_statistics
    terms = discriminative.NetworkObjective.terms

    def counted_stats(*args, **kw):
        calls["embedded_runs"] += 1
        return stats(*args, **kw)

    def counted_terms(self, models, runs, *args, **kw):
        calls["discriminative_runs"] += len(runs)
        return terms(self, models, runs, *args, **kw)

    embedded.embedded_statistics = counted_stats
    discriminative.NetworkObjective.terms = counted_terms


def run_all(out: str, devices: int) -> None:
    """Every stage on ``devices`` processes (each stage's Trainer placed by ``trainer_defaults``);
    each process saves its results."""
    from hmm2torch.recognition import parse_grammar
    from hmm2torch.recognition.discriminative_lightning import DiscriminativeConfig, discriminative_fit, make_runs
    from hmm2torch.recognition.embedded import embedded_fit, embedded_fit_lightning
    from hmm2torch.training.lightning import quiet_lightning, trainer_defaults
    from hmm2torch.training.reduced import distributed_share

    calls = {"embedded_runs": 0, "discriminative_runs": 0}
    _counting(calls)
    start = _members()
    train, val = _items(start, N_TRAIN, 7), _items(start, N_VAL, 8)
    runs_xy = [(x, labels) for x, labels, _ in train]
    placement = {"devices": devices, "strategy": "ddp" if devices > 1 else "auto"}
    results: dict = {}
    t0 = time.perf_counter()

    def stage(name: str) -> None:  # progress on stderr, shown when the test fails
        print(f"{name}: start at {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)

    with trainer_defaults(**placement), quiet_lightning():
        stage("embedded_lightning")
        models = copy.deepcopy(start)
        res = embedded_fit_lightning(models, runs_xy, 3, variance_floor=0.2, progress_bar=False)
        results["embedded_lightning"] = {"params": _state(models), "ll": res.log_likelihoods, "runs": res.n_runs}
        results["embedded_lightning_calls"] = calls["embedded_runs"]
        stage("embedded_plain")
        models = copy.deepcopy(start)
        res = embedded_fit(models, runs_xy, n_iter=2, variance_floor=0.2, share=distributed_share())
        results["embedded_plain"] = {"params": _state(models), "ll": res.log_likelihoods, "runs": res.n_runs}
        names = list(start)
        train_runs, val_runs = make_runs(train, names), make_runs(val, names)
        for name, options in DISCRIMINATIVE.items():
            stage(name)
            calls["discriminative_runs"] = 0
            models = copy.deepcopy(start)
            cfg = DiscriminativeConfig(
                enabled=True, objective="bmmi", boost=0.5, ml_weight=0.1, variance_floor=0.5, **options
            )
            ck = os.path.join(os.path.dirname(out), f"ck_{name}") if name == "full_batch_sgd" else None
            res = discriminative_fit(models, parse_grammar(GRAMMAR), train_runs, val_runs, cfg, checkpoint_dir=ck)
            results[name] = {"params": _state(models), "result": res._asdict(), "runs": calls["discriminative_runs"]}
    stage("done")
    dist = torch.distributed
    rank = dist.get_rank() if dist.is_initialized() else 0
    results["world_size"] = dist.get_world_size() if dist.is_initialized() else 1
    torch.save(results, out if rank == 0 else f"{out}.rank{rank}")


def _close(a: dict, b: dict, tol: float, what: str) -> None:
    for n in a:
        for k in a[n]:
            if a[n][k].is_floating_point():
                torch.testing.assert_close(b[n][k], a[n][k], rtol=tol, atol=tol * 1e-2, msg=f"{what}: {n}.{k}")


@pytest.mark.parametrize("missing", ["error", "marginalise"])
def test_the_reduced_floor_of_blocks_equals_the_floor_of_all_frames(missing):
    """Two-pass sums over blocks of frames (one process's shards, a block empty) give EM's
    floor of the frames in one batch; NaN readings left out under ``marginalise``."""
    from hmm2torch.training.em import EMConfig, compute_floor
    from hmm2torch.training.reduced import ONE_PROCESS, ProcessShare, reduced_floor, reduced_mean_var

    g = torch.Generator().manual_seed(3)
    blocks = [
        torch.randn(n, 3, generator=g, dtype=torch.float64) * torch.tensor([1.0, 1e-3, 5.0]) + 1e3 for n in (7, 0, 4, 9)
    ]
    if missing == "marginalise":
        blocks[0][2, 1] = blocks[3][5, 0] = float("nan")
    cfg = EMConfig(variance_floor=0.3, missing=missing)
    allx = torch.cat(blocks)
    expect = compute_floor(allx[None], torch.tensor([allx.shape[0]]), cfg)
    got = reduced_floor(blocks, 3, cfg, ONE_PROCESS.reduce_sum)
    torch.testing.assert_close(got, expect, rtol=1e-12, atol=0.0)
    with pytest.raises(ValueError, match="no valid frame"):
        reduced_mean_var([], 3)
    items = list(range(7))
    shards = [ProcessShare(r, 3).take(items) for r in range(3)]
    assert sorted(sum(shards, [])) == items and [len(s) for s in shards] == [3, 2, 2]


@pytest.fixture(scope="module")
def one_process(tmp_path_factory):
    out = tmp_path_factory.mktemp("one") / "one.pt"
    run_all(str(out), devices=1)
    return torch.load(out, weights_only=False)


@pytest.mark.slow
def test_embedded_and_discriminative_training_on_two_processes_equal_one(tmp_path, one_process):
    """Slow: the default suite keeps DDP exactness in
    ``test_ddp_training.py::test_every_module_under_ddp_equals_one_process`` and the reduced sums
    of one process in ``test_the_reduced_floor_of_blocks_equals_the_floor_of_all_frames``."""
    out = tmp_path / "ddp.pt"
    env = worker_env()
    r = subprocess.run(
        [sys.executable, __file__, str(out), "--devices", "2"], env=env, capture_output=True, text=True, timeout=600
    )
    assert r.returncode == 0, r.stderr[-4000:]
    ranks = [torch.load(out, weights_only=False), torch.load(f"{out}.rank1", weights_only=False)]
    one = one_process
    assert one["world_size"] == 1 and all(m["world_size"] == 2 for m in ranks)
    # each process computed only its shard: 3 and 2 of the 5 runs in each of the 3 passes
    assert one["embedded_lightning_calls"] == 3 * N_TRAIN
    assert [m["embedded_lightning_calls"] for m in ranks] == [3 * 3, 3 * 2]
    for many in ranks:  # every process ends with the same members
        for name in ("embedded_lightning", "embedded_plain"):
            _close(one[name]["params"], many[name]["params"], 1e-10, name)
            assert many[name]["runs"] == one[name]["runs"] == N_TRAIN
            for a, b in zip(one[name]["ll"], many[name]["ll"], strict=True):
                assert abs(a - b) <= 1e-10 * abs(a), (name, a, b)
        for name in DISCRIMINATIVE:
            _close(one[name]["params"], many[name]["params"], 1e-6, name)
            r1, r2 = one[name]["result"], many[name]["result"]
            assert r2["best_epoch"] == r1["best_epoch"], name
            assert (r1["processes"], r2["processes"]) == (1, 2), name
            for key in ("train_mmi", "train_numerator", "train_denominator", "val_objective"):
                torch.testing.assert_close(
                    torch.tensor(r2[key]), torch.tensor(r1[key]), rtol=1e-6, atol=0.0, equal_nan=True, msg=key
                )
    assert len(one["full_batch_adam"]["result"]["val_objective"]) == 4  # stopped after 3 of 5 epochs
    for name in DISCRIMINATIVE:  # runs seen: training and validation (and epoch 0's)
        epochs = len(one[name]["result"]["val_objective"]) - 1  # early stopping may end the fit sooner
        assert one[name]["runs"] == epochs * N_TRAIN + (epochs + 1) * N_VAL, name
        assert [m[name]["runs"] for m in ranks] == [epochs * 3 + (epochs + 1) * 2, epochs * 2 + (epochs + 1) * 1]
    assert (tmp_path / "ck_full_batch_sgd" / "last.ckpt").is_file()


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("out")
    parser.add_argument("--devices", type=int, default=1)
    args = parser.parse_args()
    run_all(args.out, args.devices)
