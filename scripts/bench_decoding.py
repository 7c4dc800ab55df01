#!/usr/bin/env python
"""Decoding speed of compiled recognition networks (frames/s and x real time at 10 Hz):
an indoor-sized network (5 models x 5 states, the per-side grammar) and a large synthetic one
(100 models x 8 states, every model may follow every other), through hmm2torch (numba Viterbi
and the torch beam Viterbi), and the indoor network through a first-order pair-expanded HMM in
hmmlearn (states = the chart's pairs, built sparse here, dense in hmmlearn) for comparison.

    python scripts/bench_decoding.py [--frames 3000] [--repeat 3]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from hmm2torch.recognition import compile_network, parse_grammar, recognize
from hmm2torch.training.build import build_emission, build_model


def members(names, n_states, dim, seed=0):
    out = {}
    g = torch.Generator().manual_seed(seed)
    for i, n in enumerate(names):
        em = build_emission(n_states, dim, seed=seed + i)
        m = build_model(em, n_states, end="exit")
        with torch.no_grad():
            em.means.copy_(3 * torch.randn(em.means.shape, generator=g, dtype=torch.float64))
        out[n] = m
    return out


def timed(fn, repeat):
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def pair_expanded(net):
    """First-order HMM over (pairs + first-frame states) equivalent to the composite HMM2."""
    p = net.decode_params
    s = p.structure
    N, P = s.n_states, s.n_pairs
    S = N + P
    A = np.zeros((S, S))
    t1 = torch.exp(p.log_trans1).numpy()
    pi, pj = s.pairs[:, 0].numpy(), s.pairs[:, 1].numpy()
    A[pi, N + np.arange(P)] = t1[pi, pj]
    A[N + s.src.numpy(), N + s.dst.numpy()] = torch.exp(p.log_trans2).numpy()
    A = A / np.maximum(A.sum(1, keepdims=True), 1e-300)  # hmmlearn wants stochastic rows
    start = np.zeros(S)
    start[:N] = torch.exp(p.log_start).numpy()
    emit_state = np.concatenate([np.arange(N), pj])
    return start, A, emit_state


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=3000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    rows = []
    side = ["corridor", "start", "end", "door", "tee"]
    g_in = parse_grammar("corridor? ((start | end | door | tee) corridor)* (start | end | door | tee)?")
    net_in = compile_network(g_in, members(side, 5, 16))
    names = [f"m{i:03d}" for i in range(100)]
    g_big = parse_grammar("(" + " | ".join(names) + ")+0.999")
    t0 = time.perf_counter()
    net_big = compile_network(g_big, members(names, 8, 4))
    t_build = time.perf_counter() - t0
    for label, net, D in (("indoor (5x5, 16-dim)", net_in, 16), ("synthetic (100x8, 4-dim)", net_big, 4)):
        x = torch.randn(1, args.frames, D, dtype=torch.float64)
        recognize(net, x[:, :50])
        for backend, beam in (("numba", None), ("torch", None), ("torch", 20.0)):
            if net is net_big and backend == "torch" and beam is None:
                continue
            t = timed(lambda: recognize(net, x, backend=backend, beam=beam), args.repeat)
            fps = args.frames / t
            rows.append(
                (
                    label,
                    net.n_states,
                    net.n_triples,
                    f"hmm2torch {backend}" + (f" beam {beam:g}" if beam else ""),
                    fps,
                    fps / 10.0,
                )
            )
    try:
        from hmmlearn import base

        class Precomputed(base.BaseHMM):
            def _compute_log_likelihood(self, X):
                return X

            def _get_n_fit_scalars_per_param(self):
                return {}

            def _check(self):
                pass

        start, A, emit = pair_expanded(net_in)
        x = torch.randn(1, args.frames, 16, dtype=torch.float64)
        lo = net_in.model.emission.log_prob(x)[0].detach().numpy()
        hm = Precomputed(n_components=len(start), implementation="log")
        hm.startprob_, hm.transmat_ = start, A

        def run():
            hm.decode(lo[:, emit], algorithm="viterbi")

        t = timed(run, args.repeat)
        rows.append(
            (
                "indoor (5x5, 16-dim)",
                len(start),
                int((A > 0).sum()),
                "hmmlearn pair-expanded HMM1",
                args.frames / t,
                args.frames / t / 10.0,
            )
        )
    except Exception as exc:  # noqa: BLE001
        print(f"hmmlearn comparison skipped: {exc}")
    print(f"large network compiled in {t_build:.2f} s; {args.frames} frames, median of {args.repeat}")
    print("| network | states | triples (pairs x pairs for HMM1) | decoder | frames/s | x real time (10 Hz) |")
    print("| --- | ---: | ---: | --- | ---: | ---: |")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]} | {r[3]} | {r[4]:,.0f} | {r[5]:,.0f} |")


if __name__ == "__main__":
    main()
