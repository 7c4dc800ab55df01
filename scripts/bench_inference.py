#!/usr/bin/env python
"""Inference benchmark: hmm2torch against first-order HMM peers on the pair expansion.

For each case (N states, D dims, T frames, B sequences) x structure (left-right, ergodic)
it measures (sequences x frames) per second of the forward (log-likelihood), posteriors
(forward-backward) and Viterbi, all in float32 on the same random HMM2 and data:

* hmm2torch through its public API (``HMM2.from_params`` ... ``log_likelihood``,
  ``posteriors``, ``viterbi`` under ``torch.no_grad()``), default backend plus the
  numba / torch backends and the log-space / scaled forward where available;
* plain per-time-step torch baselines on the HMM2 itself (logsumexp over a (B,N,N,N)
  tensor per step; the scaled einsum; a max-plus Viterbi);
* peers on the pair-expanded first-order equivalent restricted to the reachable pairs:
  hmmlearn GaussianHMM (``log`` and ``scaling``), pomegranate 1.x DenseHMM, dynamax
  (jit + vmap). All peers evaluate the N Gaussians once per frame and gather them.

Every measurement is the median of ``--repeats`` timed calls after one warm-up call
(which also absorbs numba / jax compilation). Achieved GFLOP/s count useful work only
(see ``flops_per_frame``) and are set against a 2048 x 2048 float32 ``torch.mm`` measured
in the same run. The tables are printed and written as markdown to ``--out``. With
``--breakdown``, every case and operation that misses its target (and every E-step above 1.5x
the forward) gets the times of hmm2torch's stages (``hmm2torch.bench.breakdown``: checks,
log-parameters, densities, tables, the lane kernel with its layout and, for the
forward-backward, its forward half, the exact recompute, the outputs), the best peer's call and
dynamax's densities and scan alone, timed interleaved, and a line saying what the target asks.

    python scripts/bench_inference.py                 # full run (~10 min on 2 cores)
    python scripts/bench_inference.py --quick         # smoke check
    python scripts/bench_inference.py --breakdown     # + per-stage times of each missed target
    python scripts/bench_inference.py --cases N3 --skip-peers --device cuda
"""

from __future__ import annotations

import argparse
import datetime
import inspect
import math
import os
import platform
import statistics
import sys
import time
import traceback
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from hmm2torch.bench.models import BenchModel, random_hmm2, sample  # noqa: E402
from hmm2torch.bench.peers import (
    PEERS,
    PairExpansion,
    _precision_factor,  # noqa: E402
    expand_model,
    peer_available,
    reference_log_likelihoods,
)

SIZES = [  # (N, D, T, B)
    (5, 8, 200, 256),
    (10, 16, 500, 64),
    (3, 2, 1000, 512),
]
STRUCTURES = ("left_right", "ergodic")
OPS = ("forward", "posteriors", "viterbi")


# ----------------------------------------------------------------------------- timing


def _sync(device: str):
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def measure(fn, repeats: int, device: str = "cpu"):
    """Median wall time of ``fn()`` over ``repeats`` calls after one warm-up call."""
    out = fn()
    _sync(device)
    times = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        out = fn()
        _sync(device)
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def _loadavg() -> float:
    try:
        return os.getloadavg()[0]
    except OSError:  # pragma: no cover
        return float("nan")


def matmul_gflops(device: str, n: int = 2048, repeats: int = 5) -> float:
    a = torch.randn(n, n, device=device)
    b = torch.randn(n, n, device=device)
    t, _ = measure(lambda: torch.mm(a, b), repeats, device)
    return 2.0 * n**3 / t / 1e9


# ----------------------------------------------------------------------------- flops


def flops_per_frame(op: str, n_trans: int, n_states: int, dim: int) -> float:
    """Useful flops per frame: 2 per allowed transition (multiply/add or add/max) and
    ``2 D^2 N`` for the full-Gaussian emissions; posteriors count two sweeps."""
    emission = 2.0 * dim * dim * n_states
    sweeps = 2 if op == "posteriors" else 1
    return sweeps * 2.0 * n_trans + emission


# ----------------------------------------------------------------------------- baselines


class TorchBaseline:
    """Plain per-time-step torch HMM2 recursions on dense (B, N, N, N) tensors."""

    def __init__(self, model: BenchModel, x: np.ndarray, lengths: np.ndarray, device: str):
        f32 = dict(dtype=torch.float32, device=device)
        with np.errstate(divide="ignore"):
            self.ls = torch.tensor(np.log(model.start), **f32)
            self.l1 = torch.tensor(np.log(model.trans1), **f32)
            self.l2 = torch.tensor(np.log(model.trans2), **f32)
        self.p0 = torch.tensor(model.start, **f32)
        self.p1 = torch.tensor(model.trans1, **f32)
        self.p2 = torch.tensor(model.trans2, **f32)
        u, const = _precision_factor(model.means, model.covs)
        self.u = torch.tensor(u, **f32)
        self.mu_u = torch.tensor(np.einsum("nd,nde->ne", model.means, u), **f32)
        self.const = torch.tensor(const, **f32)
        self.x = torch.tensor(x, **f32)
        self.lengths = torch.tensor(lengths, dtype=torch.long, device=device)
        self.equal = bool(np.all(lengths == x.shape[1]))
        self.device = device

    def emission(self) -> torch.Tensor:
        y = torch.einsum("btd,nde->btne", self.x, self.u) - self.mu_u
        return self.const - 0.5 * (y * y).sum(-1)  # (B, T, N)

    def forward_log(self) -> torch.Tensor:
        lo = self.emission()
        B, T, N = lo.shape
        a1 = self.ls + lo[:, 0]
        ll1 = torch.logsumexp(a1, -1)
        if T == 1:
            return ll1
        alpha = a1[:, :, None] + self.l1 + lo[:, 1, None, :]
        lens = self.lengths
        for t in range(2, T):
            new = torch.logsumexp(alpha.unsqueeze(-1) + self.l2, dim=1) + lo[:, t, None, :]
            alpha = new if self.equal else torch.where((t < lens)[:, None, None], new, alpha)
        ll = torch.logsumexp(alpha.flatten(1), -1)
        return ll if self.equal else torch.where(lens == 1, ll1, ll)

    def forward_scaled(self) -> torch.Tensor:
        lo = self.emission()
        B, T, N = lo.shape
        m = lo.amax(-1, keepdim=True)
        ob = torch.exp(lo - m)
        valid = torch.arange(T, device=lo.device)[None] < self.lengths[:, None]
        logc = (m[..., 0] * valid).sum(-1)
        a = self.p0 * ob[:, 0]
        s = a.sum(-1)
        logc = logc + torch.log(s)
        if T == 1:
            return logc
        alpha = (a / s[:, None])[:, :, None] * self.p1 * ob[:, 1, None, :]
        for t in range(2, T + 1):
            # normalise the chart of frame t-1, then step to frame t
            s = alpha.sum((1, 2))
            ok = valid[:, t - 1]
            logc = logc + torch.where(ok, torch.log(s), torch.zeros_like(s))
            alpha = alpha / s[:, None, None]
            if t == T:
                break
            new = torch.einsum("bij,ijk->bjk", alpha, self.p2) * ob[:, t, None, :]
            alpha = new if self.equal else torch.where(valid[:, t, None, None], new, alpha)
        return logc

    def viterbi(self) -> torch.Tensor:
        if not self.equal:
            raise NotImplementedError("baseline Viterbi needs equal lengths")
        lo = self.emission()
        B, T, N = lo.shape
        d1 = self.ls + lo[:, 0]
        if T == 1:
            return d1.argmax(-1)[:, None]
        delta = d1[:, :, None] + self.l1 + lo[:, 1, None, :]
        backs = []
        for t in range(2, T):
            v, arg = (delta.unsqueeze(-1) + self.l2).max(dim=1)  # over i -> (B, j, k)
            delta = v + lo[:, t, None, :]
            backs.append(arg)
        flat = delta.flatten(1).argmax(-1)
        j, k = flat // N, flat % N
        states = torch.empty(B, T, dtype=torch.long, device=lo.device)
        states[:, T - 1], states[:, T - 2] = k, j
        ar = torch.arange(B, device=lo.device)
        for t in range(T - 1, 1, -1):
            i = backs[t - 2][ar, j, k]
            states[:, t - 2] = i
            j, k = i, j
        return states


# ----------------------------------------------------------------------------- hmm2torch


class Hmm2torchRunner:
    """hmm2torch through its public model API, with optional backend / method options.

    Options that the API at hand does not take are reported as n/a (with the reason).
    """

    def __init__(self, model: BenchModel, x: np.ndarray, lengths: np.ndarray, device: str):
        import hmm2torch

        f32 = dict(dtype=torch.float32)
        n = model.n_states
        em = hmm2torch.GaussianMixture.from_params(
            torch.ones(n, 1, **f32), torch.tensor(model.means[:, None], **f32), torch.tensor(model.covs[:, None], **f32)
        )
        hm = hmm2torch.HMM2.from_params(
            torch.tensor(model.start, **f32),
            torch.tensor(model.trans1, **f32),
            torch.tensor(model.trans2, **f32),
            em,
            end="free",
        )
        self.model = hm.to(device)
        self.model.eval()
        self.x = torch.tensor(x, **f32).to(device)
        self.lengths = torch.tensor(lengths, dtype=torch.long).to(device)

    def _call(self, name: str, **opts):
        fn = getattr(self.model, name)
        try:
            sig = inspect.signature(fn)
            params = sig.parameters
            var_kw = any(p.kind is p.VAR_KEYWORD for p in params.values())
        except (TypeError, ValueError):
            params, var_kw = {}, True
        for k in opts:
            if k not in params and not var_kw:
                raise NotImplementedError(f"{name}() takes no {k}=")
        with torch.no_grad():
            return fn(self.x, self.lengths, **opts)

    def op(self, op: str, **opts):
        if op == "forward":
            return lambda: self._call("log_likelihood", **opts)
        if op == "posteriors":
            opts = {k: v for k, v in opts.items() if k != "method"}
            return lambda: self._call("posteriors", **opts)
        if op == "viterbi":
            opts = {k: v for k, v in opts.items() if k != "method"}
            return lambda: self._call("viterbi", **opts)
        raise ValueError(op)


def hmm2torch_variants(device: str):
    """(label, options per op, ops) of the hmm2torch rows."""
    if device.startswith("cuda"):
        return [("hmm2torch [cuda]", {}, OPS)]
    return [
        ("hmm2torch (default)", {}, OPS),
        ("hmm2torch numba log", {"backend": "numba", "method": "log"}, OPS),
        ("hmm2torch numba scaled", {"backend": "numba", "method": "scaled"}, ("forward",)),
        ("hmm2torch torch log", {"backend": "torch", "method": "log"}, OPS),
        ("hmm2torch torch scaled", {"backend": "torch", "method": "scaled"}, ("forward",)),
    ]


def hmm2torch_import_error():
    try:
        import hmm2torch

        hmm2torch.HMM2, hmm2torch.GaussianMixture  # noqa: B018
    except Exception as e:  # the core may not be there yet
        return f"{type(e).__name__}: {e}"
    return None


# ----------------------------------------------------------------------------- results


class Row:
    def __init__(self, label: str, kind: str, n_trans: int, subset: int | None = None):
        self.label, self.kind, self.n_trans, self.subset = label, kind, n_trans, subset
        self.rate = {}  # op -> frames/s or None
        self.note = {}  # op -> reason for n/a
        self.check = ""


def fmt_rate(r):
    if r is None:
        return "n/a"
    for unit, s in (("G", 1e9), ("M", 1e6), ("k", 1e3)):
        if r >= s:
            return f"{r / s:.3g}{unit}"
    return f"{r:.3g}"


def fmt_x(r):
    return "n/a" if r is None or not math.isfinite(r) else f"{r:.2f}x"


def _ll_array(out):
    """Per-sequence log-likelihoods from a forward result (tensor / array / NamedTuple)."""
    if out is None:
        return None
    if hasattr(out, "log_lik"):
        out = out.log_lik
    if isinstance(out, torch.Tensor):
        out = out.detach().cpu().double().numpy()
    return np.asarray(out, dtype=np.float64).reshape(-1)


def _states_array(out):
    if out is None:
        return None
    if hasattr(out, "states"):
        out = out.states
    if isinstance(out, torch.Tensor):
        out = out.detach().cpu().numpy()
    return np.asarray(out)


# ----------------------------------------------------------------------------- one case


class Task:
    """One timed operation: ``fn`` is called once to warm up, then once per round."""

    def __init__(self, row: Row, op: str, fn, frames: int, device: str = "cpu", after=None):
        self.row, self.op, self.fn, self.frames, self.device = row, op, fn, frames, device
        self.after = after  # called with the warm-up output (checks)
        self.times = []
        self.ok = False

    def warm_up(self):
        try:
            t0 = time.perf_counter()
            out = self.fn()
            _sync(self.device)
            self.warm_s = time.perf_counter() - t0
            self.ok = True
        except Exception as e:
            self.row.rate[self.op] = None
            msg = str(e).strip().splitlines()[0] if str(e).strip() else ""
            self.row.note[self.op] = f"{type(e).__name__}: {msg}"[:160]
            return
        if self.after is not None:
            try:
                self.after(out)
            except Exception as e:  # a failed check must not hide the timing
                self.row.check += f" check failed: {type(e).__name__}"

    def time_once(self, budget_s: float = float("inf")):
        """Time one call, unless this task already used ``budget_s`` (keeps >= 1 call)."""
        if not self.ok or (self.times and sum(self.times) >= budget_s):
            return
        t0 = time.perf_counter()
        self.fn()
        _sync(self.device)
        self.times.append(time.perf_counter() - t0)

    def finish(self, stat: str):
        if self.ok and self.times:
            t = min(self.times) if stat == "min" else statistics.median(self.times)
            self.row.rate[self.op] = self.frames / t


def run_case(size, structure, args, log):
    n, d, t_len, batch = size
    if args.quick:
        batch = max(8, batch // 8)
    repeats = 1 if args.quick else args.repeats
    model = random_hmm2(n, d, structure, seed=args.seed)
    x, lengths, _ = sample(model, batch, t_len, seed=args.seed + 1, mixed_lengths=args.mixed_lengths)
    exp: PairExpansion = expand_model(model)
    n_tri = model.n_triples()
    frames = int(lengths.sum())
    name = f"N{n}_D{d}_T{t_len}_B{batch}_{structure}"
    info = dict(
        name=name,
        n=n,
        d=d,
        t=t_len,
        b=batch,
        structure=structure,
        n_triples=n_tri,
        s=exp.n_states,
        nnz=exp.nnz,
        rows=[],
    )
    log(f"\n=== {name}: triples={n_tri}, expanded states={exp.n_states}, nnz={exp.nnz}")
    t_case = time.perf_counter()
    load0 = _loadavg()

    # float64 reference on the first few sequences (checks only)
    n_ref = min(4, batch)
    ref = reference_log_likelihoods(model, x[:n_ref], lengths[:n_ref], exp)
    base = {}  # CPU torch baseline outputs, filled by the first tasks' warm-ups

    def check_ll(row, n_seq):
        def after(out):
            ll = _ll_array(out)
            if ll.size == 1 and n_seq > 1:  # a total over n_seq sequences (hmmlearn)
                if "ll" in base:
                    row.check = f"Δll/seq {abs(ll[0] - base['ll'][:n_seq].sum()) / n_seq:.1e}" + row.check
                return
            row.check = f"Δll {np.max(np.abs(ll[:n_ref] - ref)):.1e}" + row.check

        return after

    def check_vit(row, n_seq, to_hmm2=None):
        def after(out):
            st = _states_array(out)
            if "states" not in base:
                return
            st = st.reshape(n_seq, -1) if st.ndim == 1 else st[:n_seq]
            if to_hmm2 is not None:
                st = to_hmm2(st)
            agree = float(np.mean(st[:, :t_len] == base["states"][:n_seq]))
            row.check += f"; vit {100 * agree:.1f}%"

        return after

    def keep(key, then=None):
        def after(out):
            base[key] = _ll_array(out) if key == "ll" else _states_array(out)
            if then is not None:
                then(out)

        return after

    devices = ["cpu"]
    if args.device.startswith("cuda"):
        if torch.cuda.is_available():
            devices.append(args.device)
        else:
            log("  (cuda requested but not available: GPU rows omitted)")

    tasks = []
    keepalive = []

    # --- torch baselines (HMM2 directly)
    for dev in devices:
        tag = "" if dev == "cpu" else f" [{dev}]"
        bl = TorchBaseline(model, x, lengths, dev)
        keepalive.append(bl)
        row = Row(f"torch per-step logsumexp{tag}", "baseline", n_tri)
        row.rate["posteriors"], row.note["posteriors"] = None, "not implemented (baseline)"
        info["rows"].append(row)
        cl, cv = check_ll(row, batch), check_vit(row, batch)
        tasks.append(Task(row, "forward", bl.forward_log, frames, dev, keep("ll", cl) if dev == "cpu" else cl))
        tasks.append(Task(row, "viterbi", bl.viterbi, frames, dev, keep("states", cv) if dev == "cpu" else cv))
        row = Row(f"torch per-step einsum scaled{tag}", "baseline", n_tri)
        row.rate["posteriors"] = row.rate["viterbi"] = None
        info["rows"].append(row)
        tasks.append(Task(row, "forward", bl.forward_scaled, frames, dev, check_ll(row, batch)))

    # --- hmm2torch
    err = hmm2torch_import_error()
    if err is not None or args.skip_hmm2torch:
        row = Row("hmm2torch", "hmm2torch", n_tri)
        for op in OPS:
            row.rate[op], row.note[op] = None, err or "skipped"
        info["rows"].append(row)
        log(f"  hmm2torch n/a: {err or 'skipped'}")
    else:
        for dev in devices:
            try:
                runner = Hmm2torchRunner(model, x, lengths, dev)
                keepalive.append(runner)
                if dev == "cpu":
                    info["runner"] = runner
            except Exception as e:
                row = Row("hmm2torch" + ("" if dev == "cpu" else f" [{dev}]"), "hmm2torch", n_tri)
                for op in OPS:
                    row.rate[op] = None
                    row.note[op] = f"from_params failed: {type(e).__name__}: {e}"[:160]
                info["rows"].append(row)
                log(f"  hmm2torch setup failed: {e!r}")
                if args.verbose:
                    traceback.print_exc()
                continue
            for label, opts, ops in hmm2torch_variants(dev):
                row = Row(label, "hmm2torch", n_tri)
                info["rows"].append(row)
                for op in OPS:
                    if op not in ops:
                        row.rate[op] = None
                        continue
                    after = (
                        check_ll(row, batch) if op == "forward" else check_vit(row, batch) if op == "viterbi" else None
                    )
                    tasks.append(Task(row, op, runner.op(op, **opts), frames, dev, after))

    # --- peers (CPU, on the pair expansion)
    if not args.skip_peers:
        for key, make in PEERS.items():
            if args.peers and key not in args.peers:
                continue
            why = peer_available(key)
            peer = make()
            n_seq = batch
            if not peer.batched:
                n_seq = min(batch, args.peer_subset if not args.quick else min(8, batch))
            row = Row(peer.name, "peer", exp.nnz, subset=n_seq if n_seq < batch else None)
            info["rows"].append(row)
            if why is not None:
                for op in OPS:
                    row.rate[op], row.note[op] = None, f"not installed ({why})"[:160]
                log(f"  {peer.name}: n/a ({why})")
                continue
            try:
                peer.prepare(model, exp, x[:n_seq], lengths[:n_seq])
            except Exception as e:
                for op in OPS:
                    row.rate[op], row.note[op] = None, f"{type(e).__name__}: {e}"[:160]
                log(f"  {peer.name}: prepare failed: {e!r}")
                continue
            keepalive.append(peer)
            pf = int(lengths[:n_seq].sum())
            tasks.append(Task(row, "forward", peer.forward, pf, after=check_ll(row, n_seq)))
            tasks.append(Task(row, "posteriors", peer.posteriors, pf))
            tasks.append(Task(row, "viterbi", peer.viterbi, pf, after=check_vit(row, n_seq, exp.to_hmm2_states)))

    # warm-up (compilation, caches, checks), then round-robin timing so that machine
    # noise spreads over all implementations instead of hitting one of them
    for task in tasks:
        task.warm_up()
    log(f"  warm-up done ({time.perf_counter() - t_case:.0f} s); timing {repeats} round(s)")
    for _ in range(repeats):
        for task in tasks:
            task.time_once(args.task_budget)
    for task in tasks:
        task.finish(args.stat)
    for row in info["rows"]:
        log(
            f"  {row.label:32s} "
            + "  ".join(f"{op}={fmt_rate(row.rate.get(op)):>6s}" for op in OPS)
            + (f"  (on {row.subset} of {batch} sequences)" if row.subset else "")
        )
    short = [f"{t.row.label} {t.op} {len(t.times)}" for t in tasks if t.ok and len(t.times) < repeats]
    if short:
        log("  fewer rounds (task budget): " + ", ".join(short))
    if args.breakdown:
        info["breakdown"] = case_breakdown(
            info, tasks, model, exp, x, lengths, repeats, args.stat, args.breakdown_clock, log
        )
    info.pop("runner", None)
    info["load"] = (load0, _loadavg())
    info["short"] = short
    log(f"  case done in {time.perf_counter() - t_case:.0f} s; load average {load0:.1f} -> {info['load'][1]:.1f}")
    del keepalive
    return info


# ----------------------------------------------------------------------------- report


def case_table(info, peak_cpu, peak_gpu=None):
    n, d = info["n"], info["d"]
    lines = []
    lines.append(f"### N={n} D={d} T={info['t']} B={info['b']}, {info['structure']}")
    lines.append("")
    lines.append(
        f"HMM2 allowed triples K={info['n_triples']}; pair expansion: "
        f"{info['s']} states, nnz={info['nnz']}. Rates in (sequences x frames)/s. "
        f"1-min load average {info['load'][0]:.1f} -> {info['load'][1]:.1f}"
        + (f"; fewer timed rounds (task budget): {', '.join(info['short'])}" if info["short"] else "")
        + "."
    )
    lines.append("")
    short = {"forward": "fwd", "posteriors": "post", "viterbi": "vit"}
    hdr = ["implementation"] + list(OPS) + [f"GFLOP/s {short[op]}" for op in OPS] + ["check"]
    lines.append("| " + " | ".join(hdr) + " |")
    lines.append("|" + "|".join(["---"] + ["---:"] * (2 * len(OPS)) + ["---"]) + "|")
    notes = []
    for row in info["rows"]:
        cells = [row.label + (f" (subset {row.subset})" if row.subset else "")]
        for op in OPS:
            r = row.rate.get(op)
            c = fmt_rate(r)
            if r is None and op in row.note:
                notes.append((row.label, op, row.note[op]))
                c = "n/a*"
            cells.append(c)
        for op in OPS:
            r = row.rate.get(op)
            if r is None:
                cells.append("n/a")
            else:
                g = r * flops_per_frame(op, row.n_trans, n, d) / 1e9
                peak = peak_gpu if "[cuda" in row.label and peak_gpu else peak_cpu
                cells.append(f"{g:.2f} ({100 * g / peak:.2f}%)")
        cells.append(row.check)
        lines.append("| " + " | ".join(cells) + " |")

    def best(kind, op, cuda=False):
        rs = [
            r.rate.get(op)
            for r in info["rows"]
            if r.kind == kind and (("[cuda" in r.label) == cuda) and r.rate.get(op) is not None
        ]
        return max(rs) if rs else None

    def get(label, op):
        for r in info["rows"]:
            if r.label == label:
                return r.rate.get(op)
        return None

    summary = []
    for label in ("hmm2torch (default)", "hmm2torch [cuda]"):
        if any(r.label == label for r in info["rows"]):
            vals = []
            for op in OPS:
                h, p = get(label, op), best("peer", op)
                vals.append(fmt_x(h / p) if h is not None and p else "n/a")
            summary.append(f"| {label} / best peer | " + " | ".join(vals) + " |")
    vals = []
    for op in OPS:
        h, p = best("hmm2torch", op), best("peer", op)
        vals.append(fmt_x(h / p) if h is not None and p else "n/a")
    summary.append("| best hmm2torch (CPU) / best peer | " + " | ".join(vals) + " |")
    vals = []
    for op in OPS:
        h, p = best("hmm2torch", op), best("baseline", op)
        vals.append(fmt_x(h / p) if h is not None and p else "n/a")
    summary.append("| best hmm2torch (CPU) / best torch baseline | " + " | ".join(vals) + " |")
    lines.append("")
    lines.append("| ratio | " + " | ".join(OPS) + " |")
    lines.append("|---|" + "---:|" * len(OPS))
    lines.extend(summary)
    lines.append("")
    # log / scaled ratio of the forward (time(log) / time(scaled))
    ls = []
    for lg, sc in (
        ("hmm2torch numba log", "hmm2torch numba scaled"),
        ("hmm2torch torch log", "hmm2torch torch scaled"),
        ("hmmlearn (log)", "hmmlearn (scaling)"),
        ("torch per-step logsumexp", "torch per-step einsum scaled"),
    ):
        a, b = get(lg, "forward"), get(sc, "forward")
        if a and b:
            ls.append(f"{lg.split(' log')[0].split(' (log')[0]}: {b / a:.2f}")
    if ls:
        lines.append("forward log-space / scaled time ratio: " + "; ".join(ls))
        lines.append("")
    if notes:
        grouped = {}
        for label, op, note in notes:
            grouped.setdefault((label, note), []).append(op)
        lines.append("n/a*: " + "; ".join(f"{label} {'/'.join(ops)}: {note}" for (label, note), ops in grouped.items()))
        lines.append("")
    if info.get("breakdown"):
        lines.append(info["breakdown"])
    return "\n".join(lines)


RATIO_STATES = (5, 10, 20, 40)  # ergodic, B=64, T=200, D=4: posteriors against the forward


def ratio_section(args, log) -> str:
    """Posteriors against the forward on ergodic models of growing N: median times of the
    public calls (densities included) and of their parts (densities, forward recursion,
    forward-backward statistics), all interleaved round-robin."""
    from hmm2torch import inference

    batch, t_len, dim = (8, 50, 4) if args.quick else (64, 200, 4)
    repeats = 1 if args.quick else args.repeats
    lines = [
        f"### Posteriors / forward, ergodic, B={batch} T={t_len} D={dim}",
        "",
        "Median ms per call (densities included unless named); ratios are time / "
        "forward time. E-step = `inference.expected_counts` (the statistics EM uses: "
        "state posteriors and counts summed on the structure, no (B, T, P) array); "
        "parts: densities = `emission.log_prob`, the recursions on precomputed "
        "log-densities.",
        "",
        "| N | triples K | forward | posteriors | E-step | densities | forward rec. | "
        "posteriors rec. | E-step rec. | posteriors / forward | E-step / forward |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    stage_rows, needs = [], []
    for n in RATIO_STATES:
        model = random_hmm2(n, dim, "ergodic", seed=args.seed)
        x, lengths, _ = sample(model, batch, t_len, seed=args.seed + 1)
        runner = Hmm2torchRunner(model, x, lengths, "cpu")
        hm, xt, lt = runner.model, runner.x, runner.lengths
        with torch.no_grad():
            params, lo = hm.log_params(), hm.emission.log_prob(xt)
        fns = {
            "forward": lambda: hm.log_likelihood(xt, lt),
            "posteriors": lambda: hm.posteriors(xt, lt),
            "E-step": lambda: inference.expected_counts(params, hm.emission.log_prob(xt), lt),
            "densities": lambda: hm.emission.log_prob(xt),
            "forward rec.": lambda: inference.forward(params, lo, lt),
            "posteriors rec.": lambda: inference.posteriors(params, lo, lt),
            "E-step rec.": lambda: inference.expected_counts(params, lo, lt),
        }
        times = {k: [] for k in fns}
        with torch.no_grad():
            for f in fns.values():
                f()
            for _ in range(max(1, repeats)):
                for k, f in fns.items():
                    t0 = time.perf_counter()
                    f()
                    times[k].append(time.perf_counter() - t0)
        med = {k: 1e3 * statistics.median(v) for k, v in times.items()}
        cells = [str(n), str(model.n_triples())] + [f"{med[k]:.2f}" for k in fns]
        cells += [f"{med['posteriors'] / med['forward']:.2f}x", f"{med['E-step'] / med['forward']:.2f}x"]
        lines.append("| " + " | ".join(cells) + " |")
        log(f"  ratios N{n}: " + ", ".join(f"{k} {v:.2f} ms" for k, v in med.items()))
        if args.breakdown and med["E-step"] > 1.5 * med["forward"]:
            row, need = estep_breakdown(hm, xt, lt, repeats, args.stat, args.breakdown_clock)
            stage_rows.append(row.replace("| E-step |", f"| {n} |", 1))
            needs.append(f"- N{n}: {need}.")
    if stage_rows:
        lines += [
            "",
            f"Breakdown of the E-step where it exceeds 1.5x the forward, {args.stat} {args.breakdown_clock}-clock ms "
            f"of {max(1, repeats)} "
            f"interleaved rounds (1-min load average {_loadavg():.1f}); stages as in the case "
            "breakdowns (the E-step's lane kernel is the forward-backward; rest = total - the other stages).",
            "",
            "| N | E-step / forward | E-step total | "
            + " | ".join(STAGE_HEADER)
            + " | forward total | forward recursion | E-step recursion / forward recursion |",
            "|---:|---|" + "---:|" * (len(STAGE_HEADER) + 4),
            *stage_rows,
            "",
            *needs,
        ]
    return "\n".join(lines) + "\n"


DENSITY_EXTRA = [(10, 32, 500, 64), (10, 64, 250, 64)]  # (N, D, T, B) of the density table only


def density_section(args, peak_cpu: float, log) -> str:
    """Gaussian log-densities of the benchmark sizes with D >= 8 (the emission's CPU path,
    ``emission.log_prob``), in useful GFLOP/s (2 D^2 per state and frame, as in the tables)
    against the same run's matmul peak."""
    lines = [
        "### Full-covariance densities",
        "",
        "`emission.log_prob` on the case's frames (float32, one component per state), "
        "median of the timed calls; useful flops 2 D^2 N per frame; % of the 2048 x 2048 float32 "
        "matmul timed interleaved with each case's densities (the run's start peak in the header).",
        "",
        "| N | D | frames | ms | GFLOP/s | matmul GFLOP/s | % of matmul peak |",
        "|---:|---:|---:|---:|---:|---:|---:|",
    ]
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    for n, d, t_len, batch in [*SIZES, *DENSITY_EXTRA]:
        if d < 8:
            continue
        if args.quick:
            batch = max(8, batch // 8)
        model = random_hmm2(n, d, "ergodic", seed=args.seed)
        x, lengths, _ = sample(model, batch, t_len, seed=args.seed + 1)
        runner = Hmm2torchRunner(model, x, lengths, "cpu")
        em, xt = runner.model.emission, runner.x
        med = time_interleaved(
            {"densities": lambda: em.log_prob(xt), "matmul": lambda: torch.mm(a, b)}, 1 if args.quick else args.repeats
        )
        t = med["densities"] / 1e3
        frames = batch * t_len
        g = 2.0 * d * d * n * frames / t / 1e9
        peak = 2.0 * 2048**3 / (med["matmul"] / 1e3) / 1e9
        lines.append(f"| {n} | {d} | {frames} | {1e3 * t:.2f} | {g:.1f} | {peak:.1f} | {100 * g / peak:.1f}% |")
        log(f"  densities N{n} D{d}: {1e3 * t:.2f} ms, {g:.1f} GFLOP/s ({100 * g / peak:.1f}% of {peak:.1f})")
    return "\n".join(lines) + "\n"


LONG_RUNS = (10_000, 100_000)  # T of the single-sequence runs (B = 1), N10
LONG_BATCH = (512, 1_000)  # (B, T) of the batched reference


def long_run_section(args, log) -> str:
    """B = 1 long runs against a batch: ns per frame of the forward and posteriors
    recursions (``inference.forward`` / ``inference.posteriors`` on precomputed float32
    log-densities, N = 10, D = 4) at B = 1 and T in LONG_RUNS against B = 512, T = 1,000,
    interleaved round-robin; left-right and ergodic. Then the B = 1 forward's parts
    (``kernels_long.chunked_forward``) and the B = 1 posteriors' parts
    (``kernels_long.chunked_posteriors``)."""
    from hmm2torch import inference

    n, dim = 10, 4
    runs = [(1, t) for t in LONG_RUNS] + [LONG_BATCH]
    if args.quick:
        runs = [(1, 2_000), (32, 500)]
    repeats = 1 if args.quick else args.repeats
    structures = ("left_right", "ergodic")
    models, inputs = {}, {}
    for structure in structures:
        models[structure] = random_hmm2(n, dim, structure, seed=args.seed)
        for b, t_len in runs:
            x, lengths, _ = sample(models[structure], b, t_len, seed=args.seed + 1)
            runner = Hmm2torchRunner(models[structure], x, lengths, "cpu")
            with torch.no_grad():
                inputs[(structure, b, t_len)] = (
                    runner.model.log_params(),
                    runner.model.emission.log_prob(runner.x),
                    runner.lengths,
                )
    fns = {}
    for key, (params, lo, lt) in inputs.items():
        fns[(key, "forward")] = lambda p=params, o=lo, ln=lt: inference.forward(p, o, ln)
        fns[(key, "posteriors")] = lambda p=params, o=lo, ln=lt: inference.posteriors(p, o, ln)
    times = _interleaved(fns, repeats)
    per_frame = {k: 1e9 * statistics.median(v) / (k[0][1] * k[0][2]) for k, v in times.items()}
    ref = runs[-1]
    lines = [
        f"### Long single runs: N={n}, D={dim}, ns per frame of the recursions",
        "",
        "Median of the timed calls on precomputed log-densities (float32), interleaved "
        f"round-robin; ratio = ns per frame / ns per frame at B={ref[0]} T={ref[1]} of the same "
        f"structure (target <= 2x). 1-min load average {_loadavg():.1f}.",
        "",
        "| structure | B | T | forward ns/frame | posteriors ns/frame | forward / batched | posteriors / batched |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for structure in structures:
        for b, t_len in runs:
            key = (structure, b, t_len)
            fw, rf = (
                per_frame[(key, "forward")],
                per_frame[(key, "forward")] / per_frame[((structure, *ref), "forward")],
            )
            po = per_frame.get((key, "posteriors"))
            po_ref = per_frame.get(((structure, *ref), "posteriors"))
            po_s, rp_s = ("-", "-") if po is None else (f"{po:.0f}", f"{po / po_ref:.2f}x")
            lines.append(f"| {structure} | {b} | {t_len} | {fw:.0f} | {po_s} | {rf:.2f}x | {rp_s} |")
            log(
                f"  long run {structure} B{b} T{t_len}: forward {fw:.0f} ns/frame ({rf:.2f}x), posteriors {po_s} ns/frame"
            )
    singles = [k for k in inputs if k[1] == 1]
    lines += ["", *_chunked_forward_breakdown(inputs, singles, repeats, log)]
    lines += ["", *_chunked_posteriors_breakdown(inputs, singles, repeats, log)]
    return "\n".join(lines) + "\n"


def _interleaved(fns: dict, repeats: int) -> dict:
    """Seconds of each call, one warm-up call each, then ``repeats`` rounds round-robin."""
    times = {k: [] for k in fns}
    with torch.no_grad():
        for f in fns.values():
            f()
        for _ in range(max(1, repeats)):
            for k, f in fns.items():
                t0 = time.perf_counter()
                f()
                times[k].append(time.perf_counter() - t0)
    return times


def _chunked_forward_breakdown(inputs: dict, keys: list, repeats: int, log) -> list[str]:
    """The B = 1 forward's parts (``kernels_long.chunked_forward``, medians over ``repeats``
    calls): the first pass over every chunk from a guessed boundary, the re-runs from the
    true boundaries (rounds, frames each re-run took), the per-sequence assembly."""
    from hmm2torch import inference, kernels, kernels_long

    lines = [
        "Forward at B=1 by part (`kernels_long.chunked_forward`; ns per frame of the sequence, median): "
        "first pass over every chunk, re-runs of each chunk from its true boundary until it agrees, assembly.",
        "",
        "| structure | T | chunks x frames | first pass | re-runs | assembly | rounds | re-run frames median / max | re-run share of frames | certified |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for key in keys:
        params, lo, lt = inputs[key]
        tb = inference._tables(params)
        obs = inference._obs(lo)
        lens = lt.numpy().astype(np.int64)
        cuts = kernels_long.default_cuts(lens)
        parts = {"first pass": [], "re-runs": [], "assembly": []}
        for _ in range(max(1, repeats) + 1):
            _, ok, info = kernels_long.chunked_forward(
                obs, lens, cuts, *inference._long_tables(tb), kernels.LAYOUT_TINY, kernels.launch
            )
            for name, sec in info["seconds"].items():
                parts[name].append(sec)
        T = int(lens.sum())
        ns = {name: 1e9 * statistics.median(v[1:]) / T for name, v in parts.items()}
        rf = info["rerun_frames"]
        cf = info["chunk_frames"]
        lines.append(
            f"| {key[0]} | {key[2]} | {cf.size} x {int(np.median(cf))} | {ns['first pass']:.0f} | {ns['re-runs']:.0f} | "
            f"{ns['assembly']:.0f} | {info['rounds']} | {int(np.median(rf)) if rf.size else 0} / {int(rf.max()) if rf.size else 0} | "
            f"{rf.sum() / T:.2f} | {'yes' if ok.all() else 'no (exact fallback)'} |"
        )
        log(f"  chunked forward {key[0]} T{key[2]}: " + ", ".join(f"{k} {v:.0f}" for k, v in ns.items()) + " ns/frame")
    return lines


def _chunked_posteriors_breakdown(inputs: dict, keys: list, repeats: int, log) -> list[str]:
    """The B = 1 posteriors' parts (``kernels_long.chunked_posteriors``, medians over
    ``repeats`` calls): the forward boundaries (the chunked forward), the backward boundaries
    (first pass and re-runs), the lane forward-backward over the chunks between their exact
    messages, the assembly."""
    from hmm2torch import inference, kernels, kernels_long

    lines = [
        "Posteriors at B=1 by part (`kernels_long.chunked_posteriors`; ns per frame of the sequence, median): "
        "forward boundaries (the chunked forward), backward boundaries (first pass, re-runs), "
        "lane forward-backward over the chunks, assembly.",
        "",
        "| structure | T | forward boundaries | backward first pass | backward re-runs | lane posteriors | assembly "
        "| backward rounds | backward re-run frames median / max | re-run share of frames | certified |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    names = ("forward boundaries", "backward first pass", "backward re-runs", "lane posteriors", "assembly")
    for key in keys:
        params, lo, lt = inputs[key]
        tb = inference._tables(params)
        obs = inference._obs(lo)
        lens = lt.numpy().astype(np.int64)
        cuts = kernels_long.default_cuts(lens)
        parts = {name: [] for name in names}
        for _ in range(max(1, repeats) + 1):
            r = kernels_long.chunked_posteriors(
                obs,
                lens,
                cuts,
                tb.log_start,
                tb.log_end1,
                tb.t1_pairs,
                tb.end2_pairs,
                tb.pair_i,
                tb.pair_j,
                tb.src_by_dst,
                tb.a_by_dst,
                tb.dst_ptr,
                tb.dst,
                tb.a_src,
                tb.src_ptr,
                tb.growth,
                kernels.LAYOUT_TINY,
                kernels.launch,
            )
            sec = dict(r["info"]["seconds"], **r["info"]["backward"]["seconds"])
            for name in names:
                parts[name].append(sec[name])
        T = int(lens.sum())
        ns = {name: 1e9 * statistics.median(v[1:]) / T for name, v in parts.items()}
        binfo = r["info"]["backward"]
        rf = binfo["rerun_frames"]
        lines.append(
            f"| {key[0]} | {key[2]} | "
            + " | ".join(f"{ns[n]:.0f}" for n in names)
            + f" | {binfo['rounds']} | {int(np.median(rf)) if rf.size else 0} / {int(rf.max()) if rf.size else 0} | "
            f"{rf.sum() / T:.2f} | {'yes' if r['ok'].all() else 'no (exact fallback)'} |"
        )
        log(
            f"  chunked posteriors {key[0]} T{key[2]}: "
            + ", ".join(f"{k} {v:.0f}" for k, v in ns.items())
            + " ns/frame"
        )
    return lines


TARGETS = {"forward": 4.0, "posteriors": 3.0, "viterbi": 2.4}  # hmm2torch (default) / best peer


def targets_section(infos: list) -> str:
    """hmm2torch (default) against the best peer per case and operation, with the target."""
    lines = [
        "### Targets: hmm2torch (default) / best peer, same run",
        "",
        "| case | " + " | ".join(f"{op} (>= {TARGETS[op]}x)" for op in OPS) + " |",
        "|---|" + "---:|" * len(OPS),
    ]
    for info in infos:
        cells = []
        for op in OPS:
            ours = [r.rate.get(op) for r in info["rows"] if r.label == "hmm2torch (default)"]
            peers = [r.rate.get(op) for r in info["rows"] if r.kind == "peer" and r.rate.get(op) is not None]
            if not ours or ours[0] is None or not peers:
                cells.append("n/a")
                continue
            ratio = ours[0] / max(peers)
            cells.append(f"{ratio:.2f}x {'met' if ratio >= TARGETS[op] else 'missed'}")
        lines.append(f"| {info['name']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- breakdown

STAGE_LABELS = {
    "checks": "checks",
    "log_params": "log-params",
    "densities": "densities",
    "tables": "tables + order",
    "kernel": "lane kernel",
    "layout": "of it: layout",
    "forward half": "of it: layout + forward (stored charts)",
    "exact": "exact recompute",
    "outputs": "outputs",
}
BREAKDOWN_CLOCKS = {"wall": time.perf_counter, "cpu": time.process_time}
DYNAMAX_SCAN = {"forward": "forward scan", "posteriors": "posteriors scan", "viterbi": "viterbi scan"}


def time_interleaved(fns: dict, repeats: int, stat: str = "median", clock=time.perf_counter) -> dict:
    """Median (or ``stat="min"``: least) ms of each callable over ``repeats`` rounds (one
    warm-up call each; every round calls them all in turn), on ``clock`` (wall by default;
    ``time.process_time``: the CPU seconds of all the process's threads)."""
    times = {k: [] for k in fns}
    with torch.no_grad():
        for f in fns.values():
            f()
        for _ in range(max(1, repeats)):
            for k, f in fns.items():
                t0 = clock()
                f()
                times[k].append(clock() - t0)
    pick = min if stat == "min" else statistics.median
    return {k: 1e3 * pick(v) for k, v in times.items()}


def stage_row(op: str, med: dict, stages, extra: list[str]) -> tuple[list[str], dict]:
    """Cells of one breakdown row (hmm2torch's stages, ms) and the derived sums: ``rest`` =
    total minus the stages outside the kernel and the kernel (Python dispatch, small torch
    ops), ``recursion`` = kernel minus its layout, ``glue`` = outputs + rest."""
    names = [k for k in STAGE_LABELS if k in stages.stages]
    outside = sum(med[k] for k in names if k not in ("layout", "forward half"))
    rest = med["total"] - outside
    d = dict(
        total=med["total"],
        recursion=med["kernel"] - med["layout"],
        glue=med.get("outputs", 0.0) + rest,
        densities=med["densities"],
    )
    backward = f"{med['kernel'] - med['forward half']:.2f}" if "forward half" in med else "n/a"
    cells = [op, *extra, f"{med['total']:.2f}"]
    for k in STAGE_LABELS:
        if k == "exact":
            n = stages.meta["flagged"]
            cells.append(f"{med[k]:.2f} ({n})" if k in med else "0 (0)")
        else:
            cells.append(f"{med[k]:.2f}" if k in med else "n/a")
    cells += [f"{rest:.2f}", f"{d['recursion']:.2f}", backward]
    return cells, d


STAGE_HEADER = [STAGE_LABELS[k] for k in STAGE_LABELS] + [
    "rest",
    "recursion (kernel - layout)",
    "backward + counts (kernel - forward)",
]


def case_breakdown(info, tasks, model, exp, x, lengths, repeats: int, stat: str, clock: str, log) -> str:
    """For each operation where hmm2torch (default) misses its target against the best peer:
    hmm2torch's stages (``hmm2torch.bench.breakdown``), the best peer's whole call and, where
    dynamax is installed, dynamax's densities and scan alone, all timed interleaved; then what
    the target asks (best peer time / target) against the recursion alone and the rest."""
    from hmm2torch.bench import breakdown

    runner = info.get("runner")
    rates = {}
    for op in OPS:
        ours = [r.rate.get(op) for r in info["rows"] if r.label == "hmm2torch (default)"]
        peers = [r for r in info["rows"] if r.kind == "peer" and r.rate.get(op) is not None]
        if ours and ours[0] is not None and peers:
            best = max(peers, key=lambda r: r.rate[op])
            rates[op] = (ours[0] / best.rate[op], best)
    missed = [op for op in OPS if op in rates and rates[op][0] < TARGETS[op]]
    if runner is None or not missed:
        return ""
    dyn = None
    if peer_available("dynamax") is None and np.all(lengths == x.shape[1]):
        try:
            dyn = breakdown.dynamax_stages(model, exp, x)
        except Exception as e:  # dynamax's parts are extra: report, keep going
            log(f"  dynamax stages failed: {e!r}")
    lines = [
        f"Breakdown of the missed targets, {stat} {clock}-clock ms of {max(1, repeats)} interleaved rounds "
        f"(1-min load average {_loadavg():.1f}); hmm2torch stages as `hmm2torch.bench.breakdown` "
        "runs them (the layout runs inside the lane kernel; rest = total - the other stages; "
        "exact recompute: time (sequences flagged)); best peer = its whole call, re-timed here.",
        "",
        "| op | ratio (target) | hmm2torch total | "
        + " | ".join(STAGE_HEADER)
        + " | best peer total | target time | dynamax densities | dynamax scan |",
        "|---|---|" + "---:|" * (len(STAGE_HEADER) + 5),
    ]
    needs = []
    for op in missed:
        ratio, best = rates[op]
        st = breakdown.hmm2torch_stages(runner.model, runner.x, runner.lengths, op)
        peer_fn = next(t.fn for t in tasks if t.row is best and t.op == op)
        fns = {"total": st.total, **st.stages, "peer": peer_fn}
        if dyn is not None:
            fns["dyn densities"] = dyn["densities"]
            fns["dyn scan"] = dyn[DYNAMAX_SCAN[op]]
        med = time_interleaved(fns, repeats, stat, BREAKDOWN_CLOCKS[clock])
        # the peer's whole call covers its subset of sequences (hmmlearn): scale to the batch
        frames_peer = next(t.frames for t in tasks if t.row is best and t.op == op)
        peer_ms = med["peer"] * int(lengths.sum()) / frames_peer
        target_ms = peer_ms / TARGETS[op]
        cells, d = stage_row(op, med, st, [f"{ratio:.2f}x (>= {TARGETS[op]}x)"])
        cells += [f"{peer_ms:.2f} ({best.label})", f"{target_ms:.2f}"]
        cells += [f"{med['dyn densities']:.2f}", f"{med['dyn scan']:.2f}"] if dyn is not None else ["n/a", "n/a"]
        lines.append("| " + " | ".join(cells) + " |")
        other = d["total"] - d["recursion"]
        verdict = (
            f"the recursion alone is {d['recursion'] / target_ms:.2f}x the target time"
            if d["recursion"] >= target_ms
            else f"the recursion fits; everything else takes {other:.2f} ms against the "
            f"{target_ms - d['recursion']:.2f} ms left"
        )
        setup = sum(med.get(k, 0.0) for k in ("checks", "log_params", "tables"))
        needs.append(
            f"- {op}: {TARGETS[op]}x {best.label} ({peer_ms:.2f} ms) = {target_ms:.2f} ms; hmm2torch "
            f"{d['total']:.2f} ms = densities {d['densities']:.2f} + lane layout {med['layout']:.2f} + "
            f"recursion {d['recursion']:.2f} + exact recompute {med.get('exact', 0.0):.2f} + checks, "
            f"log-params and tables {setup:.2f} + glue (outputs + rest) {d['glue']:.2f} ms: {verdict}."
        )
        log(f"  breakdown {op}: " + ", ".join(f"{k} {v:.2f}" for k, v in med.items()))
    lines += ["", *needs, ""]
    return "\n".join(lines)


def estep_breakdown(hm, xt, lt, repeats: int, stat: str, clock: str) -> tuple[str, str]:
    """One row of the E-step against the forward: both calls' stages timed interleaved, and
    the line saying what the E-step <= 1.5x forward target asks."""
    from hmm2torch.bench import breakdown

    st_e = breakdown.hmm2torch_stages(hm, xt, lt, "E-step")
    st_f = breakdown.hmm2torch_stages(hm, xt, lt, "forward")
    fns = {"total": st_e.total, **st_e.stages, "fwd total": st_f.total, "fwd kernel": st_f.stages["kernel"]}
    fns["fwd layout"] = st_f.stages["layout"]
    med = time_interleaved(fns, repeats, stat, BREAKDOWN_CLOCKS[clock])
    ratio = med["total"] / med["fwd total"]
    cells, d = stage_row("E-step", med, st_e, [f"{ratio:.2f}x (<= 1.5x)"])
    fwd_rec = med["fwd kernel"] - med["fwd layout"]
    cells += [f"{med['fwd total']:.2f}", f"{fwd_rec:.2f}", f"{d['recursion'] / fwd_rec:.2f}x"]
    target = 1.5 * med["fwd total"]
    line = (
        f"E-step 1.5x forward ({med['fwd total']:.2f} ms) = {target:.2f} ms; E-step {d['total']:.2f} ms, of which "
        f"the forward-backward recursion alone {d['recursion']:.2f} ms ({d['recursion'] / fwd_rec:.2f}x the "
        f"forward recursion's {fwd_rec:.2f} ms), densities {d['densities']:.2f} ms, glue {d['glue']:.2f} ms"
    )
    return "| " + " | ".join(cells) + " |", line


def main(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--device", default="cpu", help="cpu or cuda[:i] (peers stay on CPU)")
    p.add_argument("--quick", action="store_true", help="B/8, 1 repeat: a smoke check")
    p.add_argument(
        "--cases",
        default="",
        help="comma list of substrings of case names, e.g. 'N3,ergodic' (names look like N5_D8_T200_B256_left_right)",
    )
    p.add_argument("--skip-peers", action="store_true")
    p.add_argument("--skip-hmm2torch", action="store_true")
    p.add_argument("--peers", default="", help="comma list of " + ",".join(PEERS))
    p.add_argument("--repeats", type=int, default=5, help="timed rounds per case")
    p.add_argument("--stat", choices=("median", "min"), default="median", help="statistic over the timed rounds")
    p.add_argument(
        "--task-budget",
        type=float,
        default=12.0,
        help="seconds of timed calls per operation and case; slower operations get fewer rounds (at least one)",
    )
    p.add_argument(
        "--peer-subset", type=int, default=32, help="sequences timed for unbatched peers (hmmlearn loops per sequence)"
    )
    p.add_argument(
        "--mixed-lengths", action="store_true", help="lengths uniform in [T/2, T] (pomegranate/dynamax then n/a)"
    )
    p.add_argument("--threads", type=int, default=0, help="torch.set_num_threads (0: leave as is)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=str(ROOT / "outputs" / "bench_inference.md"))
    p.add_argument("--verbose", action="store_true")
    p.add_argument(
        "--breakdown",
        action="store_true",
        help="per-stage times (densities, layout, recursion, exact recompute, glue; dynamax's densities and "
        "scan) for every case and operation that misses its target, and for the E-step / forward ratios",
    )
    p.add_argument(
        "--breakdown-clock",
        choices=tuple(BREAKDOWN_CLOCKS),
        default="wall",
        help="cpu: the breakdown times the process's CPU seconds (all threads): on a shared machine, "
        "with --threads 1 and NUMBA_NUM_THREADS=1, it measures the work rather than the scheduler",
    )
    p.add_argument(
        "--skip-ratios",
        action="store_true",
        help="skip the ergodic posteriors / forward, the density and the long-run sections",
    )
    p.add_argument(
        "--ratios-only",
        action="store_true",
        help="only the ergodic posteriors / forward, the density and the long-run sections",
    )
    args = p.parse_args(argv)
    args.peers = [s for s in args.peers.split(",") if s]

    if args.threads > 0:
        torch.set_num_threads(args.threads)

    def log(msg):
        print(msg, flush=True)

    filters = [s for s in args.cases.split(",") if s]
    cases = []
    for size in SIZES:
        for st in STRUCTURES:
            n, d, t, b = size
            nm = f"N{n}_D{d}_T{t}_B{b}_{st}"
            if not filters or any(f in nm for f in filters):
                cases.append((size, st))
    if not cases:
        p.error(f"--cases {args.cases!r} matches none")

    t_start = time.perf_counter()
    peak_cpu = matmul_gflops("cpu")
    peak_gpu = None
    if args.device.startswith("cuda") and torch.cuda.is_available():
        peak_gpu = matmul_gflops(args.device)
    versions = [f"torch {torch.__version__}", f"numpy {np.__version__}"]
    for mod in ("numba", "hmmlearn", "pomegranate", "jax", "dynamax"):
        try:
            m = __import__(mod)
            versions.append(f"{mod} {getattr(m, '__version__', '?')}")
        except Exception:
            versions.append(f"{mod} n/a")
    header = [
        "# hmm2torch inference benchmark",
        "",
        f"{datetime.datetime.now().isoformat(timespec='seconds')}, {platform.platform()}, "
        f"python {platform.python_version()}, {os.cpu_count()} CPUs, "
        f"torch threads {torch.get_num_threads()}"
        + (f", OPENBLAS_CORETYPE={os.environ['OPENBLAS_CORETYPE']}" if "OPENBLAS_CORETYPE" in os.environ else ""),
        "",
        ", ".join(versions),
        "",
        f"float32 matmul 2048x2048 (torch.mm): CPU {peak_cpu:.1f} GFLOP/s"
        + (f", {args.device} {peak_gpu:.0f} GFLOP/s" if peak_gpu else "")
        + (
            f" (--device {args.device} requested, CUDA not available: no GPU rows)"
            if args.device.startswith("cuda") and not peak_gpu
            else ""
        ),
        "",
        f"{args.stat.capitalize()} of {1 if args.quick else args.repeats} timed calls after "
        "a warm-up call (compilation excluded; calls of all implementations interleaved "
        "round-robin within a case), float32 inputs, all lengths = T, end='free'. "
        "Peers run on the pair-expanded first-order HMM restricted to reachable pairs, "
        "on CPU, evaluating the N Gaussians once per frame; hmmlearn loops over sequences, "
        f"so it is timed on the first {args.peer_subset if not args.quick else 8} sequences "
        "and its rate is scaled to (sequences x frames)/s. pomegranate posteriors run in "
        "chunks of sequences (its forward_backward builds a (B, T-1, S, S) tensor). "
        "GFLOP/s count useful work: per frame 2 per allowed transition (HMM2 triples for "
        "hmm2torch and the baselines, nnz of the expanded matrix for peers; posteriors "
        "twice) + 2 D^2 N for the emissions; % of the matmul peak in parentheses. "
        "check: max |Δ log-lik| vs a float64 reference on the first sequences (hmmlearn: "
        "per-sequence difference of its total vs the torch baseline) and Viterbi frame "
        "agreement with the torch baseline.",
        "",
    ]
    for line in header:
        log(line)

    tables = []
    if not args.skip_ratios:
        tables.append(ratio_section(args, log))
        log("")
        log(tables[-1])
    if not args.skip_ratios:
        tables.append(density_section(args, peak_cpu, log))
        log("")
        log(tables[-1])
    if not args.skip_ratios:
        tables.append(long_run_section(args, log))
        log("")
        log(tables[-1])
    if args.ratios_only:
        cases = []
    infos = []
    for size, st in cases:
        info = run_case(size, st, args, log)
        infos.append(info)
        tables.append(case_table(info, peak_cpu, peak_gpu))
        log("")
        log(tables[-1])
    if infos and not args.skip_peers:
        tables.append(targets_section(infos))
        log("")
        log(tables[-1])
    total = time.perf_counter() - t_start
    footer = f"Total benchmark time {total:.0f} s."
    log(footer)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(header) + "\n" + "\n\n".join(tables) + "\n\n" + footer + "\n")
    log(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
