"""Every training module under Lightning DDP (2 CPU processes, gloo) equals one process: EM and
Viterbi (statistics all-reduced), gradient ML
(full batch) and MMI (minibatches: a global batch of the two processes' batches equals one
process's batch of twice the size), with unequal shards (5 and 4 sequences) padded by a zero-length sequence
to equal batch counts (Lightning broadcasts once per batch, so unequal counts would hang) and a
rank whose batch holds one class or none. Also launched as srun would (SLURM_* variables, two
processes started by hand): the same parameters.

Run as a script (``python tests/test_ddp_training.py OUT --devices N [--hybrid OUT_HYBRID]``),
this file is the worker the tests start: it trains every module and saves their parameters from
rank 0, then with ``--hybrid`` the hybrid trainings of ``test_ddp_hybrid.py`` (one launch for
both default DDP tests: the ``ddp_worker_run`` fixture of conftest.py)."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys

import pytest
import torch
from ddp_launch import ROOT, worker_env

if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

N_SEQS = 9  # two processes: shards of 5 and 4 sequences
RUNS = {  # name: (module options, batch size per process, epochs, pad shards)
    "em": ({"kind": "em", "algorithm": "baum_welch"}, 2, 3, True),
    "viterbi": ({"kind": "em", "algorithm": "viterbi"}, 2, 3, True),
    "ml_full_batch": ({"kind": "gradient", "objective": "ml"}, 8, 4, True),
    "ml_minibatch": ({"kind": "gradient", "objective": "ml"}, 2, 2, True),
    "mmi_minibatch": ({"kind": "gradient", "objective": "mmi"}, 2, 2, True),
}


def _data():
    """Two classes, lengths 6..14, the classes interleaved unevenly (class 1 at 1, 4, 7)."""
    from hmm2torch.training.data import known_hmm2, sample_padded

    truth = [known_hmm2(3, 2, 1, "left_right", 2.5, seed=11 + c) for c in range(2)]
    labels = torch.tensor([0, 1, 0, 0, 1, 0, 0, 1, 0])
    xs, ls = zip(*[sample_padded(truth[c], N_SEQS, 6, 14, seed=40 + c) for c in range(2)])
    x = torch.stack([xs[int(c)][k] for k, c in enumerate(labels)])
    lengths = torch.stack([ls[int(c)][k] for k, c in enumerate(labels)])
    return x, lengths, labels


class _ZeroPadSampler(torch.utils.data.Sampler):
    """``rank::world`` of ``range(n)``, every shard padded to ``ceil(n / world)`` with index
    ``n`` (the data module's zero-length sequence)."""

    def __init__(self, n: int, rank: int, world: int):
        size = -(-n // world)
        idx = list(range(n)) + [n] * (size * world - n)
        self.idx = idx[rank::world]

    def __iter__(self):
        return iter(self.idx)

    def __len__(self):
        return len(self.idx)


def _data_module(batch_size: int, pad: bool):
    from torch.utils.data import DataLoader, TensorDataset

    from hmm2torch.training.lightning import PaddedSequenceDataModule, collate_padded

    class ZeroPadded(PaddedSequenceDataModule):
        """Shards padded with a sequence of length 0 (weight 0), as the DDP data modules pad."""

        def train_dataloader(self):
            if not pad:
                return super().train_dataloader()
            x = torch.cat([self.x, torch.zeros_like(self.x[:1])])
            lengths = torch.cat([self.lengths, torch.zeros(1, dtype=torch.long)])
            labels = torch.cat([self.labels, torch.zeros(1, dtype=torch.long)])
            sampler = _ZeroPadSampler(len(self.lengths), self.trainer.global_rank, self.trainer.world_size)
            return DataLoader(
                TensorDataset(x, lengths, labels),
                batch_size=self.batch_size,
                sampler=sampler,
                collate_fn=collate_padded,
            )

    x, lengths, labels = _data()
    return ZeroPadded(x, lengths, labels, batch_size=batch_size, n_classes=2)


def _module(options: dict):
    from hmm2torch.training.build import build_emission, build_model
    from hmm2torch.training.lightning import EMModule, GradientModule

    models = [build_model(build_emission(3, 2, 1, "diag", seed=c), 3) for c in range(2)]
    opts = dict(options)
    if opts.pop("kind") == "em":
        return EMModule(models, tol=0.0, seed=0, **opts)
    return GradientModule(models, lr=0.05, seed=0, **opts)


def run_all(out: str, devices: int, slurm: bool = False, only: str | None = None) -> None:
    """Fit every module of :data:`RUNS` on ``devices`` processes (the per-process batch size
    divided among them); rank 0 saves ``{name: {"params": [...], "history": ...}}`` to ``out``."""
    from hmm2torch.training.lightning import build_trainer, quiet_lightning

    results = {}
    for name, (options, batch, epochs, pad) in RUNS.items():
        if only and name != only:
            continue
        print(f"{name}: start", file=sys.stderr, flush=True)
        torch.manual_seed(0)
        dm = _data_module(batch if devices > 1 else batch * 2, pad)
        module = _module(options)
        with quiet_lightning():
            trainer = build_trainer(
                max_epochs=epochs,
                devices=devices,
                num_nodes=1,
                strategy="ddp" if devices > 1 else "auto",
                enable_progress_bar=False,
                enable_checkpointing=False,
            )
            trainer.fit(module, datamodule=dm)
        history = [dict(h) for h in module.history] if name.startswith(("ml", "mmi")) else None
        results[name] = {
            "params": [{k: v.detach().clone() for k, v in m.state_dict().items()} for m in module.models],
            "history": history,
            "world_size": trainer.world_size,
            "steps": int(trainer.global_step),
        }
        if slurm:
            from lightning.fabric.plugins.environments import SLURMEnvironment

            results[name]["slurm"] = isinstance(trainer.strategy.cluster_environment, SLURMEnvironment)
    if int(os.environ.get("LOCAL_RANK", os.environ.get("SLURM_PROCID", "0"))) == 0:
        torch.save(results, out)


def _compare(one: dict, many: dict) -> None:
    for name, (options, *_rest) in RUNS.items():
        tol = 1e-10 if options["kind"] == "em" else 1e-6
        assert many[name]["world_size"] == 2 and one[name]["world_size"] == 1
        assert many[name]["steps"] == one[name]["steps"], name
        for a, b in zip(one[name]["params"], many[name]["params"]):
            for k in a:
                if a[k].is_floating_point():
                    torch.testing.assert_close(b[k], a[k], rtol=tol, atol=tol, msg=f"{name}: {k}")
        if one[name]["history"] is not None:  # logged metrics: those of the global batch
            for h1, h2 in zip(one[name]["history"], many[name]["history"]):
                for key in ("train/loss", "train/loglik_per_frame"):
                    assert abs(h1[key] - h2[key]) <= 1e-6 * max(1.0, abs(h1[key])), (name, key, h1, h2)
                if name.startswith("mmi"):
                    assert abs(h1["train/accuracy"] - h2["train/accuracy"]) < 1e-12


@pytest.fixture(scope="module")
def one_process(tmp_path_factory):
    out = tmp_path_factory.mktemp("one") / "one.pt"
    run_all(str(out), devices=1)
    return torch.load(out, weights_only=False)


def test_every_module_under_ddp_equals_one_process(ddp_worker_run, one_process):
    out, _hybrid, returncode, stderr = ddp_worker_run  # the worker trains these modules first
    assert out.exists(), f"exit status {returncode}: {stderr}"
    _compare(one_process, torch.load(out, weights_only=False))


@pytest.mark.slow  # the same fits as test_every_module_under_ddp_equals_one_process, which stays in the default suite
def test_srun_launch_equals_one_process(tmp_path, one_process):
    """Two processes started by hand with the variables srun sets for 2 tasks on one node:
    Lightning takes ranks and world size from them (SLURMEnvironment), launching nothing."""
    out = tmp_path / "slurm.pt"
    common = dict(
        SLURM_JOB_ID="4242",
        SLURM_JOB_NAME="hmm2-train",
        SLURM_NTASKS="2",
        SLURM_NTASKS_PER_NODE="2",
        SLURM_NNODES="1",
        SLURM_NODELIST="localhost",
        SLURM_NODEID="0",
    )
    env = worker_env(**common)
    procs = [
        subprocess.Popen(
            [sys.executable, __file__, str(out), "--devices", "2", "--slurm"],
            env=dict(env, SLURM_PROCID=str(rank), SLURM_LOCALID=str(rank)),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for rank in range(2)
    ]
    try:
        errs = [p.communicate(timeout=300)[1] for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    assert all(p.returncode == 0 for p in procs), "\n".join(e[-3000:] for e in errs)
    many = torch.load(out, weights_only=False)
    assert all(v["slurm"] for v in many.values())
    _compare(one_process, many)


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("out")
    parser.add_argument("--devices", type=int, default=1)
    parser.add_argument("--slurm", action="store_true")
    parser.add_argument("--only", default=None)
    parser.add_argument("--hybrid", default=None, help="then the hybrid trainings of test_ddp_hybrid.py, saved here")
    args = parser.parse_args()
    run_all(args.out, args.devices, args.slurm, args.only)
    if args.hybrid:
        from test_ddp_hybrid import run_all as run_hybrid

        run_hybrid(args.hybrid, args.devices)
