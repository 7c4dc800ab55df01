"""Seconds per EM iteration: hmm2torch (10 class models x 5 states x 16-D full-covariance
mixtures, second-order, trained as one job) vs hmmlearn's GMMHMM fitting the first-order
equivalent of every model, on the same data (50,000 frames in total), same machine, same run.

    python scripts/bench_training.py [--models 10 --states 5 --dim 16 --mix 2 --frames 50000]
"""
import argparse
import os
import sys
import time
import warnings

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--models", type=int, default=10)
    ap.add_argument("--states", type=int, default=5)
    ap.add_argument("--dim", type=int, default=16)
    ap.add_argument("--mix", type=int, default=2)
    ap.add_argument("--frames", type=int, default=50_000, help="total over all models")
    ap.add_argument("--seq-len", type=int, default=100)
    ap.add_argument("--iters", type=int, default=5)
    args = ap.parse_args()

    from hmm2torch.training import fit_many
    from hmm2torch.training.build import build_emission, build_model
    from hmm2torch.training.data import known_hmm2, sample_padded

    C, N, D, M = args.models, args.states, args.dim, args.mix
    n_seq = max(1, args.frames // (C * args.seq_len))
    data = []
    for c in range(C):
        truth = known_hmm2(N, D, M, "ergodic", seed=c, covariance_type="full")
        x, ln = sample_padded(truth, n_seq, args.seq_len, args.seq_len, seed=100 + c)
        data.append((x, ln))
    total = sum(int(ln.sum()) for _, ln in data)

    def models():
        return [build_model(build_emission(N, D, M, "full", seed=c), N, topology="ergodic")
                for c in range(C)]

    # warm-up (numba JIT compilation) on a small problem
    fit_many(models()[:1], [data[0][0][:2]], [data[0][1][:2]], n_iter=1, tol=0.0)

    ms = models()
    fit_many(ms, [d[0] for d in data], [d[1] for d in data], n_iter=1, tol=0.0)   # k-means init
    t0 = time.perf_counter()
    res = fit_many(ms, [d[0] for d in data], [d[1] for d in data], n_iter=args.iters, tol=0.0,
                   init="none")
    ours = (time.perf_counter() - t0) / args.iters
    ours_e = ours  # includes the E-step of every iteration (+1 final E-step amortised)

    # hmmlearn: first-order GMMHMM per model, from the same (first-order) start
    from hmmlearn.hmm import GMMHMM
    warnings.filterwarnings("ignore")
    t_hl = 0.0
    for c, m in enumerate(ms):
        x, ln = data[c]
        X = np.concatenate([x[b, : int(ln[b])].numpy() for b in range(len(ln))])
        h = GMMHMM(N, n_mix=M, covariance_type="full", n_iter=args.iters, tol=-np.inf,
                   init_params="", params="stmcw", min_covar=1e-6, implementation="log")
        h.startprob_ = m.start_probs.double().numpy()
        h.transmat_ = m.trans1.double().numpy()
        h.weights_ = m.emission.weights.detach().double().numpy()
        h.means_ = m.emission.means.detach().double().numpy()
        h.covars_ = m.emission.covariances.detach().double().numpy()
        t0 = time.perf_counter()
        h.fit(X, ln.numpy())
        t_hl += time.perf_counter() - t0
    theirs = t_hl / args.iters

    print(f"# {C} models x {N} states x {D}-D full-covariance {M}-component mixtures, "
          f"{total} frames in total ({n_seq} sequences x {args.seq_len} frames per model), "
          f"{args.iters} EM iterations, torch threads {torch.get_num_threads()}")
    print("| implementation | model | s / EM iteration (all models) | speed-up |")
    print("| --- | --- | ---: | ---: |")
    print(f"| hmmlearn {__import__('hmmlearn').__version__} GMMHMM | first-order | "
          f"{theirs:.3f} | 1.0x |")
    print(f"| hmm2torch fit_many | second-order (HMM2) | {ours_e:.3f} | {theirs / ours_e:.1f}x |")
    print(f"final per-frame log-likelihood (hmm2torch): "
          f"{sum(r.log_likelihoods[-1] for r in res) / total:.4f}")


if __name__ == "__main__":
    main()
