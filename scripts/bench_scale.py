"""EM over a corpus larger than one process should hold: 1, 2, 4 processes (Lightning DDP, gloo, CPU).

Generates (once) a sequence directory of float32 ``.npy`` files of about ``--size-gib`` GiB in
``--dir`` (outside the repository), then for each process count runs ``--epochs`` EM epochs of
one left-right HMM2 through ``ShardedSequenceDataModule`` (each rank reads only its shard,
batch by batch; floors and the segment-means initialisation from statistics summed over the
ranks) and prints per run: peak resident memory of every rank (``ru_maxrss``) and above its
resident size before the fit, EM frames per second (epochs only, without initialisation), and
the parameter difference from one process (per tensor the largest absolute difference over the
tensor's largest magnitude, the worst tensor).

    python scripts/bench_scale.py --dir /tmp/hmm2_scale --size-gib 4
    python scripts/bench_scale.py --dir /tmp/hmm2_scale_smoke --size-gib 0.01 --epochs 1   # smoke test

Each process count runs in a fresh interpreter (``--worker``), Lightning starting its ranks.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def rss_mib() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def generate(folder: Path, size_gib: float, dim: int, n_states: int, seed: int) -> Path:
    """Sequences of 1,500-2,500 frames, ``n_states`` consecutive segments of random lengths
    around state means 0, 2, 4, ... plus unit noise, float32, until ``size_gib`` GiB."""
    from hmm2torch.corpora.sharded import INDEX, write_sequences

    if (folder / INDEX).exists():
        return folder
    rng = np.random.default_rng(seed)
    target = size_gib * 2**30
    means = 2.0 * np.arange(n_states)[:, None] + 0.3 * rng.standard_normal((n_states, dim))

    def sequences():
        written = 0
        while written < target:
            T = int(rng.integers(1500, 2501))
            cuts = np.sort(rng.choice(np.arange(1, T), n_states - 1, replace=False))
            state = np.searchsorted(cuts, np.arange(T), side="right")
            frames = (means[state] + rng.standard_normal((T, dim))).astype(np.float32)
            written += frames.nbytes
            yield frames, 0

    return write_sequences(folder, sequences(), dtype=np.float32)


class EpochClock:
    """Lightning callback: wall time of the EM epochs (after setup and initialisation)."""

    def __init__(self):
        import lightning as L

        class _Clock(L.Callback):
            def __init__(self):
                self.seconds = 0.0
                self._t0 = 0.0

            def on_train_epoch_start(self, trainer, module):
                self._t0 = time.perf_counter()

            def on_train_epoch_end(self, trainer, module):
                self.seconds += time.perf_counter() - self._t0

        self.callback = _Clock()


def worker(args) -> None:
    """One fit with ``args.procs`` processes (Lightning relaunches this command for the other
    ranks); every rank writes ``rank<r>.json``, rank 0 the models."""
    import torch

    procs = args.procs[0]
    cores = os.cpu_count() or 1
    threads = args.threads or max(1, cores // procs)
    torch.set_num_threads(threads)  # a benchmark script: each rank its share of the cores
    import numba

    numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
    from hmm2torch.training.data import known_hmm2
    from hmm2torch.training.lightning import EMModule, build_trainer
    from hmm2torch.training.lightning.data import ShardedSequenceDataModule

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    dm = ShardedSequenceDataModule(str(args.dir), batch_size=args.batch_size, in_memory=args.in_memory)
    model = known_hmm2(args.n_states, dm.dim, seed=args.seed)
    module = EMModule([model], init="left_right", init_iter=0, tol=0.0)
    # compile the numba kernels outside the timed epochs (their cache may be cold)
    from hmm2torch.training.em import accumulate, new_stats

    warm = known_hmm2(args.n_states, dm.dim, seed=args.seed)
    accumulate(warm, new_stats(warm), torch.randn(2, 60, dm.dim, dtype=torch.float64), torch.tensor([60, 45]))
    clock = EpochClock().callback
    trainer = build_trainer(
        max_epochs=args.epochs,
        strategy="ddp" if procs > 1 else "auto",
        devices=procs,
        enable_checkpointing=False,
        enable_progress_bar=False,
        default_root_dir=str(out),
        callbacks=[clock],
    )
    before = rss_mib()
    t0 = time.perf_counter()
    trainer.fit(module, datamodule=dm)
    total = time.perf_counter() - t0
    rank = trainer.global_rank
    shard = dm.train.shard(rank, trainer.world_size)
    rec = {
        "rank": rank,
        "procs": procs,
        "rss_before_fit_mib": before,
        "peak_mib": peak_mib(),
        "epoch_seconds": clock.seconds,
        "fit_seconds": total,
        "frames": dm.train.n_frames,
        "shard_frames": int(dm.train.lengths[shard].sum()),
        "epochs": trainer.current_epoch,
    }
    (out / f"rank{rank}.json").write_text(json.dumps(rec))
    if rank == 0:
        torch.save([m.state_dict() for m in module.models], out / "models.pt")


def max_rel_diff(a: list, b: list) -> float:
    import torch

    worst = 0.0
    for sa, sb in zip(a, b):
        for k, va in sa.items():
            if not torch.is_floating_point(va):
                continue
            fa, fb = va.double(), sb[k].double()
            ok = torch.isfinite(fa) & torch.isfinite(fb)
            if not bool((torch.isfinite(fa) == torch.isfinite(fb)).all()):
                return float("inf")
            if ok.any():  # relative to the tensor's largest finite magnitude
                d = (fa - fb).abs()[ok].max() / fa.abs()[ok].max().clamp_min(1e-300)
                worst = max(worst, float(d))
    return worst


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dir", type=Path, required=True, help="corpus folder (generated when it has no index)")
    ap.add_argument("--size-gib", type=float, default=4.0)
    ap.add_argument("--dim", type=int, default=16)
    ap.add_argument("--n-states", type=int, default=3)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--epochs", type=int, default=1)
    ap.add_argument("--procs", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--threads",
        type=int,
        default=0,
        help="threads per process (torch and numba); 0: the CPUs divided by the process count",
    )
    ap.add_argument(
        "--in-memory",
        action="store_true",
        help="each rank reads its shard once into memory (ShardedSequenceDataModule(in_memory=True))",
    )
    ap.add_argument("--timeout", type=float, default=3600.0, help="seconds per process count")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        worker(args)
        return
    for name in ("size_gib", "epochs", "batch_size", "dim"):
        if not getattr(args, name) > 0:
            raise SystemExit(f"--{name.replace('_', '-')}: expected a positive number")
    if ROOT in args.dir.resolve().parents:
        raise SystemExit(f"--dir: {args.dir} is inside the repository; give a folder outside it")
    t0 = time.perf_counter()
    generate(args.dir, args.size_gib, args.dim, args.n_states, args.seed)
    from hmm2torch.corpora.sharded import SequenceShards

    data = SequenceShards.open(args.dir)
    disk = sum(p.stat().st_size for p in args.dir.rglob("*") if p.is_file())
    print(
        f"corpus {args.dir}: {disk / 2**30:.2f} GiB on disk, {len(data)} sequences, {data.n_frames:,} frames, "
        f"D={data.dim} ({time.perf_counter() - t0:.0f} s to generate or open)"
    )
    padded = len(data) * int(data.lengths.max()) * data.dim * 8
    print(f"an eager padded float64 copy (B x T_max x D) would hold {padded / 2**30:.2f} GiB in every process")
    threads = args.threads or "CPUs / processes"
    held = "in memory (each rank its shard)" if args.in_memory else "lazily, batch by batch"
    print(f"load before: {os.getloadavg()}; threads per process: {threads}; sequences read {held}")
    rows, models = [], {}
    for k in args.procs:
        out = args.dir.parent / f"{args.dir.name}_runs" / f"procs{k}"
        for f in out.glob("rank*.json"):
            f.unlink()
        cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--out", str(out)]
        cmd += [f"--dir={args.dir}", f"--procs={k}", f"--epochs={args.epochs}", f"--batch-size={args.batch_size}"]
        cmd += [f"--n-states={args.n_states}", f"--seed={args.seed}", f"--threads={args.threads}"]
        cmd += ["--in-memory"] if args.in_memory else []
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        if args.threads:
            env["NUMBA_NUM_THREADS"] = str(args.threads)
        r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=args.timeout)
        if r.returncode != 0:
            raise SystemExit(f"{k} processes failed:\n{r.stderr[-3000:]}")
        recs = sorted((json.loads(f.read_text()) for f in out.glob("rank*.json")), key=lambda d: d["rank"])
        import torch

        models[k] = torch.load(out / "models.pt", weights_only=False)
        epoch_s = max(d["epoch_seconds"] for d in recs)
        rows.append((k, recs, epoch_s, recs[0]["frames"] * recs[0]["epochs"] / epoch_s))
        print(f"  {k} process(es) done, load {os.getloadavg()}")
    base_peak = rows[0][1][0]["peak_mib"]
    base_fps = rows[0][3]
    print()
    print(
        "| processes | peak RSS per rank (MiB) | above pre-fit RSS (MiB) | max / 1-proc peak | frames/s | speed-up | max rel. param diff vs 1 |"
    )
    print("|---:|---|---|---:|---:|---:|---:|")
    for k, recs, _, fps in rows:
        peaks = " / ".join(f"{d['peak_mib']:.0f}" for d in recs)
        above = " / ".join(f"{d['peak_mib'] - d['rss_before_fit_mib']:.0f}" for d in recs)
        ratio = max(d["peak_mib"] for d in recs) / base_peak
        diff = max_rel_diff(models[args.procs[0]], models[k])
        print(f"| {k} | {peaks} | {above} | {ratio:.2f} | {fps:,.0f} | {fps / base_fps:.2f} | {diff:.1e} |")
    print(f"\nload after: {os.getloadavg()}; {os.cpu_count()} CPUs")


if __name__ == "__main__":
    main()
