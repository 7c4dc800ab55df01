#!/usr/bin/env python
"""Missing-reading benchmark: the marginal densities and expected statistics of a Gaussian mixture
against the same calls on fully observed frames.

For each case (covariance type, N states, D dims, F frames) and missing rate it times, on one
random mixture (M = 1, float64) and frames with each reading missing independently at the rate:

* ``density``: ``GaussianMixture.log_prob`` on the complete frames;
* ``marginal``: ``GaussianMixture.score_missing`` on the frames with gaps;
* ``stats`` / ``stats missing``: ``accumulate`` of the complete frames / of the frames with
  gaps (the exact expected statistics), random state weights.

Every number is the median over ``--repeats`` rounds (each round times every contender once in
turn, after a warm-up). ``--threads 1 --clock cpu`` times the calling thread's CPU seconds with
torch on one thread, which on a shared machine measures the code rather than the scheduler.

    python scripts/bench_missing.py
    python scripts/bench_missing.py --threads 1 --clock cpu --repeats 7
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
sys.path.insert(0, str(ROOT))

from hmm2torch import GaussianMixture  # noqa: E402

CASES = {"N10D8": (10, 8, 20000), "N10D16": (10, 16, 20000), "N5D4": (5, 4, 50000)}
RATES = (0.05, 0.2)


def _mixture(rng: np.random.Generator, covariance_type: str, N: int, D: int) -> GaussianMixture:
    means = rng.normal(0, 1.5, (N, 1, D))
    if covariance_type == "full":
        A = rng.normal(0, 0.4, (N, 1, D, D))
        cov = A @ np.swapaxes(A, -1, -2) + 0.5 * np.eye(D)
    else:
        cov = rng.uniform(0.3, 1.5, (N, 1, D))
    return GaussianMixture.from_params(
        np.ones((N, 1)), means, cov, covariance_type=covariance_type, dtype=torch.float64
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--clock", choices=("wall", "cpu"), default="wall")
    ap.add_argument("--cases", nargs="*", default=list(CASES))
    args = ap.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    clock = time.thread_time if args.clock == "cpu" else time.perf_counter
    rng = np.random.default_rng(0)
    print(
        f"load {os.getloadavg()[0]:.1f}, clock {args.clock}, threads {torch.get_num_threads()}, medians of {args.repeats}"
    )
    print("| case | rate | patterns | density ms | marginal ms | ratio | stats ms | stats missing ms | ratio |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for cov in ("full", "diag"):
        for name in args.cases:
            N, D, F = CASES[name]
            mix = _mixture(rng, cov, N, D)
            x = torch.from_numpy(rng.normal(0, 1.5, (F, D)))
            weights = torch.from_numpy(rng.dirichlet(np.ones(N), F))
            for rate in RATES:
                gappy = x.clone()
                gappy[torch.from_numpy(rng.random((F, D)) < rate)] = float("nan")
                n_patterns = torch.unique(~torch.isnan(gappy), dim=0).shape[0]
                with torch.no_grad():
                    scores = mix.score_missing(gappy)
                    calls = {
                        "density": lambda: mix.log_prob(x),
                        "marginal": lambda: mix.score_missing(gappy),
                        "stats": lambda: mix.accumulate(mix.init_stats(), x, weights),
                        "stats_missing": lambda: mix.accumulate(mix.init_stats(), gappy, weights, scores),
                    }
                    times = {k: [] for k in calls}
                    for f in calls.values():
                        f()
                    for _ in range(args.repeats):
                        for k, f in calls.items():
                            t0 = clock()
                            f()
                            times[k].append(clock() - t0)
                med = {k: 1e3 * statistics.median(v) for k, v in times.items()}
                print(
                    f"| {cov} {name} F{F} | {rate:.0%} | {n_patterns} | {med['density']:.1f} | {med['marginal']:.1f} | "
                    f"{med['marginal'] / med['density']:.1f}x | {med['stats']:.1f} | {med['stats_missing']:.1f} | "
                    f"{med['stats_missing'] / med['stats']:.1f}x |"
                )


if __name__ == "__main__":
    main()
