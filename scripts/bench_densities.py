#!/usr/bin/env python
"""Density benchmark: the fused mixture kernels against the emission's current CPU path.

For each case (N states, D dims, M components, F frames) it times, on the same random full-
covariance mixture and frames:

* ``fused``: ``density_kernels.mixture_log_densities`` (log-densities, and for M > 1 the
  responsibilities too), the torch entry with its parameter preparation included;
* ``current``: the per-component CPU kernels (``GaussianMixture.component_log_prob`` under
  ``torch.no_grad()``) and torch's logsumexp (and for M > 1 softmax) over the components, the
  emission's path without the fused kernel;
* ``emission``: ``GaussianMixture.score``, what the E-step calls (the fused kernel through the
  emission's wiring);
* the same run's matmul peak: a 2048 x 2048 ``torch.mm`` in the case's dtype, and a GEMM of
  the densities' own shape (F x D times D x N M D, what a BLAS whitening would run).

Useful flops are 2 D^2 per frame and component (as in ``bench_inference.py``). Every number
is the median over ``--repeats`` rounds, each round timing every contender once in turn
(after one warm-up call, which also absorbs numba's compilation), so that a loaded machine
slows them alike. ``--threads 1 --clock cpu`` times the calling thread's CPU seconds
(``time.thread_time``) with torch and numba on one thread: on a machine shared with other
jobs this measures the code rather than the scheduler (wall-clock calls of a few
milliseconds lose whole time slices there, long GEMMs only their share). The table is
printed and, with ``--out``, written as markdown.

    python scripts/bench_densities.py                  # all cases, float32 and float64
    python scripts/bench_densities.py --threads 1 --clock cpu
    python scripts/bench_densities.py --dtype float32 --cases N10D16 --repeats 15
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from hmm2torch import GaussianMixture  # noqa: E402
from hmm2torch.density_kernels import mixture_log_densities  # noqa: E402

CASES = {  # name: (N, D, M, frames)
    "N5D8": (5, 8, 1, 256 * 200),
    "N10D16": (10, 16, 1, 64 * 500),
    "N10D32": (10, 32, 1, 32000),
    "N10D64": (10, 64, 1, 16000),
    "N5D16M2": (5, 16, 2, 50000),
    "N10D32M3": (10, 32, 3, 16000),
}


def random_mixture(n: int, d: int, m: int, dtype: torch.dtype, seed: int) -> GaussianMixture:
    rng = np.random.default_rng(seed)
    weights = rng.uniform(0.5, 1.5, (n, m))
    a = rng.normal(0, 0.4, (n, m, d, d))
    cov = a @ np.swapaxes(a, -1, -2) + 0.5 * np.eye(d)
    return GaussianMixture.from_params(
        weights / weights.sum(-1, keepdims=True), rng.normal(0, 1.5, (n, m, d)), cov, dtype=dtype
    )


def contenders(em: GaussianMixture, x: torch.Tensor, a: torch.Tensor, b: torch.Tensor, xs, ws) -> dict:
    m = em.n_components

    def fused():
        # the emission's own parameters, as its wiring passes them (no torch op before the call)
        return mixture_log_densities(
            x, em.weight_logits, em.means, cholesky_log_diag=em.scale_tril_raw, responsibilities=m > 1
        )

    def current():
        comp = em.component_log_prob(x)
        if m == 1:
            return comp.squeeze(-1)
        return torch.logsumexp(comp, -1), torch.softmax(comp.double(), -1)

    return {
        "fused": fused,
        "current": current,
        "emission": lambda: em.score(x),
        "peak": lambda: torch.mm(a, b),
        "gemm": lambda: torch.mm(xs, ws),
    }


def run_case(name: str, dtype: torch.dtype, repeats: int, seed: int, clock=time.perf_counter) -> dict:
    n, d, m, frames = CASES[name]
    em = random_mixture(n, d, m, dtype, seed)
    gen = torch.Generator().manual_seed(seed)
    x = (torch.randn(frames, d, generator=gen, dtype=torch.float64) * 2.0).to(dtype)
    a = torch.randn(2048, 2048, generator=gen, dtype=dtype)
    b = torch.randn(2048, 2048, generator=gen, dtype=dtype)
    ws = torch.randn(d, n * m * d, generator=gen, dtype=dtype)
    with torch.no_grad():
        fns = contenders(em, x, a, b, x, ws)
        # the two paths agree (a guard that the benchmark measures the same thing)
        fused_lp, _ = fns["fused"]()
        cur = fns["current"]()
        cur_lp = cur[0] if isinstance(cur, tuple) else cur
        err = float(((fused_lp.double() - cur_lp.double()).abs() / cur_lp.double().abs().clamp(min=1)).max())
        tol = 1e-9 if dtype == torch.float64 else 1e-3
        if not err < tol:
            raise RuntimeError(f"{name}: fused and current log-densities differ by {err:.2e}")
        times: dict[str, list[float]] = {k: [] for k in fns}
        for f in fns.values():
            f()
        for _ in range(max(1, repeats)):
            for k, f in fns.items():
                t0 = clock()
                f()
                times[k].append(clock() - t0)
    med = {k: statistics.median(v) for k, v in times.items()}
    useful = 2.0 * d * d * n * m * frames
    gflops = {
        "fused": useful / med["fused"] / 1e9,
        "current": useful / med["current"] / 1e9,
        "emission": useful / med["emission"] / 1e9,
        "peak": 2.0 * 2048**3 / med["peak"] / 1e9,
        "gemm": 2.0 * frames * d * n * m * d / med["gemm"] / 1e9,
    }
    return {"name": name, "n": n, "d": d, "m": m, "frames": frames, "ms": med, "gflops": gflops, "err": err}


def table(rows: list[dict], dtype_name: str) -> str:
    lines = [
        f"#### {dtype_name}",
        "",
        "| case | N | D | M | frames | fused ms | fused GFLOP/s | fused % peak | current ms | current GFLOP/s "
        "| current % peak | speed-up | emission ms | emission % peak | matmul peak GFLOP/s "
        "| density-shaped GEMM GFLOP/s |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        g, ms = r["gflops"], r["ms"]
        lines.append(
            f"| {r['name']} | {r['n']} | {r['d']} | {r['m']} | {r['frames']} | {1e3 * ms['fused']:.2f} | "
            f"{g['fused']:.1f} | {100 * g['fused'] / g['peak']:.0f}% | {1e3 * ms['current']:.2f} | "
            f"{g['current']:.1f} | {100 * g['current'] / g['peak']:.0f}% | {ms['current'] / ms['fused']:.1f}x | "
            f"{1e3 * ms['emission']:.2f} | {100 * g['emission'] / g['peak']:.0f}% | "
            f"{g['peak']:.1f} | {g['gemm']:.1f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cases", default=",".join(CASES), help="comma list of " + ",".join(CASES))
    p.add_argument("--dtype", default="float32,float64", help="comma list of float32, float64")
    p.add_argument("--repeats", type=int, default=9, help="timed rounds per case")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=0, help="torch and numba threads (0: leave as they are)")
    p.add_argument("--clock", choices=("wall", "cpu"), default="wall", help="cpu: the thread's CPU time")
    p.add_argument("--out", default="", help="also write the tables (markdown) here")
    args = p.parse_args(argv)
    if args.clock == "cpu" and args.threads != 1:
        raise ValueError("--clock cpu: needs --threads 1 (other threads' time is not counted)")
    if args.threads > 0:
        import numba

        torch.set_num_threads(args.threads)
        numba.set_num_threads(args.threads)
    clock = time.thread_time if args.clock == "cpu" else time.perf_counter
    names = [c for c in args.cases.split(",") if c]
    for c in names:
        if c not in CASES:
            raise ValueError(f"--cases: unknown case {c!r} (use {', '.join(CASES)})")
    load_before = os.getloadavg()
    parts = [
        "### Fused mixture densities",
        "",
        f"`python scripts/bench_densities.py --cases {','.join(names)} --dtype {args.dtype} "
        f"--repeats {args.repeats} --threads {args.threads} --clock {args.clock}`; torch threads "
        f"{torch.get_num_threads()}; load average before "
        f"{load_before[0]:.2f}. Median {args.clock}-clock ms over the rounds; useful flops 2 D^2 N M per frame; "
        "% peak against the same run's 2048 x 2048 matmul in the same dtype.",
        "",
    ]
    for dtype_name in [t for t in args.dtype.split(",") if t]:
        if dtype_name not in ("float32", "float64"):
            raise ValueError(f"--dtype: expected float32 or float64, got {dtype_name!r}")
        dtype = getattr(torch, dtype_name)
        rows = []
        for c in names:
            r = run_case(c, dtype, args.repeats, args.seed, clock)
            print(
                f"{dtype_name} {c}: fused {1e3 * r['ms']['fused']:.2f} ms {r['gflops']['fused']:.1f} GFLOP/s, "
                f"current {1e3 * r['ms']['current']:.2f} ms, peak {r['gflops']['peak']:.1f} GFLOP/s",
                flush=True,
            )
            rows.append(r)
        parts.append(table(rows, dtype_name))
    parts.append(f"Load average after: {os.getloadavg()[0]:.2f}.\n")
    text = "\n".join(parts)
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)


if __name__ == "__main__":
    main()
