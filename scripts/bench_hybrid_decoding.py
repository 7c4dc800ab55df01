#!/usr/bin/env python
"""Decoding speed of a hybrid HMM2 / network recogniser against the Gaussian one of the same
network shape, measured in the same run (median of repeats).

    python scripts/bench_hybrid_decoding.py [--frames 20000] [--threads 2] [--members 1] [--checkpoint hybrid_command.pt]

Default: the wall-following hybrid's shape (4 commands x 1 state, MLP 2 x 256 on the piecewise-linear
encoding of 24 sonars + ring minima; ``--members`` > 1: an ensemble of such MLPs), weights random
(the cost does not depend on them), or a checkpoint written by experiment=wall_following_hybrid. Prints frames/s, the real-time factor at
10 Hz and the split between network scoring and Viterbi.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from hmm2torch.neural import build_neural_emission
from hmm2torch.recognition.decode import recognize
from hmm2torch.recognition.grammar import parse_grammar
from hmm2torch.recognition.hybrid import drop_self_edges, load_hybrid
from hmm2torch.recognition.network import compile_network
from hmm2torch.training.build import build_emission, build_model
from hmm2torch.training.hybrid import build_hybrid_models

LABELS = ["MF", "SHR", "SLR", "SLL"]


def median_time(fn, repeats: int) -> float:
    fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=20000)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--members", type=int, default=1, help="MLPs of an ensemble network (1: one MLP)")
    ap.add_argument("--checkpoint", default=None)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    if a.checkpoint:
        hm, g = load_hybrid(a.checkpoint)
    else:
        net = dict(network="mlp") if a.members == 1 else dict(network="ensemble", members=a.members, member="mlp")
        em = build_neural_emission(
            len(LABELS), 24, encoding="ple", n_bins=16, ring_pool=[3, 5, 7], hidden=256, layers=2, **net
        )
        em.fit_normalization(torch.rand(500, 24, dtype=torch.float64) * 5)
        hm = build_hybrid_models(em, LABELS, 1)
        g = drop_self_edges(parse_grammar("(" + " | ".join(LABELS) + ")+", models=LABELS))
    hm.shared.eval()
    D = hm.shared.n_features
    x = torch.rand(1, a.frames, D, dtype=torch.float64) * 5
    net = hm.attach(compile_network(g, hm.models, entry_penalty=2.0))
    gm = {lab: build_model(build_emission(3, D, 1, "diag", seed=i), 3, end="exit") for i, lab in enumerate(hm.labels)}
    gg = parse_grammar("(" + " | ".join(hm.labels) + ")+", models=list(hm.labels))
    gnet = compile_network(gg, gm)

    def hybrid():
        with hm.shared.sequence_lengths(torch.tensor([a.frames])):
            recognize(net, x)

    def scores():
        with torch.no_grad():
            hm.shared.log_prob(x)

    t_h = median_time(hybrid, a.repeats)
    t_s = median_time(scores, a.repeats)
    t_g = median_time(lambda: recognize(gnet, x), a.repeats)
    fps_h, fps_g = a.frames / t_h, a.frames / t_g
    print(f"decoding {a.frames} frames, {a.threads} threads, median of {a.repeats}")
    print(f"{'recogniser':<34}{'states':>8}{'s':>9}{'frames/s':>12}{'x real time @10 Hz':>20}")
    print(f"{'hybrid (network emission)':<34}{net.n_states:>8}{t_h:>9.3f}{fps_h:>12.0f}{fps_h / 10:>20.0f}")
    print(f"{'  of which network scoring':<34}{'':>8}{t_s:>9.3f}{a.frames / t_s:>12.0f}{'':>20}")
    print(f"{'gaussian (3 states per label)':<34}{gnet.n_states:>8}{t_g:>9.3f}{fps_g:>12.0f}{fps_g / 10:>20.0f}")
    print(f"hybrid / gaussian time ratio: {t_h / t_g:.2f}")


if __name__ == "__main__":
    main()
