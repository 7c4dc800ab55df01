"""The numba kernels of a job, compiled (or read from numba's cache) as a step of its own before
the first progress bar, so that the bar's rate and ETA time EM iterations only.

``prepare_kernels(models, em=..., decode=...)`` runs, on copies of the job's models and on
synthetic frames of their size and dtype, every operation the job's first EM iteration,
validation, embedded passes and decoding call: the initialisation and one iteration
(``fit``), the E-step as the Lightning EM module runs it (``accumulate``), the log-likelihood, the embedded statistics and the network's
Viterbi. Each runs on one sequence and on ``2 * LANES`` sequences (the exact per-sequence
kernels and the lane kernels), and the EM iteration and the log-likelihood once more on one
sequence of a few time chunks with ``inference.LONG_RUN`` lowered to its length (the
time-chunked kernels of long runs), once with every kernel on its serial twin and, when numba runs
several threads and the job's largest call can reach the parallel kernels' threshold
(``numba_jit.SERIAL_WORK``, estimated from the job's frame count), once with every kernel
parallel (``SERIAL_WORK`` set to 0 and back), so that whichever the job's sizes pick is ready.
Both jobs (``hmm2-train``, ``hmm2-recognize``) call it; it logs "preparing the numba kernels"
then "kernels ready (N s)". A kind of model (emission type, covariance type, mixture or not,
dtype, missing-reading policy, decoding) already prepared in this process is not prepared
again.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import logging
import math
import time
import warnings
from typing import Iterator, Sequence

import torch

from ..model import HMM2

__all__ = ["DecodeWarmUp", "prepare_kernels", "kernel_kind"]

log = logging.getLogger("hmm2torch.experiments")

_PREPARED: set[tuple] = set()  # the kinds whose kernels this process has prepared


@dataclasses.dataclass(frozen=True)
class DecodeWarmUp:
    """What decoding needs to be prepared: the grammar text over the models' names (a network
    is compiled from it, as the compile stage does), the beam (``None``: the numba Viterbi;
    a number: the torch beam search, no kernel) and whether the embedded passes run."""

    grammar: str
    beam: float | None = None
    embedded: bool = False


def kernel_kind(model: HMM2, missing: str, em: bool, decode: DecodeWarmUp | None) -> tuple:
    """What decides which kernel variants a model's operations compile: its emission's type,
    covariance type and component count (one component or a mixture), its dtype, the
    missing-reading policy, EM or not, decoding (and its beam) or not."""
    emission = model.emission
    n_components = int(getattr(emission, "n_components", 1))
    return (
        type(emission).__qualname__,
        str(getattr(emission, "covariance_type", "")),
        min(n_components, 2),
        str(model.dtype),
        missing,
        em,
        None if decode is None else (decode.beam is None, decode.embedded),
    )


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """No log record below ERROR and no warning from the synthetic runs (their safeguards, a
    state without occupancy, ... say nothing about the job's data)."""
    previous = logging.root.manager.disable
    logging.disable(logging.WARNING)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        logging.disable(previous)


@contextlib.contextmanager
def _serial_work(work: float) -> Iterator[None]:
    """Every ``launch`` of this block picks its serial twin below ``work`` inner-loop updates."""
    from .. import numba_jit

    old = numba_jit.SERIAL_WORK
    numba_jit.SERIAL_WORK = work
    try:
        yield
    finally:
        numba_jit.SERIAL_WORK = old


def _frames(model: HMM2, n_seqs: int, length: int, missing: str, gen: torch.Generator) -> torch.Tensor:
    """Synthetic frames (n_seqs, length, D) in the model's dtype; under ``marginalise`` one
    reading of the first sequence is NaN (the marginal densities' path)."""
    x = torch.randn(n_seqs, length, model.emission.n_features, generator=gen, dtype=torch.float64)
    if missing == "marginalise":
        x[0, 1, 0] = float("nan")
    return x.to(model.dtype)


def _em_options(em, missing: str) -> dict:
    if dataclasses.is_dataclass(em):
        options = {f.name: getattr(em, f.name) for f in dataclasses.fields(em)}
    else:
        options = dict(em)
    options.pop("mixture_schedule", None)
    options.pop("split_every", None)
    return {**options, "n_iter": 1, "tol": 0.0, "missing": missing}


def _em_iteration(model: HMM2, x: torch.Tensor, lengths: torch.Tensor, options: dict) -> None:
    """The job's initialisation and one EM iteration of ``model`` (``fit``: the configured
    initialisation, e.g. a left-right model's Viterbi passes, then one iteration), and the E-step
    as the Lightning EM module runs it: ``accumulate`` for a batch of one class and
    ``accumulate_many`` (two models here) for a batch holding several."""
    from ..training.em import accumulate, accumulate_many, fit, new_stats

    algorithm, missing = options.get("algorithm", "baum_welch"), options["missing"]
    fit(model, x, lengths, log_summary=False, **options)
    accumulate(model, new_stats(model), x, lengths, algorithm, missing=missing)
    twin = copy.deepcopy(model)
    accumulate_many([model, twin], [new_stats(model), new_stats(twin)], [x, x], [lengths, lengths], algorithm, missing)


def _run_once(
    models: Sequence[HMM2], names: Sequence[str], em, missing: str, decode: DecodeWarmUp | None, length: int
) -> None:
    """Every operation of the job, on one sequence and on ``2 * LANES`` sequences."""
    from .. import kernels

    gen = torch.Generator().manual_seed(0)
    lead = models[0]
    options = _em_options(em, missing) if em is not None else None
    for n_seqs in (1, 2 * kernels.LANES):
        x = _frames(lead, n_seqs, length, missing, gen)
        lengths = torch.full((n_seqs,), length, dtype=torch.long)
        if n_seqs > 1:
            lengths[-1] = length - 1  # padding, as in any batch of unequal sequences
        model = copy.deepcopy(lead)
        if options is not None:
            _em_iteration(model, x, lengths, options)
        with torch.no_grad():
            model.log_likelihood(x, lengths, missing=missing)
    with _long_run(_LONG_WARM_UP):  # the time-chunked kernels of few long sequences
        x = _frames(lead, 1, _LONG_WARM_UP, missing, gen)
        lengths = torch.full((1,), _LONG_WARM_UP, dtype=torch.long)
        model = copy.deepcopy(lead)
        if options is not None:
            _em_iteration(model, x, lengths, options)
        with torch.no_grad():
            model.log_likelihood(x, lengths, missing=missing)
    if decode is not None:
        _decode_once(models, names, em, missing, decode, length, gen)


_LONG_WARM_UP = 2 * 32 * 128  # frames: two groups of LANES (32) 128-frame chunks, so the threads run too


@contextlib.contextmanager
def _long_run(frames: int) -> Iterator[None]:
    """Sequences of ``frames`` frames take the long-run path (``inference.LONG_RUN`` lowered)."""
    from .. import inference

    old = inference.LONG_RUN
    inference.LONG_RUN = frames
    try:
        yield
    finally:
        inference.LONG_RUN = old


def _decode_once(
    models: Sequence[HMM2],
    names: Sequence[str],
    em,
    missing: str,
    decode: DecodeWarmUp,
    length: int,
    gen: torch.Generator,
) -> None:
    """The network's Viterbi (as the validation grid and the test decode run it) and, with
    ``decode.embedded``, one embedded pass, on copies of the models."""
    from .. import kernels
    from ..recognition.decode import recognize
    from ..recognition.embedded import embedded_fit
    from ..recognition.grammar import parse_grammar
    from ..recognition.network import compile_network

    copies = {name: copy.deepcopy(m) for name, m in zip(names, models)}
    if em is not None:  # trained-looking parameters: one EM iteration on synthetic frames
        for m in copies.values():
            _em_iteration(m, _frames(m, 4, length, missing, gen), torch.full((4,), length), _em_options(em, missing))
    grammar = parse_grammar(decode.grammar, models=list(copies))
    lead = next(iter(copies.values()))
    if decode.embedded and em is not None:
        order = list(copies)
        runs = [(_frames(lead, 1, length * len(order), missing, gen)[0], order) for _ in range(2)]
        options = {k: v for k, v in _em_options(em, missing).items() if k not in ("n_iter", "tol")}
        embedded_fit(copies, runs, n_iter=1, **options)
    network = compile_network(grammar, copies, entry_penalty=-1.0)
    with torch.no_grad():
        for n_seqs in (1, 2 * kernels.LANES):
            x = _frames(lead, n_seqs, 3 * length, missing, gen).to(torch.float64)
            recognize(network, x, torch.full((n_seqs,), 3 * length), beam=decode.beam, missing=missing)


def _reaches_parallel(models: Sequence[HMM2], largest_frames: int | None) -> bool:
    """Whether a call of the job can take a parallel kernel: numba runs several threads and
    ``largest_frames`` frames times the models' work per frame (every triple three times, as
    the posteriors count it, plus the densities' ``N D^2`` per component, summed over the models:
    a network holds them all) reach ``SERIAL_WORK``. Unknown sizes count as reaching it."""
    from .. import numba_jit

    if numba_jit.num_threads() < 2:
        return False
    if largest_frames is None:
        return True
    per_frame = 0.0
    for m in models:
        d = int(m.emission.n_features)
        per_frame += 3.0 * int(m.structure.n_triples) + int(m.n_states) * d * d * int(
            getattr(m.emission, "n_components", 1)
        )
    return float(largest_frames) * per_frame >= numba_jit.SERIAL_WORK


def prepare_kernels(
    models: Sequence[HMM2],
    *,
    names: Sequence[str] | None = None,
    em=None,
    missing: str = "error",
    decode: DecodeWarmUp | None = None,
    largest_frames: int | None = None,
) -> float:
    """Compile (or read from numba's cache) the kernels that ``models``' training and decoding
    use, before the first epoch. ``models``: the job's models (not changed: copies are used),
    of one kind (their first is the kind's); ``names``: theirs (default ``m0``, ``m1``, ...);
    ``em``: the EM options (an ``EMConfig`` or a mapping of its fields; None: no EM step, the
    log-likelihood only, as for gradient training); ``missing``: the job's missing-reading
    policy; ``decode``: the grammar (and beam) when the job decodes; ``largest_frames``: the
    frames of the job's largest call (None: unknown, the parallel variants are prepared too
    whenever numba runs several threads). Logs the step and returns
    its seconds (0.0 when this kind was prepared already in this process, or there is no model)."""
    from ..numba_jit import HAVE_NUMBA

    models = [m for m in models if isinstance(m, HMM2)]
    if not models or not HAVE_NUMBA:
        return 0.0
    names = list(names) if names is not None else [f"m{i}" for i in range(len(models))]
    if len(names) != len(models):
        raise ValueError(f"names: expected {len(models)} names (one per model), got {len(names)}")
    kind = kernel_kind(models[0], missing, em is not None, decode)
    if kind in _PREPARED:
        return 0.0
    log.info("preparing the numba kernels (compiled on the first run of an install, then read from numba's cache)")
    t0 = time.perf_counter()
    length = max(64, 3 * max(int(m.n_states) for m in models))
    # every kernel on its serial twin, then (when numba runs several threads) every kernel parallel
    passes = [("serial", math.inf)] + ([("parallel", 0.0)] if _reaches_parallel(models, largest_frames) else [])
    for k, (what, work) in enumerate(passes):
        t_pass = time.perf_counter()
        with _quiet(), _serial_work(work):
            _run_once(models, names, em, missing, decode, length)
        if len(passes) > 1:
            log.info("  %s variants done (%d of %d, %.1f s)", what, k + 1, len(passes), time.perf_counter() - t_pass)
    seconds = time.perf_counter() - t0
    _PREPARED.add(kind)
    log.info("kernels ready (%.1f s)", seconds)
    return seconds
