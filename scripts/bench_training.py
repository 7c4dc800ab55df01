"""Training benchmark, same machine, same run:

1. seconds per EM iteration: hmm2torch (10 class models x 5 states x 16-D full-covariance
   mixtures, second-order, trained as one job) vs hmmlearn's GMMHMM fitting the first-order
   equivalent of every model on the same data (50,000 frames in total); with ``--device cuda``
   also the same fit on the GPU; followed by the iteration split by kernel on both sides
   (``--only hmmlearn-parts`` prints that split alone);
2. one EM iteration of hmm2torch vs dynamax's ``GaussianHMM.fit_em`` on the pair expansion (a
   first-order HMM over the chart's pairs) of one ergodic model, same data;
3. ``fit`` of a sparse left-right model (B sequences, two sizes of N): seconds per iteration and
   peak memory above the data, with the number of allowed triples;
4. one embedded EM iteration on runs through a chain of every model of a 100-model x 8-state
   set (and of a 50-model set): seconds and peak memory, with the composite sizes;
5. ``--only em``: the parts of one EM iteration of case 1 (forward and E-step of all models,
   the E-step and the M-step batched over models against the per-model loop; the M-step
   timings include restoring the models' parameters);
6. ``--only gradient``: a gradient step (forward + backward of the summed log-likelihood,
   float32, full Gaussians, every parameter) on the cases of ``bench_inference.py``, against
   the no-grad forward, the E-step (``expected_counts``), autograd through the torch
   recursion and dynamax's ``jax.value_and_grad`` of ``hmm_filter`` on the pair expansion
   (densities inside the jitted function; skipped without jax / dynamax), with a per-part
   breakdown; then the step's memory at T = 2,500 / 5,000 / 10,000 (B = 16, N = 10);
7. ``--only mmi``: one MMI epoch (boosted MMI, every parameter, Adam, the mini-batches of
   ``recognition.discriminative``) over the indoor experiment's training runs against one embedded
   EM pass over the same runs from the same models, per track, interleaved, with a per-part
   breakdown of one mini-batch (EM-trained models from ``--cache-dir``, trained on first use and
   reused whatever the code).

Peak memory is measured in a fresh process per case (peak RSS minus the RSS before training).

    python scripts/bench_training.py [--device cuda] [--quick]
        [--only hmmlearn|hmmlearn-parts|em|dynamax|scaling|gradient|mmi]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
import warnings

import numpy as np
import torch

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _reset_peak() -> bool:
    """Reset the kernel's peak-RSS mark (Linux /proc/self/clear_refs); False where unsupported."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return _hwm_mb() > 0
    except OSError:
        return False


def _hwm_mb() -> float:
    """Peak RSS since the last ``_reset_peak`` (VmHWM), MB; 0 where unavailable."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


# ------------------------------------------------------------------------------ cases
def case_sparse_fit(n_states: int, n_seq: int, seq_len: int, iters: int) -> dict:
    from hmm2torch.training import fit
    from hmm2torch.training.build import build_emission, build_model

    g = torch.Generator().manual_seed(0)
    # data that walks through the chain: state n emits around n
    x = (
        (torch.arange(seq_len, dtype=torch.float64)[None, :, None] * n_states / seq_len)
        .floor()
        .expand(n_seq, seq_len, 2)
        .clone()
    )
    x += 0.3 * torch.randn(x.shape, generator=g, dtype=torch.float64)
    ln = torch.full((n_seq,), seq_len)
    model = build_model(build_emission(n_states, 2, 1, "diag"), n_states, topology="left_right")
    fit(model, x[:2], ln[:2], n_iter=1, tol=0.0)  # JIT warm-up
    model = build_model(build_emission(n_states, 2, 1, "diag"), n_states, topology="left_right")
    base = _rss_mb()
    t0 = time.perf_counter()
    res = fit(model, x, ln, n_iter=iters, tol=0.0, init_iter=0)
    dt = time.perf_counter() - t0
    return {
        "seconds_per_iter": res.seconds_per_iter,
        "seconds_total": dt,
        "peak_mb": _peak_mb() - base,
        "triples": model.structure.n_triples,
        "pairs": model.structure.n_pairs,
        "frames": int(ln.sum()),
    }


def case_embedded(n_models: int, n_states: int, n_runs: int, seg_len: int) -> dict:
    from hmm2torch.recognition.embedded import embedded_fit
    from hmm2torch.recognition.grammar import sequence_grammar
    from hmm2torch.recognition.network import compile_network
    from hmm2torch.training.build import build_emission, build_model

    g = torch.Generator().manual_seed(0)
    D = 3
    names = [f"m{i}" for i in range(n_models)]
    models = {}
    centres = 4 * torch.randn(n_models, n_states, D, generator=g, dtype=torch.float64)
    for i, name in enumerate(names):
        em = build_emission(n_states, D, 1, "diag", seed=i)
        models[name] = build_model(em, n_states, end="exit")
        with torch.no_grad():
            em.means.copy_(centres[i][:, None])
    runs = []
    per_state = max(1, seg_len // n_states)
    for r in range(n_runs):
        order = torch.randperm(n_models, generator=g).tolist()
        frames = [centres[i].repeat_interleave(per_state, 0) for i in order]
        x = torch.cat(frames) + 0.5 * torch.randn(n_models * n_states * per_state, D, generator=g, dtype=torch.float64)
        runs.append((x, [names[i] for i in order]))
    net = compile_network(sequence_grammar(runs[0][1]), models)
    sizes = {
        "composite_states": net.model.n_states,
        "composite_triples": net.model.structure.n_triples,
        "frames_per_run": int(runs[0][0].shape[0]),
    }
    first = runs[0][1][:2]
    embedded_fit({k: models[k] for k in first}, [(runs[0][0][: 2 * n_states * per_state], first)], n_iter=1)  # warm-up
    base = _rss_mb()
    t0 = time.perf_counter()
    res = embedded_fit(models, runs, n_iter=1)
    dt = time.perf_counter() - t0
    return {"seconds": dt, "peak_mb": _peak_mb() - base, "runs_used": res.n_runs, **sizes}


def case_network_estep(n_models: int, n_states: int, n_runs: int, frames: int) -> dict:
    """The E-step of one EM iteration over the free-grammar network of all models (every model
    may follow every other): expected counts on the composite, routed to the members."""
    from hmm2torch.recognition import compile_network, parse_grammar
    from hmm2torch.recognition.embedded import _route
    from hmm2torch.training.build import build_emission, build_model
    from hmm2torch.training.em import new_stats

    D = 4
    names = [f"m{i:03d}" for i in range(n_models)]
    models = {
        n: build_model(build_emission(n_states, D, 1, "diag", seed=i), n_states, end="exit")
        for i, n in enumerate(names)
    }
    net = compile_network(parse_grammar("(" + " | ".join(names) + ")+0.999"), models)
    model = net.model
    g = torch.Generator().manual_seed(0)
    xs = [torch.randn(1, frames, D, generator=g, dtype=torch.float64) for _ in range(n_runs)]
    model.expected_counts(xs[0][:, :20])  # warm-up
    s = model.structure
    N = model.n_states
    tk = ((s.triples[:, 0] * N + s.triples[:, 1]) * N + s.triples[:, 2]).numpy()
    pk = (s.pairs[:, 0] * N + s.pairs[:, 1]).numpy()
    base = _rss_mb()
    t0 = time.perf_counter()
    stats = {n: new_stats(m) for n, m in models.items()}
    for x in xs:
        c = model.expected_counts(x)
        c64 = lambda t: t.double().numpy()  # noqa: E731
        _route(net.routes["trans2"], tk, c64(c.triple_counts), net, stats, models)
        _route(net.routes["trans1"], pk, c64(c.trans1_counts), net, stats, models)
        _route(net.routes["exit2"], pk, c64(c.end2_counts), net, stats, models)
    dt = time.perf_counter() - t0
    return {
        "seconds": dt,
        "peak_mb": _peak_mb() - base,
        "composite_states": N,
        "composite_triples": s.n_triples,
        "frames_per_run": frames,
    }


def _in_subprocess(name: str, **kw) -> dict:
    code = (
        f"import json, sys; sys.path.insert(0, {ROOT!r}); sys.argv = ['x'];"
        f"import importlib.util as u; s = u.spec_from_file_location('b', {__file__!r});"
        f"b = u.module_from_spec(s); s.loader.exec_module(b);"
        f"print('RESULT' + json.dumps(b.{name}(**{kw!r})))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    line = [ln for ln in out.stdout.splitlines() if ln.startswith("RESULT")]
    if out.returncode != 0 or not line:
        raise RuntimeError(f"{name} failed:\n{out.stderr[-3000:]}")
    return json.loads(line[0][6:])


# ------------------------------------------------------------------------------ EM vs peers
def _class_data(C, N, D, M, frames, seq_len):
    from hmm2torch.training.data import known_hmm2, sample_padded

    n_seq = max(1, frames // (C * seq_len))
    data = []
    for c in range(C):
        truth = known_hmm2(N, D, M, "ergodic", seed=c, covariance_type="full")
        data.append(sample_padded(truth, n_seq, seq_len, seq_len, seed=100 + c))
    return data, n_seq


def em_vs_hmmlearn(args) -> list[str]:
    from hmm2torch.training import fit_many
    from hmm2torch.training.build import build_emission, build_model

    C, N, D, M = args.models, args.states, args.dim, args.mix
    data, n_seq = _class_data(C, N, D, M, args.frames, args.seq_len)
    total = sum(int(ln.sum()) for _, ln in data)

    def models(device="cpu"):
        return [
            build_model(build_emission(N, D, M, "full", seed=c), N, topology="ergodic").to(device) for c in range(C)
        ]

    fit_many(models()[:1], [data[0][0][:2]], [data[0][1][:2]], n_iter=1, tol=0.0)  # JIT
    rows = []
    ms = models()
    fit_many(ms, [d[0] for d in data], [d[1] for d in data], n_iter=1, tol=0.0)  # k-means init
    init_state = [{k: v.clone() for k, v in m.state_dict().items()} for m in ms]
    times = []
    for _ in range(args.repeat):
        for m, st in zip(ms, init_state):
            m.load_state_dict(st)
        t0 = time.perf_counter()
        res = fit_many(ms, [d[0] for d in data], [d[1] for d in data], n_iter=args.iters, tol=0.0, init="none")
        times.append((time.perf_counter() - t0) / args.iters)
    ours = statistics.median(times)
    for m, st in zip(ms, init_state):
        m.load_state_dict(st)

    from hmmlearn.hmm import GMMHMM

    warnings.filterwarnings("ignore")
    t_hl = 0.0
    for c, m in enumerate(ms):
        x, ln = data[c]
        X = np.concatenate([x[b, : int(ln[b])].numpy() for b in range(len(ln))])
        h = GMMHMM(
            N,
            n_mix=M,
            covariance_type="full",
            n_iter=args.iters,
            tol=-np.inf,
            init_params="",
            params="stmcw",
            min_covar=1e-6,
            implementation="log",
        )
        h.startprob_ = m.start_probs.double().numpy()
        h.transmat_ = m.trans1.double().numpy()
        h.weights_ = m.emission.weights.detach().double().numpy()
        h.means_ = m.emission.means.detach().double().numpy()
        h.covars_ = m.emission.covariances.detach().double().numpy()
        t0 = time.perf_counter()
        h.fit(X, ln.numpy())
        t_hl += time.perf_counter() - t0
    theirs = t_hl / args.iters
    rows.append(
        f"# EM: {C} models x {N} states x {D}-D full-covariance {M}-component mixtures, "
        f"{total} frames ({n_seq} x {args.seq_len} per model), {args.iters} iterations, "
        f"median of {args.repeat}, torch threads {torch.get_num_threads()}"
    )
    rows.append("| implementation | model | device | s / EM iteration (all models) | speed-up |")
    rows.append("| --- | --- | --- | ---: | ---: |")
    rows.append(f"| hmmlearn {__import__('hmmlearn').__version__} GMMHMM | first-order | cpu | {theirs:.3f} | 1.0x |")
    rows.append(f"| hmm2torch fit_many | second-order (HMM2) | cpu | {ours:.3f} | {theirs / ours:.1f}x |")
    if args.device == "cuda":
        if not torch.cuda.is_available():
            rows.append("| hmm2torch fit_many | second-order (HMM2) | cuda | (no GPU) | |")
        else:
            mg = models("cuda")
            for m, st in zip(mg, init_state):
                m.load_state_dict(st)
            xs = [d[0].cuda() for d in data]
            ls = [d[1].cuda() for d in data]
            fit_many(mg, xs, ls, n_iter=1, tol=0.0, init="none")  # warm-up
            for m, st in zip(mg, init_state):
                m.load_state_dict(st)
            torch.cuda.synchronize()
            t0 = time.perf_counter()
            fit_many(mg, xs, ls, n_iter=args.iters, tol=0.0, init="none")
            torch.cuda.synchronize()
            gpu = (time.perf_counter() - t0) / args.iters
            rows.append(f"| hmm2torch fit_many | second-order (HMM2) | cuda | {gpu:.3f} | {theirs / gpu:.1f}x |")
    rows.append(f"final per-frame log-likelihood (hmm2torch): {sum(r.log_likelihoods[-1] for r in res) / total:.4f}")
    rows.append(f"one EM iteration: {theirs / ours:.1f}x hmmlearn (target >= 40x), 1-min load {os.getloadavg()[0]:.1f}")
    rows += [""] + em_kernel_breakdown(args)  # where each side's time goes
    return rows


def em_kernel_breakdown(args) -> list[str]:
    """One EM iteration of the hmmlearn case split by kernel, ours and hmmlearn's, each part
    timed around its own calls (medians over ``--repeat`` iterations, ms for all models).
    Ours: densities and component responsibilities (one fused pass for every model,
    ``score_many``), the forward-backward recursion (every model in one lane kernel call,
    ``kernels_many.expected_counts_many``), the weighted moments (every model in one kernel
    call, ``gaussian.accumulate_many``) and the batched M-step. hmmlearn GMMHMM
    (log implementation): the state log-densities (``_compute_log_likelihood``), the
    forward-backward recursion and posteriors (the rest of ``_fit_log``), the responsibilities,
    moments and transition counts (``_accumulate_sufficient_statistics``) and the M-step."""
    import copy

    from hmmlearn.hmm import GMMHMM

    from hmm2torch.emissions.gaussian import accumulate_many, score_many
    from hmm2torch.training import fit_many
    from hmm2torch.training.build import build_emission, build_model
    from hmm2torch.training.em import EMConfig, _counts_many, _prepare_data, compute_floor, m_update_many, new_stats

    C, N, D, M = args.models, args.states, args.dim, args.mix
    data, n_seq = _class_data(C, N, D, M, args.frames, args.seq_len)
    models = [build_model(build_emission(N, D, M, "full", seed=c), N, topology="ergodic") for c in range(C)]
    fit_many(models, [d[0] for d in data], [d[1] for d in data], n_iter=1, tol=0.0)  # init + JIT
    cfg = EMConfig()
    floors = [compute_floor(x, ln, cfg) for x, ln in data]
    prepared = [_prepare_data(m, x, ln, None) for m, (x, ln) in zip(models, data)]
    state = [copy.deepcopy(m.state_dict()) for m in models]
    ours = {k: [] for k in ("densities + responsibilities", "recursion", "moments", "M-step")}
    with torch.no_grad():
        for _ in range(args.repeat + 1):
            for m, st in zip(models, state):
                m.load_state_dict(st)
            part = dict.fromkeys(ours, 0.0)
            stats = [new_stats(m) for m in models]
            for j in range(max(len(d.batches) for d in prepared)):
                t0 = time.perf_counter()
                scores = score_many([m.emission for m in models], [d.batches[j][0] for d in prepared])
                part["densities + responsibilities"] += time.perf_counter() - t0
                t0 = time.perf_counter()
                joint = _counts_many(models, scores, [d.batches[j][1] for d in prepared])
                part["recursion"] += time.perf_counter() - t0
                t0 = time.perf_counter()
                frames, gammas = [], []
                for d, counts in zip(prepared, joint):
                    xb, _ = d.batches[j]
                    B, T, _ = xb.shape
                    frames.append(xb.reshape(B * T, D))
                    gammas.append(counts.state_posteriors.reshape(B * T, N).to(torch.float64))
                accumulate_many([m.emission for m in models], [st_.emission for st_ in stats], frames, gammas, scores)
                part["moments"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            m_update_many(models, stats, cfg, floors)
            part["M-step"] += time.perf_counter() - t0
            for k, v in part.items():
                ours[k].append(v)
    for m, st in zip(models, state):
        m.load_state_dict(st)
    ours_med = {k: 1e3 * statistics.median(v[1:]) for k, v in ours.items()}

    warnings.filterwarnings("ignore")
    theirs = {k: [] for k in ("densities", "recursion + posteriors", "responsibilities + moments + xi", "M-step")}
    for _ in range(args.repeat):
        part = dict.fromkeys(theirs, 0.0)
        for c, m in enumerate(models):
            x, ln = data[c]
            X = np.concatenate([x[b, : int(ln[b])].numpy() for b in range(len(ln))]).astype(np.float64)
            h = GMMHMM(
                N,
                n_mix=M,
                covariance_type="full",
                n_iter=1,
                tol=-np.inf,
                init_params="",
                params="stmcw",
                min_covar=1e-6,
                implementation="log",
            )
            h.startprob_ = m.start_probs.double().numpy()
            h.transmat_ = m.trans1.double().numpy()
            h.weights_ = m.emission.weights.detach().double().numpy()
            h.means_ = m.emission.means.detach().double().numpy()
            h.covars_ = m.emission.covariances.detach().double().numpy()
            h._check()

            def timed(fn, key, part=part):
                def wrapper(*a, **kw):
                    t0 = time.perf_counter()
                    out = fn(*a, **kw)
                    part[key] += time.perf_counter() - t0
                    return out

                return wrapper

            h._compute_log_likelihood = timed(h._compute_log_likelihood, "densities")
            fit_log = timed(h._fit_log, "recursion + posteriors")
            h._fit_log = fit_log
            h._accumulate_sufficient_statistics = timed(
                h._accumulate_sufficient_statistics, "responsibilities + moments + xi"
            )
            h._do_mstep = timed(h._do_mstep, "M-step")
            stats, _ = h._do_estep(X, ln.numpy())
            h._do_mstep(stats)
        part["recursion + posteriors"] -= part["densities"]  # _fit_log includes the densities
        for k, v in part.items():
            theirs[k].append(v)
    theirs_med = {k: 1e3 * statistics.median(v) for k, v in theirs.items()}
    load = os.getloadavg()[0]
    rows = [
        f"# EM iteration by kernel: {C} models x {N} states x {D}-D full {M}-component mixtures, "
        f"{sum(int(ln.sum()) for _, ln in data)} frames, medians of {args.repeat}, 1-min load {load:.1f}",
        "| hmm2torch part | ms | hmmlearn part | ms | hmmlearn / ours |",
        "| --- | ---: | --- | ---: | ---: |",
    ]
    for (ko, vo), (kt, vt) in zip(ours_med.items(), theirs_med.items()):
        rows.append(f"| {ko} | {vo:.1f} | {kt} | {vt:.1f} | {vt / vo:.1f}x |")
    to, tt = sum(ours_med.values()), sum(theirs_med.values())
    rows.append(f"| total | {to:.1f} | total | {tt:.1f} | {tt / to:.1f}x |")
    return rows


def em_breakdown(args) -> list[str]:
    """One EM iteration of the hmmlearn case split into its parts, interleaved round-robin:
    the E-step of every model as ``fit_many`` runs it (all models' densities in one kernel call
    per batch) and model by model (``e_step``), the forward of the same data
    (``log_likelihood``), and the M-step of all models batched (``m_update_many``) against the per-model loop
    (``m_update`` per model)."""
    import copy

    from hmm2torch.training import e_step, fit_many
    from hmm2torch.training.build import build_emission, build_model
    from hmm2torch.training.em import (
        EMConfig,
        _e_step_many,
        _prepare_data,
        compute_floor,
        m_update,
        m_update_many,
    )

    C, N, D, M = args.models, args.states, args.dim, args.mix
    data, n_seq = _class_data(C, N, D, M, args.frames, args.seq_len)
    total = sum(int(ln.sum()) for _, ln in data)
    models = [build_model(build_emission(N, D, M, "full", seed=c), N, topology="ergodic") for c in range(C)]
    fit_many(models, [d[0] for d in data], [d[1] for d in data], n_iter=1, tol=0.0)  # init + JIT
    cfg = EMConfig()
    floors = [compute_floor(x, ln, cfg) for x, ln in data]
    stats = [e_step(m, x, ln) for m, (x, ln) in zip(models, data)]
    state = [copy.deepcopy(m.state_dict()) for m in models]

    def restore():
        for m, st in zip(models, state):
            m.load_state_dict(st)

    def forward():
        with torch.no_grad():
            for m, (x, ln) in zip(models, data):
                m.log_likelihood(x, ln)

    prepared = [_prepare_data(m, x, ln, None) for m, (x, ln) in zip(models, data)]

    def estep():  # what fit_many runs: every model's densities in one kernel call
        _e_step_many(models, prepared, "baum_welch")

    def estep_each():
        for m, (x, ln) in zip(models, data):
            e_step(m, x, ln)

    def mstep_batched():
        restore()
        m_update_many(models, stats, cfg, floors)

    def mstep_loop():
        restore()
        for m, s, f in zip(models, stats, floors):
            m_update(m, s, cfg, f)

    fns = {
        "forward": forward,
        "E-step": estep,
        "E-step per model": estep_each,
        "M-step batched": mstep_batched,
        "M-step per model": mstep_loop,
    }
    med = _interleaved_medians(fns, {k: args.repeat for k in fns})
    restore()
    load = os.getloadavg()[0]
    return [
        f"# EM parts: {C} models x {N} states x {D}-D full-covariance {M}-component mixtures, "
        f"{total} frames ({n_seq} x {args.seq_len} per model), median of {args.repeat}, "
        f"torch threads {torch.get_num_threads()}, 1-min load {load:.1f}",
        "| part (all models) | ms | / forward |",
        "| --- | ---: | ---: |",
        *[f"| {k} | {1e3 * v:.1f} | {v / med['forward']:.2f}x |" for k, v in med.items()],
        f"E-step / forward {med['E-step'] / med['forward']:.2f}x (target <= 1.5x); "
        f"E-step per model / batched {med['E-step per model'] / med['E-step']:.2f}x; "
        f"M-step per-model loop / batched {med['M-step per model'] / med['M-step batched']:.2f}x",
    ]


def em_vs_dynamax(args) -> list[str]:
    try:
        import jax
        import jax.numpy as jnp
        from dynamax.hidden_markov_model import GaussianHMM
    except Exception as exc:  # noqa: BLE001 - an optional peer: say why the row is missing
        return [f"# dynamax row skipped: {type(exc).__name__}: {exc}"]
    from hmm2torch.training import fit
    from hmm2torch.training.build import build_emission, build_model

    N, D = 5, 4
    data, n_seq = _class_data(1, N, D, 1, 20_000, 100)
    x, ln = data[0]
    P = N * N
    m = build_model(build_emission(N, D, 1, "full"), N, topology="ergodic")
    fit(m, x[:2], ln[:2], n_iter=1, tol=0.0)  # JIT + init
    fit(m, x, ln, n_iter=1, tol=0.0)
    st = {k: v.clone() for k, v in m.state_dict().items()}
    times = []
    for _ in range(args.repeat):
        m.load_state_dict(st)
        t0 = time.perf_counter()
        fit(m, x, ln, n_iter=args.iters, tol=0.0, init="none")
        times.append((time.perf_counter() - t0) / args.iters)
    ours = statistics.median(times)
    hmm = GaussianHMM(P, D)
    key = jax.random.PRNGKey(0)
    X = jnp.asarray(x.numpy(), dtype=jnp.float32)
    params, props = hmm.initialize(key, method="kmeans", emissions=X)
    hmm.fit_em(params, props, X, num_iters=1, verbose=False)  # compile
    times = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        out, lls = hmm.fit_em(params, props, X, num_iters=args.iters, verbose=False)
        jax.block_until_ready(lls)
        times.append((time.perf_counter() - t0) / args.iters)
    theirs = statistics.median(times)
    import dynamax

    return [
        f"# EM on one ergodic HMM2 (N={N}, D={D}, full covariance), {int(ln.sum())} frames "
        f"({n_seq} x 100); dynamax fits the pair expansion: a first-order GaussianHMM "
        f"with {P} states",
        "| implementation | s / EM iteration | speed-up |",
        "| --- | ---: | ---: |",
        f"| dynamax {getattr(dynamax, '__version__', '?')} GaussianHMM.fit_em (jit) | {theirs:.4f} | 1.0x |",
        f"| hmm2torch fit | {ours:.4f} | {theirs / ours:.1f}x |",
    ]


def scaling(args) -> list[str]:
    rows = [
        "# fit of a sparse left-right HMM2 (D=2 diagonal), one process per case",
        "| N | allowed triples | pairs | sequences x frames | s / iteration | peak MB above data |",
        "| ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    B = 100 if args.quick else 1000
    for n in (15, 30):
        r = _in_subprocess("case_sparse_fit", n_states=n, n_seq=B, seq_len=4 * n, iters=3)
        rows.append(
            f"| {n} | {r['triples']} | {r['pairs']} | {B} x {4 * n} | "
            f"{r['seconds_per_iter']:.3f} | {r['peak_mb']:.1f} |"
        )
    rows += [
        "",
        "# one embedded EM iteration: every run goes through a chain of all models (8 states each)",
        "| models | composite states | composite triples | runs x frames | s / iteration | peak MB above data |",
        "| ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    runs = 2 if args.quick else 10
    for n_models in (50, 100):
        r = _in_subprocess("case_embedded", n_models=n_models, n_states=8, n_runs=runs, seg_len=16)
        rows.append(
            f"| {n_models} | {r['composite_states']} | {r['composite_triples']} | "
            f"{runs} x {r['frames_per_run']} | {r['seconds']:.2f} | "
            f"{r['peak_mb']:.1f} |"
        )
    rows += [
        "",
        "# E-step of one EM iteration over the free-grammar network (every model may "
        "follow every other; 8 states each), counts routed to the members",
        "| models | composite states | composite triples | runs x frames | seconds | peak MB above data |",
        "| ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for n_models in (50, 100):
        r = _in_subprocess(
            "case_network_estep", n_models=n_models, n_states=8, n_runs=runs, frames=500 if args.quick else 2000
        )
        rows.append(
            f"| {n_models} | {r['composite_states']} | {r['composite_triples']} | "
            f"{runs} x {r['frames_per_run']} | {r['seconds']:.2f} | "
            f"{r['peak_mb']:.1f} |"
        )
    return rows


# ------------------------------------------------------------------------------ gradient step
GRADIENT_SIZES = [(5, 8, 200, 256), (10, 16, 500, 64), (3, 2, 1000, 512)]  # as bench_inference.py
GRADIENT_STRUCTURES = ("left_right", "ergodic")


def _bench_case(n: int, d: int, structure: str, t_len: int, batch: int, seed: int = 0):
    """bench_inference's random HMM2 (one full Gaussian per state) and data, as a float32
    hmm2torch model whose every parameter requires a gradient."""
    import hmm2torch
    from hmm2torch.bench.models import random_hmm2, sample

    bm = random_hmm2(n, d, structure, seed=seed)
    x, lengths, _ = sample(bm, batch, t_len, seed=seed + 1)
    f32 = dict(dtype=torch.float32)
    em = hmm2torch.GaussianMixture.from_params(
        torch.ones(n, 1, **f32), torch.tensor(bm.means[:, None], **f32), torch.tensor(bm.covs[:, None], **f32)
    )
    hm = hmm2torch.HMM2.from_params(
        torch.tensor(bm.start, **f32), torch.tensor(bm.trans1, **f32), torch.tensor(bm.trans2, **f32), em, end="free"
    )
    assert all(p.requires_grad for p in hm.parameters())
    return bm, hm, torch.tensor(x), torch.tensor(lengths)


def _dynamax_value_and_grad(bm, x: np.ndarray):
    """jax.jit(jax.value_and_grad) of the summed hmm_filter marginal log-likelihood on the pair
    expansion, densities (N full Gaussians gathered to the expanded states) inside the jitted
    function, gradients in the initial and transition probabilities, means and precision
    factors; None (with the reason) without jax / dynamax."""
    try:
        import jax
        import jax.numpy as jnp
        from dynamax.hidden_markov_model.inference import hmm_filter
    except Exception as exc:  # noqa: BLE001 - an optional peer: say why the column is empty
        return None, f"{type(exc).__name__}: {exc}"
    from hmm2torch.bench.peers import _precision_factor, expand_model
    from hmm2torch.constants import LOG_2PI

    exp = expand_model(bm)
    u, _ = _precision_factor(bm.means, bm.covs)
    f32 = jnp.float32
    theta = {
        "init": jnp.asarray(exp.startprob, dtype=f32),
        "trans": jnp.asarray(exp.transmat, dtype=f32),
        "means": jnp.asarray(bm.means, dtype=f32),
        "u": jnp.asarray(u, dtype=f32),
    }
    emit = jnp.asarray(exp.emit)
    D = bm.dim

    def loss(theta, X):
        mu, uu = theta["means"], theta["u"]
        const = jnp.sum(jnp.log(jnp.abs(jnp.diagonal(uu, axis1=-2, axis2=-1))), -1) - 0.5 * D * LOG_2PI

        def one(xs):  # (T, D) -> marginal log-likelihood
            y = jnp.einsum("td,nde->tne", xs, uu) - jnp.einsum("nd,nde->ne", mu, uu)
            ll = const - 0.5 * jnp.sum(y * y, axis=-1)
            return hmm_filter(theta["init"], theta["trans"], ll[:, emit]).marginal_loglik

        return jnp.sum(jax.vmap(one)(X))

    step = jax.jit(jax.value_and_grad(loss))
    X = jax.device_put(jnp.asarray(x, dtype=f32))

    def run():
        value, grads = step(theta, X)
        jax.block_until_ready(grads)
        return float(value)

    return run, None


def _interleaved_medians(fns: dict, repeats: dict) -> dict:
    """One warm-up call each, then round-robin timed calls; median seconds per name."""
    for fn in fns.values():
        fn()
    times = {k: [] for k in fns}
    for r in range(max(repeats.values())):
        for k, fn in fns.items():
            if r < repeats[k]:
                t0 = time.perf_counter()
                fn()
                times[k].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in times.items()}


def gradient_case(n, d, structure, t_len, batch, repeats: int, old_repeats: int) -> dict:
    from hmm2torch import inference

    bm, hm, x, lengths = _bench_case(n, d, structure, t_len, batch)

    def forward():
        with torch.no_grad():
            return hm.log_likelihood(x, lengths)

    def e_step():
        with torch.no_grad():
            return hm.expected_counts(x, lengths)

    def step(backend="auto"):
        hm.zero_grad(set_to_none=True)
        hm.log_likelihood(x, lengths, backend=backend).sum().backward()

    with torch.no_grad():
        log_obs = hm.emission.log_prob(x)
        params = hm.log_params()
    g_obs = torch.ones_like(log_obs)

    def densities_fwd():
        with torch.no_grad():
            return hm.emission.log_prob(x)

    def densities_fwd_bwd():
        hm.zero_grad(set_to_none=True)
        hm.emission.log_prob(x).backward(g_obs)

    def kernel():
        return inference.sequence_counts(params, log_obs, lengths)

    fns = {
        "forward": forward,
        "e_step": e_step,
        "step": step,
        "old_step": lambda: step("torch"),
        "densities_fwd": densities_fwd,
        "densities_fwd_bwd": densities_fwd_bwd,
        "kernel": kernel,
    }
    rep = {k: repeats for k in fns}
    rep["old_step"] = old_repeats
    dyn, why = _dynamax_value_and_grad(bm, x.numpy())
    if dyn is not None:
        fns["dynamax"] = dyn
        rep["dynamax"] = repeats
    med = _interleaved_medians(fns, rep)
    med["dynamax_note"] = why
    med["frames"] = int(lengths.sum())
    return med


def gradient_memory_case(t_len: int, batch: int = 16, n: int = 10, d: int = 4) -> dict:
    """One gradient step (forward + backward of the summed log-likelihood, every parameter) on
    an ergodic N-state model: seconds, peak RSS above the data, and the bytes autograd saved
    for the backward (all nodes, and the HMM2 node alone)."""
    _, hm, x, lengths = _bench_case(n, d, "ergodic", t_len, batch)
    _, hw, xw, lw = _bench_case(n, d, "ergodic", 50, batch)
    hw.log_likelihood(xw, lw).sum().backward()  # JIT warm-up
    saved = {}

    def pack(t):
        saved[(t.data_ptr(), t.dtype, tuple(t.shape))] = t.numel() * t.element_size()
        return t

    base = _rss_mb()
    reset = _reset_peak()  # the warm-up's peak (JIT compilation) must not count
    t0 = time.perf_counter()
    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        ll = hm.log_likelihood(x, lengths)
    node_saved = sum(t.numel() * t.element_size() for t in ll.grad_fn.saved_tensors)
    ll.sum().backward()
    dt = time.perf_counter() - t0
    return {
        "seconds": dt,
        "peak_mb": (_hwm_mb() if reset else _peak_mb()) - base,
        "saved_mb": sum(saved.values()) / 2**20,
        "node_saved_mb": node_saved / 2**20,
        "frames": int(lengths.sum()),
    }


def gradient(args) -> list[str]:
    rows = [
        f"# gradient step (forward + backward of the summed log-likelihood, float32, full Gaussians, "
        f"every parameter requiring a gradient), medians of {args.repeat * 2} interleaved calls "
        f"({min(args.repeat, 3)} for the autograd-through-recursion step), torch threads "
        f"{torch.get_num_threads()}, load {os.getloadavg()[0]:.1f}",
        "| case | forward ms | E-step ms | step ms | step / forward | step / (forward + E-step) "
        "| autograd-recursion step ms (x step) | dynamax value_and_grad ms | step rate vs dynamax "
        "| densities fwd / fwd+bwd ms | fused forward-backward ms |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    notes = set()
    cases = [(size, st) for size in GRADIENT_SIZES for st in GRADIENT_STRUCTURES]
    if args.quick:
        cases = [((n, d, t, max(8, b // 8)), st) for (n, d, t, b), st in cases]
    for (n, d, t_len, batch), st in cases:
        r = gradient_case(n, d, st, t_len, batch, repeats=args.repeat * 2, old_repeats=min(args.repeat, 3))
        ms = {k: 1e3 * v for k, v in r.items() if isinstance(v, float)}
        dyn = ms.get("dynamax")
        if r["dynamax_note"]:
            notes.add(r["dynamax_note"])
        rows.append(
            f"| N{n} D{d} T{t_len} B{batch} {st} | {ms['forward']:.1f} | {ms['e_step']:.1f} | {ms['step']:.1f} | "
            f"{ms['step'] / ms['forward']:.2f}x | {ms['step'] / (ms['forward'] + ms['e_step']):.2f}x | "
            f"{ms['old_step']:.0f} ({ms['old_step'] / ms['step']:.1f}x) | "
            + (f"{dyn:.1f} | {dyn / ms['step']:.2f}x" if dyn else "n/a | n/a")
            + f" | {ms['densities_fwd']:.1f} / {ms['densities_fwd_bwd']:.1f} | {ms['kernel']:.1f} |"
        )
        print(rows[-1], flush=True)
    rows += [f"dynamax column skipped: {why}" for why in sorted(notes)]
    rows += [
        "",
        f"# memory of one gradient step, ergodic N=10, D=4, B=16, one process per case, load {os.getloadavg()[0]:.1f}",
        "| T | frames | s / step | peak MB above data | saved for backward MB (all nodes) | of which the HMM2 node MB |",
        "| ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for t_len in (2_500, 5_000, 10_000):
        m = _in_subprocess("gradient_memory_case", t_len=t_len)
        rows.append(
            f"| {t_len} | {m['frames']} | {m['seconds']:.2f} | {m['peak_mb']:.1f} | {m['saved_mb']:.2f} | "
            f"{m['node_saved_mb']:.2f} |"
        )
        print(rows[-1], flush=True)
    return rows


# ------------------------------------------------------------------------------ MMI epoch
def _indoor_tracks(cache_dir: str, overrides: list[str]):
    """The indoor experiment's data and EM-trained place models (cached in ``cache_dir``)."""
    import tempfile
    from pathlib import Path

    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf, open_dict

    from hmm2torch.experiments import CONFIG_DIR
    from hmm2torch.experiments.recognize.cache import Cache
    from hmm2torch.experiments.recognize.data import prepare_data
    from hmm2torch.experiments.config import to_recognize_config
    from hmm2torch.experiments.recognize.train import TrainContext, train_place_models
    from hmm2torch.experiments.train import register_configs

    register_configs()
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        node = compose(
            "recognize",
            overrides=["experiment=indoor", "logger=none", "callbacks=none", f"cache_dir={cache_dir}", *overrides],
        )
    out = tempfile.mkdtemp(prefix="bench_mmi_")
    with open_dict(node):
        node.output_dir = out
    OmegaConf.resolve(node)
    cfg = to_recognize_config(node)
    torch.manual_seed(cfg.seed)
    cache = Cache(Path(cache_dir).resolve())
    cache.code = "bench_mmi"  # timing only: the cached models serve whatever the code (delete the folder to retrain)
    data = prepare_data(cfg, cache)
    models = train_place_models(cfg, data, cache, TrainContext(out, progress_bar=False))
    return cfg, data, models


def mmi_case(cfg, data, tm, track: str, repeats: int) -> dict:
    """Seconds of one embedded EM pass and of one MMI epoch on ``track`` (medians of
    interleaved calls, each from a fresh copy of the EM-trained models), and a breakdown of one
    mini-batch of the epoch."""
    import copy

    from hmm2torch.recognition.discriminative import (
        composite_log_obs,
        composite_log_params,
        member_flat_log_params,
        member_log_obs,
    )
    from hmm2torch.recognition.discriminative_lightning import DiscriminativeConfig, DiscriminativeModule, make_runs
    from hmm2torch.recognition.embedded import _variance_floor, embedded_iteration, label_sequence
    from hmm2torch.training.em import EMConfig

    feats = data.features[track]
    items = [(feats.frames[r.run_id], feats.prepared[r.run_id].tracks[track]) for r in data.train_runs]
    runs_xy = [(x, label_sequence(segs)) for x, segs in items]
    em_cfg = EMConfig(normalization=cfg.em.normalization, variance_floor=float(cfg.em.variance_floor))
    floor = _variance_floor(runs_xy, em_cfg)
    dcfg = DiscriminativeConfig(**{**vars(cfg.recognition.discriminative), "enabled": True})
    if dcfg.objective == "mmi" and dcfg.boost == 0:
        dcfg.objective, dcfg.boost = "bmmi", 0.5
    names = list(tm.models)
    runs = make_runs([(x, label_sequence(segs), segs) for x, segs in items], names)

    def em_pass():
        models = copy.deepcopy(tm.models)
        embedded_iteration(models, runs_xy, em_cfg, floor, 0)

    def module():
        return DiscriminativeModule(copy.deepcopy(tm.models), tm.grammar, runs, [], dcfg)

    def mmi_epoch(mod=None):
        mod = mod or module()
        opt = mod.configure_optimizers()
        for start in range(0, len(runs), dcfg.batch_runs):
            terms = mod.objective.terms(mod.models_by_name(), runs[start : start + dcfg.batch_runs], mod.boost)
            loss = -mod._objective(terms) / terms.n_frames.sum()
            opt.zero_grad()
            loss.backward()
            opt.step()
            mod._project()

    t0 = time.perf_counter()
    mod = module()
    setup = time.perf_counter() - t0
    # warm-up (JIT compilation) on two runs, then interleaved full passes
    small = runs_xy[:2]
    embedded_iteration(copy.deepcopy(tm.models), small, em_cfg, floor, 0)
    warm = DiscriminativeModule(copy.deepcopy(tm.models), tm.grammar, runs[:2], [], dcfg)
    terms = warm.objective.terms(warm.models_by_name(), runs[:2], warm.boost)
    (-warm._objective(terms)).backward()
    times = {"em": [], "mmi": []}
    for _ in range(repeats):
        for name, fn in (("em", em_pass), ("mmi", lambda: mmi_epoch(mod))):
            t = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t)
    med = {k: statistics.median(v) for k, v in times.items()}
    med["setup"] = setup
    # one mini-batch, part by part
    models = mod.models_by_name()
    obj = mod.objective
    batch = runs[: dcfg.batch_runs]

    def parts():
        out = {}
        t = time.perf_counter()
        flat = member_flat_log_params(models, obj.layout)
        dm = obj.denominator
        den_p = composite_log_params(dm, flat)
        out["log-params"] = time.perf_counter() - t
        lengths = torch.tensor([int(r.x.shape[0]) for r in batch])
        x = torch.zeros(len(batch), int(lengths.max()), batch[0].x.shape[-1])
        for b, r in enumerate(batch):
            x[b, : r.x.shape[0]] = r.x
        t = time.perf_counter()
        obs = member_log_obs(models, obj.layout, x)
        out["densities"] = time.perf_counter() - t
        from hmm2torch.inference import log_likelihood

        t = time.perf_counter()
        den = log_likelihood(den_p, composite_log_obs(dm, obs), lengths)
        out["denominator"] = time.perf_counter() - t
        t = time.perf_counter()
        nums = []
        for b, r in enumerate(batch):
            cm = obj.numerator_map(models, r.labels)
            nums.append(
                log_likelihood(
                    composite_log_params(cm, flat),
                    composite_log_obs(cm, obs[b : b + 1, : r.x.shape[0]]),
                    lengths[b : b + 1],
                )
            )
        out["numerators"] = time.perf_counter() - t
        t = time.perf_counter()
        (torch.cat(nums).sum() - den.sum()).backward()
        out["backward"] = time.perf_counter() - t
        for p in mod.parameters():
            p.grad = None
        return out

    tot = {}
    for _ in range(3):
        for k, v in parts().items():
            tot.setdefault(k, []).append(v)
    med["parts"] = {k: statistics.median(v) for k, v in tot.items()}
    med["runs"] = len(runs)
    med["frames"] = int(sum(r.x.shape[0] for r in runs))
    med["batch_runs"] = dcfg.batch_runs
    med["den_states"] = obj.denominator.n_states
    return med


def mmi(args) -> list[str]:
    cfg, data, models = _indoor_tracks(args.cache_dir, list(args.override))
    rows = [
        f"# one MMI epoch (bMMI, every parameter, Adam) vs one embedded EM pass over the indoor training runs, "
        f"medians of {args.repeat} interleaved calls, overrides {list(args.override)}, torch threads {torch.get_num_threads()}, "
        f"load {os.getloadavg()[0]:.1f}",
        "| track | runs | frames | denominator states | EM pass s | MMI epoch s | MMI / EM | MMI setup s (networks, "
        "once per fit) | one mini-batch: log-params / densities / denominator / numerators / backward ms |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |",
    ]
    for track, tm in models.tracks.items():
        r = mmi_case(cfg, data, tm, track, args.repeat)
        p = " / ".join(f"{1e3 * v:.0f}" for v in r["parts"].values())
        rows.append(
            f"| {track} | {r['runs']} | {r['frames']} | {r['den_states']} | {r['em']:.2f} | {r['mmi']:.2f} | "
            f"{r['mmi'] / r['em']:.2f}x | {r['setup']:.2f} | {p} (batch of {r['batch_runs']}) |"
        )
        print(rows[-1], flush=True)
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--models", type=int, default=10)
    ap.add_argument("--states", type=int, default=5)
    ap.add_argument("--dim", type=int, default=16)
    ap.add_argument("--mix", type=int, default=2)
    ap.add_argument("--frames", type=int, default=50_000, help="total over all models")
    ap.add_argument("--seq-len", type=int, default=100)
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    ap.add_argument("--quick", action="store_true", help="smaller scaling cases")
    ap.add_argument(
        "--only", choices=("hmmlearn", "hmmlearn-parts", "em", "dynamax", "scaling", "gradient", "mmi"), default=None
    )
    ap.add_argument("--cache-dir", default="outputs/bench_mmi_cache", help="--only mmi: the EM-trained models")
    ap.add_argument(
        "--override", action="append", default=[], help="--only mmi: a recognition config override (e.g. em.n_iter=2)"
    )
    args = ap.parse_args()
    sections = {
        "hmmlearn": em_vs_hmmlearn,
        "hmmlearn-parts": em_kernel_breakdown,
        "em": em_breakdown,
        "dynamax": em_vs_dynamax,
        "scaling": scaling,
        "gradient": gradient,
        "mmi": mmi,
    }
    for name, fn in sections.items():
        if args.only == name or (args.only is None and name not in ("mmi", "hmmlearn-parts")):
            print("\n".join(fn(args)), flush=True)
            print()


if __name__ == "__main__":
    main()
