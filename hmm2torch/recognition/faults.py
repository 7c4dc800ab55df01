"""Fault-aware places: beside each place model, models of the same place under each sensor fault
seen in training, decoded as (place, sensor state) pairs; and a streaming fault alarm.

The pair is one label, ``fault_label(place, kind, sensor)`` = ``"<place>.fault.<kind>.<sensor>"``
(``place`` alone when the sensors work), a valid grammar name, so that the existing machinery
trains and decodes the pairs unchanged: :func:`with_fault_places` relabels a corpus track from
the fault truth of each run (``Run.meta["faults"]``, written by :mod:`hmm2torch.sim.faults`),
the recognition job trains one model per pair label on its segments, and :func:`fault_grammar`
lets the grammar take every place in any sensor state seen in training. Event faults only
(``stuck``, ``drift``, ``dead``, the wheel faults): dropouts are missing readings (marginalised)
and spikes single outliers (robust emissions), not sensor states.

When a (place, fault) pair has few training frames, :func:`fault_factor_models` builds the pair
models from the clean place models instead (a sensor-state factor shared across places): the
pair's density is the place's density over the features that do not depend on the faulty
sensor times a Gaussian over the features that do, fitted by :func:`fit_fault_factors` on every
faulty training frame of that (kind, sensor), whatever the place.

A fault rarely starts where a place ends: :func:`fault_switches` lets the decoder switch from a
place's state to the same state of its pair model (and back) in the middle of the place.

The streaming fault alarms over these labels are ``hmm2torch.deploy.host.FaultAlarm`` (a fault
state decided for some consecutive frames) and ``hmm2torch.deploy.host.OddsAlarm`` (the log odds
of the online charts, a fault state against working sensors, over a threshold: a CUSUM rule):
they live in the online host, so that the exported detector's ``detector_host.py`` raises them too.
"""

from __future__ import annotations

import copy
import math
import re
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np
import torch

from ..corpora.core import Corpus, Run, Segment
from ..emissions.gaussian import GaussianMixture
from ..model import HMM2

__all__ = [
    "EVENT_FAULTS",
    "adapt_fault_models",
    "FAULT_SEP",
    "LEVEL_FREE_FAULTS",
    "FaultFactor",
    "enter_anywhere",
    "side_exits",
    "fault_factor_models",
    "fit_fault_factors",
    "fit_fault_transforms",
    "with_onset_components",
    "sensor_columns",
    "fault_classes",
    "fault_grammar",
    "fault_label",
    "fault_switches",
    "fault_states",
    "split_fault_label",
    "with_fault_places",
]

EVENT_FAULTS = ("stuck", "drift", "dead", "wheel_stuck", "wheel_broken")
FAULT_SEP = ".fault."
# faults whose reading keeps an arbitrary level (the reading at onset): their factor models only
# the features a constant offset of the sensor leaves unchanged (its motion), the place the rest
LEVEL_FREE_FAULTS = ("stuck",)
_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def fault_label(place: str, kind: str | None = None, sensor: str | None = None) -> str:
    """The pair label of ``place`` with ``sensor`` in fault ``kind`` (``place`` when ``kind`` is None)."""
    if kind is None:
        return str(place)
    for key, v in (("kind", kind), ("sensor", sensor)):
        if not isinstance(v, str) or not _NAME.match(v):
            raise ValueError(f"{key}: {v!r} cannot be part of a label (letters, digits, _; not first a digit)")
    return f"{place}{FAULT_SEP}{kind}.{sensor}"


def split_fault_label(label: str) -> tuple[str, str | None, str | None]:
    """``(place, kind, sensor)`` of a pair label (kind and sensor None: the sensors work)."""
    place, sep, rest = str(label).partition(FAULT_SEP)
    if not sep:
        return place, None, None
    kind, _, sensor = rest.partition(".")
    return place, kind, sensor


def fault_states(run: Run, kinds: Sequence[str] = EVENT_FAULTS) -> list[tuple[str, str] | None]:
    """(T,) the sensor state of every frame from the run's fault truth: ``(kind, sensor)`` of the
    fault of ``kinds`` active there (the latest started when several are), None when none is."""
    states: list[tuple[str, str] | None] = [None] * run.n_frames
    faults = [f for f in run.meta.get("faults", []) if f.get("kind") in kinds]
    for f in sorted(faults, key=lambda f: int(f["start"])):
        a, b = max(0, int(f["start"])), min(run.n_frames, int(f["end"]))
        for t in range(a, b):
            states[t] = (str(f["kind"]), str(f["sensor"]))
    return states


def _relabel_run(run: Run, track: str, kinds: Sequence[str], min_frames: int) -> list[Segment]:
    states = fault_states(run, kinds)
    out: list[Segment] = []
    for seg in run.tracks[track]:
        t = seg.start
        while t < seg.end:
            s, e = states[t], t + 1
            while e < seg.end and states[e] == s:
                e += 1
            label = seg.label if s is None else fault_label(seg.label, *s)
            if s is not None and e - t < min_frames:  # too short to model: the place's own label
                label = seg.label
            if out and out[-1].label == label and out[-1].end == t:
                out[-1] = Segment(out[-1].start, e, label)
            else:
                out.append(Segment(t, e, label))
            t = e
    return out


def with_fault_places(
    corpus: Corpus,
    track: str,
    kinds: Sequence[str] = EVENT_FAULTS,
    min_frames: int = 1,
    train_split: str = "train",
) -> Corpus:
    """A copy of ``corpus`` whose ``track`` labels are (place, sensor state) pairs from each run's
    fault truth: a place segment is cut where a fault of ``kinds`` starts or ends, and its faulty
    part labelled :func:`fault_label`. Fault parts shorter than ``min_frames`` keep the place's
    label. The track's label set: its places, then the pair labels found in ``train_split``, in
    order of appearance (pairs only in other runs are there too, after them: the test truth)."""
    if isinstance(min_frames, bool) or not isinstance(min_frames, int) or min_frames < 1:
        raise ValueError(f"min_frames: expected a positive integer, got {min_frames!r}")
    unknown = sorted(set(kinds) - set(EVENT_FAULTS))
    if unknown:
        raise ValueError(f"kinds: {unknown} are not event faults {list(EVENT_FAULTS)}")
    if track not in corpus.label_sets:
        raise ValueError(f"track: the corpus has no label track {track!r} (has {sorted(corpus.label_sets)})")
    runs = []
    for r in corpus.runs:
        if track not in r.tracks:
            raise ValueError(f"track: run {r.run_id!r} has no label track {track!r}")
        runs.append(
            Run(
                r.run_id,
                r.frames,
                r.time,
                list(r.sensors),
                tracks={**r.tracks, track: _relabel_run(r, track, kinds, min_frames)},
                aux=dict(r.aux),
                aux_units=dict(r.aux_units),
                meta=dict(r.meta),
            )
        )
    labels = list(corpus.label_sets[track])
    train_ids = set(corpus.splits.get(train_split, [])) if train_split in corpus.splits else None
    for only_train in (True, False):
        for r in runs:
            if only_train and train_ids is not None and r.run_id not in train_ids:
                continue
            for s in r.tracks[track]:
                if s.label not in labels:
                    labels.append(s.label)
    return Corpus(
        corpus.name,
        list(corpus.sensors),
        {**corpus.label_sets, track: labels},
        runs,
        splits={k: list(v) for k, v in corpus.splits.items()},
        generator={
            **corpus.generator,
            "fault_places": {"track": track, "kinds": list(kinds), "min_frames": min_frames},
        },
        seed=corpus.seed,
        frame_period=corpus.frame_period,
        aux_units=dict(corpus.aux_units),
    )


def fault_classes(corpus: Corpus, track: str, split: str | None = "train") -> dict[str, list[tuple[str, str]]]:
    """place -> the (kind, sensor) states it was seen in on ``track`` of ``split`` (a relabelled
    corpus of :func:`with_fault_places`), in order of appearance."""
    out: dict[str, list[tuple[str, str]]] = {}
    for r in corpus.split_runs(split):
        for s in r.tracks[track]:
            place, kind, sensor = split_fault_label(s.label)
            states = out.setdefault(place, [])
            if kind is not None and (kind, sensor) not in states:
                states.append((kind, sensor))
    return out


def fault_switches(
    classes: Mapping[str, Sequence[tuple[str, str]]], prob: float, recover: bool = True
) -> dict[tuple[str, str], float]:
    """The in-place switches of ``compile_network(..., switches=...)`` for the pair models of
    ``classes`` (place -> its (kind, sensor) states): a fault starting inside a place switches
    from the place's state to the same state of the pair model with probability ``prob`` per
    frame (the sensor state changes, the situation goes on), and with ``recover`` a fault ending
    inside a place switches back likewise. The pair models must have the place's states
    (:func:`fault_factor_models` copies them); use them with :func:`fault_grammar`, whose
    ``place F`` and ``F place`` alternatives carry the switches."""
    if not (isinstance(prob, (int, float)) and not isinstance(prob, bool) and 0.0 <= prob < 1.0):
        raise ValueError(f"prob: expected a probability in [0, 1), got {prob!r}")
    out: dict[tuple[str, str], float] = {}
    for place, states in classes.items():
        for kind, sensor in states:
            pair = fault_label(place, kind, sensor)
            out[(place, pair)] = float(prob)
            if recover:
                out[(pair, place)] = float(prob)
    return out


def fault_grammar(text: str, classes: dict[str, Sequence[tuple[str, str]]]) -> str:
    """The grammar ``text`` with every place name of ``classes`` replaced by that place in each
    of its sensor states, a fault starting or ending inside it included: ``(place | F | place F |
    F place | ...)`` for each fault label F of the place; places without fault states stay."""
    for place, states in classes.items():
        if not states:
            continue
        faulty = [fault_label(place, k, s) for k, s in states]
        alts = " | ".join([place, *(alt for f in faulty for alt in (f, f"{place} {f}", f"{f} {place}"))])
        text = re.sub(rf"(?<![A-Za-z0-9_.+\-]){re.escape(place)}(?![A-Za-z0-9_.+\-])", f"({alts})", text)
    return text


# ----------------------------------------------------------------------------- sensor-state factors
def sensor_columns(pipeline, n_inputs: int, sensor: int, n_frames: int = 32) -> tuple[list[int], list[int]]:
    """Feature columns of ``pipeline`` (a fitted ``FeaturePipeline`` without resampling, on
    ``n_inputs`` sensor columns) that depend on input column ``sensor``, and those of them a
    constant offset of that sensor changes (its level; the others see only its motion). Found by
    perturbing a random (n_frames, n_inputs) input."""
    if not 0 <= sensor < n_inputs:
        raise ValueError(f"sensor: column {sensor} out of range for {n_inputs} inputs")
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(n_frames, n_inputs, generator=gen, dtype=torch.float32)
    with torch.no_grad():
        base = pipeline(x)
        moved = x.clone()
        moved[:, sensor] += torch.randn(n_frames, generator=gen)
        offset = x.clone()
        offset[:, sensor] += 1.0
        dep = (pipeline(moved) - base).abs().amax(dim=0) > 1e-4
        level = (pipeline(offset) - base).abs().amax(dim=0) > 1e-4
    cols = torch.nonzero(dep).flatten().tolist()
    return cols, [c for c in cols if bool(level[c])]


@dataclass
class FaultFactor:
    """The density of feature ``columns`` while ``sensor`` is in fault ``kind``: independent
    Gaussians, ``mean`` and ``var`` (C,), fitted on ``n_frames`` faulty training frames.
    ``shift_columns`` (S,): other columns the fault moves (a stalled wheel loads the other
    wheels): the place's means ``mu`` there become ``scale * mu + shift`` (``scale`` (S,), empty:
    ones; ``shift`` (S,)) and its variances scale by ``var_scale`` (S,); empty: the place's density
    there is kept."""

    kind: str
    sensor: str
    columns: list[int]
    mean: np.ndarray
    var: np.ndarray
    n_frames: int
    shift_columns: list[int] = field(default_factory=list)
    shift: np.ndarray = field(default_factory=lambda: np.zeros(0))
    var_scale: np.ndarray = field(default_factory=lambda: np.ones(0))
    scale: np.ndarray = field(default_factory=lambda: np.ones(0))


def fit_fault_factors(
    runs: Sequence[Run],
    pipeline,
    kinds: Sequence[str] = EVENT_FAULTS,
    var_floor: float = 1e-3,
    skip_frames: int = 2,
    min_frames: int = 10,
    shift_kinds: Sequence[str] = (),
) -> dict[tuple[str, str], FaultFactor]:
    """(kind, sensor) -> its :class:`FaultFactor`, fitted on the frames of every fault of
    ``kinds`` in ``runs`` (their ``meta["faults"]`` truth), pooled over places; the first
    ``skip_frames`` frames of each fault (features still reaching back before the onset) are
    left out; a class with fewer than ``min_frames`` frames gets no factor. The columns: those
    that depend on the sensor (:func:`sensor_columns`), for :data:`LEVEL_FREE_FAULTS` only those
    that do not depend on its level. ``var_floor``: the smallest variance (feature units).
    ``shift_kinds``: faults of these kinds also move every other column (``shift_columns``): by
    the mean of their faulty frames minus the mean of the clean frames of ``runs`` (frames in no
    fault of ``kinds``, from ``skip_frames`` on), their variances scaled by the ratio of the
    faulty frames' variance to the clean frames' (at least 1)."""
    if not (isinstance(var_floor, (int, float)) and var_floor > 0 and math.isfinite(var_floor)):
        raise ValueError(f"var_floor: expected a positive number, got {var_floor!r}")
    for name, v in (("skip_frames", skip_frames), ("min_frames", min_frames)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise ValueError(f"{name}: expected an integer >= 0, got {v!r}")
    if getattr(pipeline, "resample_step", None):
        raise ValueError("pipeline: a resampling pipeline has no frame-by-frame fault truth")
    unknown = sorted(set(shift_kinds) - set(EVENT_FAULTS))
    if unknown:
        raise ValueError(f"shift_kinds: {unknown} are not event faults {list(EVENT_FAULTS)}")
    frames: dict[tuple[str, str], list[np.ndarray]] = {}
    clean: list[np.ndarray] = []
    names: list[str] = []
    for run in runs:
        feats = None
        in_fault = np.zeros(run.n_frames, dtype=bool)
        for f in run.meta.get("faults", []):
            if f.get("kind") not in kinds:
                continue
            if feats is None:
                x, _ = pipeline.transform_run(run)
                feats, names = x.numpy().astype(np.float64), list(run.sensor_names)
            in_fault[max(0, int(f["start"])) : int(f["end"])] = True
            a, b = int(f["start"]) + skip_frames, min(int(f["end"]), feats.shape[0])
            if b > a:
                frames.setdefault((str(f["kind"]), str(f["sensor"])), []).append(feats[a:b])
        if shift_kinds:
            if feats is None:
                x, _ = pipeline.transform_run(run)
                feats, names = x.numpy().astype(np.float64), list(run.sensor_names)
            clean.append(feats[skip_frames:][~in_fault[skip_frames : feats.shape[0]]])
    ref = np.concatenate(clean) if clean else np.zeros((0, 0))
    ref = ref[np.isfinite(ref).all(axis=1)] if ref.size else ref
    out: dict[tuple[str, str], FaultFactor] = {}
    for (kind, sensor), parts in frames.items():
        x = np.concatenate(parts)
        x = x[np.isfinite(x).all(axis=1)]
        if x.shape[0] < max(min_frames, 1):
            continue
        cols, level = sensor_columns(pipeline, len(names), names.index(sensor))
        if kind in LEVEL_FREE_FAULTS:
            cols = [c for c in cols if c not in level]
        if not cols:
            continue
        sub = x[:, cols]
        fac = FaultFactor(kind, sensor, cols, sub.mean(axis=0), np.maximum(sub.var(axis=0), var_floor), int(x.shape[0]))
        if kind in shift_kinds:
            if ref.shape[0] < 2:
                raise ValueError(f"runs: shift_kinds need clean frames, found {ref.shape[0]}")
            others = [c for c in range(x.shape[1]) if c not in cols]
            clean_var = np.maximum(ref[:, others].var(axis=0), var_floor)
            fac.shift_columns = others
            fac.shift = x[:, others].mean(axis=0) - ref[:, others].mean(axis=0)
            fac.var_scale = np.maximum(np.maximum(x[:, others].var(axis=0), var_floor) / clean_var, 1.0)
        out[(kind, sensor)] = fac
    return out


def _faulty_segments(runs: Sequence[Run], pipeline, track: str, kinds: Sequence[str], skip_frames: int):
    """Every (situation segment, fault of ``kinds``) overlap of ``runs``: yields ``(x, seg, place,
    fault, (a, b), (f0, f1))`` with ``x`` (T, D) float64 the run's features, ``f0:f1`` the
    fault's frames inside the segment and ``a:b`` those from the fault's ``skip_frames``-th on
    (possibly empty)."""
    for run in runs:
        faults = [f for f in run.meta.get("faults", []) if f.get("kind") in kinds]
        if not faults:
            continue
        if track not in run.tracks:
            raise ValueError(f"runs: run {run.run_id!r} has no label track {track!r}")
        x, _ = pipeline.transform_run(run)
        x = x.to(torch.float64)
        for seg in run.tracks[track]:
            place = split_fault_label(seg.label)[0]
            for f in faults:
                end = min(seg.end, int(f["end"]), x.shape[0])
                a, f0 = max(seg.start, int(f["start"]) + skip_frames), max(seg.start, int(f["start"]))
                yield x, seg, place, f, (a, end), (f0, end)


@torch.no_grad()
def fit_fault_transforms(
    factors: Mapping[tuple[str, str], FaultFactor],
    place_models: Mapping[str, HMM2],
    runs: Sequence[Run],
    pipeline,
    track: str,
    kinds: Sequence[str],
    tau: float = 10.0,
    n_iter: int = 2,
    skip_frames: int = 2,
    form: str = "affine",
    sensors: Sequence[str] | None = None,
) -> dict[tuple[str, str], FaultFactor]:
    """Copies of the ``factors`` of fault ``kinds`` whose other columns (outside the factor's own:
    a broken wheel loads the other wheels and changes how the rover moves, and so what every
    sensor reads) get one affine map per column, shared by every place and state of the class
    (a diagonal MLLR transform): a state's mean ``mu`` becomes ``a * mu + b`` and its variance
    ``v * var``. Fitted on the faulty frames of ``runs`` (their ``meta["faults"]`` truth, from the
    fault's ``skip_frames``-th frame on) inside their ``track`` situation segments: each segment is
    aligned with its clean place model (state posteriors gamma; the factor's columns marginalised,
    the faulty frames mapped back by the current transform), then ``(a, b)`` per column minimise
    ``sum_t sum_s gamma_ts (x_t - a mu_s - b)^2 / var_s`` plus ``tau`` frames of a prior at the
    identity (``x = mu``), and ``v`` is the weighted mean squared residual (at least 1); ``n_iter``
    alignments. ``form="gain"``: one gain per sensor reading (a loaded wheel's current), shared
    by every column that depends on that sensor alone (its value and derivative): ``b = (1 - a)
    z`` with ``z`` the column's feature of a zero reading, so that the map is the reading scaled
    by ``a`` through an affine feature pipeline; the value columns, far from the zero reading,
    identify it where the state means barely differ (the affine fit's slope then shrinks towards
    0). ``sensors``: only the columns that depend on these sensors are mapped (None: every column
    outside the factor's). Diagonal Gaussian mixtures, the state moments of their components. Factors of
    other kinds, or of a class without faulty frames, are returned as they are (``shift_columns``
    and ``shift`` replaced where fitted); a segment shorter than its place model's shortest path
    is left out."""
    if not (isinstance(tau, (int, float)) and not isinstance(tau, bool) and tau >= 0 and math.isfinite(tau)):
        raise ValueError(f"tau: expected a number of frames >= 0, got {tau!r}")
    for name, v, low in (("n_iter", n_iter, 1), ("skip_frames", skip_frames, 0)):
        if isinstance(v, bool) or not isinstance(v, int) or v < low:
            raise ValueError(f"{name}: expected an integer >= {low}, got {v!r}")
    unknown = sorted(set(kinds) - set(EVENT_FAULTS))
    if unknown:
        raise ValueError(f"kinds: {unknown} are not event faults {list(EVENT_FAULTS)}")
    if form not in ("affine", "gain"):
        raise ValueError(f"form: expected 'affine' or 'gain', got {form!r}")
    moments: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
    for place, model in place_models.items():
        em = model.emission
        if not isinstance(em, GaussianMixture) or em.covariance_type != "diag":
            raise ValueError(f"place_models: {place!r} needs a diagonal GaussianMixture emission for fault transforms")
        w = em.weights.detach().to(torch.float64)[..., None]  # (N, M, 1)
        mu_c = em.means.detach().to(torch.float64)
        var_c = em.log_var.detach().to(torch.float64).exp()
        mu = (w * mu_c).sum(1)
        moments[place] = (mu, (w * (var_c + mu_c**2)).sum(1) - mu**2)  # (N, D) state mean, variance
    # the faulty parts of every situation segment: (class, place, x of the segment, fault frames a:b in it)
    parts: list[tuple[tuple[str, str], str, torch.Tensor, int, int, int, int]] = []
    for x, seg, place, f, (a, b), (f0, f1) in _faulty_segments(runs, pipeline, track, kinds, skip_frames):
        key = (str(f["kind"]), str(f["sensor"]))
        if key in factors and place in place_models and b > a:
            s0 = seg.start
            parts.append((key, place, x[seg.start : seg.end], a - s0, b - s0, f0 - s0, f1 - s0))
    zero = None
    n_features = next(iter(moments.values()))[0].shape[1] if moments else 0
    depends: dict[int, tuple[str, ...]] = {}  # feature column -> the sensors it depends on
    if parts:
        names = list(
            next(r for r in runs if any(f.get("kind") in kinds for f in r.meta.get("faults", []))).sensor_names
        )
        unknown = sorted(set(sensors or ()) - set(names))
        if unknown:
            raise ValueError(f"sensors: {unknown} are not sensors of the runs {names}")
        for j, name in enumerate(names):
            for c in sensor_columns(pipeline, len(names), j)[0]:
                depends[c] = (*depends.get(c, ()), name)
        if form == "gain":
            with torch.no_grad():
                zero = pipeline(torch.zeros(8, len(names)))[-1].to(torch.float64)  # (D,) the features of zero readings
    shortest = {place: model.min_length() or math.inf for place, model in place_models.items()}
    out = dict(factors)
    for key in sorted({p[0] for p in parts}):
        fac = factors[key]
        other = [
            c
            for c in range(n_features)
            if c not in fac.columns and (sensors is None or set(depends.get(c, ())) & set(sensors))
        ]
        if not other:
            continue
        # gain form: the columns that depend on one sensor (or one set of sensors) share a gain
        groups: dict[tuple[str, ...], list[int]] = {}
        for i, c in enumerate(other):
            groups.setdefault(depends.get(c, (f"column {c}",)), []).append(i)
        scale = torch.ones(len(other), dtype=torch.float64)
        shift = torch.zeros(len(other), dtype=torch.float64)
        var_scale = torch.ones(len(other), dtype=torch.float64)
        for _ in range(n_iter):
            stats = torch.zeros(7, len(other), dtype=torch.float64)  # n, w, w mu, w mu^2, w x, w mu x, w x^2
            for k, place, xs, a, b, f0, f1 in parts:
                if k != key:
                    continue
                if xs.shape[0] < shortest[place]:  # a segment the place model cannot explain
                    continue
                model = place_models[place]
                seen = xs.clone()
                seen[f0:f1, fac.columns] = float("nan")
                seen[f0:f1, other] = (seen[f0:f1, other] - shift) / scale
                gamma = model.posteriors(seen.to(model.dtype)[None], missing="marginalise").state_posteriors[0]
                g = gamma[a:b].to(torch.float64)  # (T, N)
                mu, var = (m[:, other] for m in moments[place])
                xo = xs[a:b][:, other]
                gw, gmu = g @ (1.0 / var), g @ (mu / var)  # (T, S)
                stats += torch.stack(
                    [
                        g.sum(1, keepdim=True).expand_as(gw),
                        gw,
                        gmu,
                        g @ (mu**2 / var),
                        gw * xo,
                        gmu * xo,
                        gw * xo**2,
                    ]
                ).sum(1)
            n, sw, swm, swmm, swx, swmx, swxx = stats
            if float(n.max()) <= 0:
                break
            prior = tau / n.clamp_min(1.0)  # tau frames of x = mu
            if zero is not None:  # a gain about the zero reading: b = (1 - a) z
                z = zero[other]
                # sum w (x - z)(mu - z) and sum w (mu - z)^2 from the same sums
                sxm = swmx - z * swx - z * swm + z**2 * sw
                smm = swmm - 2 * z * swm + z**2 * sw
                scale = torch.ones(len(other), dtype=torch.float64)
                for idx in groups.values():
                    num, den = (sxm + prior * smm)[idx].sum(), ((1 + prior) * smm)[idx].sum()
                    if float(den) > 1e-12:
                        scale[idx] = float((num / den).clamp(0.05, 20.0))
                shift = (1 - scale) * z
                resid = (
                    swxx
                    - 2 * scale * swmx
                    - 2 * shift * swx
                    + scale**2 * swmm
                    + 2 * scale * shift * swm
                    + shift**2 * sw
                )
                var_scale = (resid / n).clamp_min(1.0)
                continue
            sx, smx = swx + prior * swm, swmx + prior * swmm
            pw, pwm, pwmm = sw * (1 + prior), swm * (1 + prior), swmm * (1 + prior)
            det = pwmm * pw - pwm**2
            ok = det > 1e-9 * pwmm * pw
            scale = torch.where(ok, (smx * pw - sx * pwm) / torch.where(ok, det, 1.0), 1.0).clamp(0.05, 20.0)
            shift = (sx - scale * pwm) / pw
            resid = (
                swxx - 2 * scale * swmx - 2 * shift * swx + scale**2 * swmm + 2 * scale * shift * swm + shift**2 * sw
            )
            var_scale = (resid / n).clamp_min(1.0)
        out[key] = FaultFactor(
            fac.kind,
            fac.sensor,
            list(fac.columns),
            fac.mean,
            fac.var,
            fac.n_frames,
            other,
            shift.numpy(),
            var_scale.numpy(),
            scale.numpy(),
        )
    return out


@torch.no_grad()
def adapt_fault_models(
    pair_models: Mapping[str, HMM2],
    place_models: Mapping[str, HMM2],
    factors: Mapping[tuple[str, str], FaultFactor],
    runs: Sequence[Run],
    pipeline,
    track: str,
    kinds: Sequence[str],
    tau: float,
    skip_frames: int = 2,
) -> dict[str, int]:
    """MAP adaptation (in place) of the means of the pair models of fault ``kinds`` to the
    faulty frames of ``runs`` (their ``meta["faults"]`` truth and ``track`` situations), on the
    columns outside each factor's own (a broken wheel also changes how the rover moves, and so
    what the other sensors read in each situation). Every situation segment of a run that
    overlaps a fault of ``kinds`` is aligned with its clean situation model, the factor's columns
    marginalised (state posteriors gamma); over the faulty frames of the segment (from the
    fault's ``skip_frames``-th on), each state's mean becomes ``(sum gamma x + tau mu) /
    (sum gamma + tau)``: the prior ``mu`` (the pair model's mean) weighs as ``tau`` frames, and
    every component of a state moves by its state's shift (a segment shorter than its place
    model's shortest path is left out). Returns pair label -> faulty frames
    used (labels absent: none found)."""
    if not (isinstance(tau, (int, float)) and not isinstance(tau, bool) and tau > 0 and math.isfinite(tau)):
        raise ValueError(f"tau: expected a positive number of frames, got {tau!r}")
    if isinstance(skip_frames, bool) or not isinstance(skip_frames, int) or skip_frames < 0:
        raise ValueError(f"skip_frames: expected an integer >= 0, got {skip_frames!r}")
    unknown = sorted(set(kinds) - set(EVENT_FAULTS))
    if unknown:
        raise ValueError(f"kinds: {unknown} are not event faults {list(EVENT_FAULTS)}")
    s0: dict[str, torch.Tensor] = {}
    s1: dict[str, torch.Tensor] = {}
    used: dict[str, int] = {}
    shortest = {place: model.min_length() or math.inf for place, model in place_models.items()}
    for x, seg, place, f, (a, b), _ in _faulty_segments(runs, pipeline, track, kinds, skip_frames):
        label = fault_label(place, str(f["kind"]), str(f["sensor"]))
        fac = factors.get((str(f["kind"]), str(f["sensor"])))
        if label not in pair_models or place not in place_models or fac is None or b <= a:
            continue
        if min(seg.end, x.shape[0]) - seg.start < shortest[place]:  # a segment the place model cannot explain
            continue
        model = place_models[place]
        part = x[seg.start : seg.end].to(model.dtype).clone()
        part[:, fac.columns] = float("nan")
        gamma = model.posteriors(part[None], missing="marginalise").state_posteriors[0]
        g = gamma[a - seg.start : b - seg.start].to(torch.float64)
        s0[label] = s0.get(label, 0) + g.sum(0)
        s1[label] = s1.get(label, 0) + g.T @ x[a:b]
        used[label] = used.get(label, 0) + (b - a)
    for label, n in s0.items():
        pair = pair_models[label]
        em = pair.emission
        kind, sensor = split_fault_label(label)[1:]
        fac = factors[(kind, sensor)]
        other = [c for c in range(em.n_features) if c not in fac.columns]
        w = em.weights.detach().to(torch.float64)  # (N, M)
        mu = (w[..., None] * em.means.detach().to(torch.float64)).sum(1)  # (N, D) state means
        new = (s1[label] + tau * mu) / (n[:, None] + tau)
        delta = (new - mu)[:, other]
        em.means[:, :, other] += delta[:, None, :].to(em.means.dtype)
    return used


@torch.no_grad()
def enter_anywhere(model: HMM2) -> HMM2:
    """``model`` (in place) made enterable in every state, uniformly, so that a fault starting
    inside a place enters the pair model where the place is rather than at its first state:
    ``start`` uniform over the states, and the first step out of a state j that was not a start
    state takes the model's own second-order step out of the pair (j, j) (its exit included)."""
    probs = model.transition_probs()
    s = model.structure_on(model.device)
    was_start = model.start_mask.clone()
    pairs, triples = s.pairs.long(), s.triples.long()
    n = model.n_states
    trans1, exit1 = probs.trans1.clone(), probs.exit1.clone()
    for j in range(n):
        if bool(was_start[j]):
            continue
        same = torch.nonzero((pairs[:, 0] == j) & (pairs[:, 1] == j)).flatten()
        if same.numel() == 0:
            raise ValueError(f"model: state {j} has no self-loop pair to take a first step from")
        pair = int(same[0])
        row = torch.zeros(n, dtype=trans1.dtype, device=trans1.device)
        from_pair = s.src.long() == pair
        row.index_add_(0, triples[from_pair, 2], probs.trans2[from_pair])
        trans1[j] = row
        if model.end == "exit":
            exit1[j] = probs.exit2[pair]
    model.start_mask.fill_(True)
    start = torch.full((n,), 1.0 / n, dtype=probs.start.dtype, device=probs.start.device)
    model.write_transitions(type(probs)(start, trans1, probs.trans2, exit1, probs.exit2))
    return model


@torch.no_grad()
def side_exits(model: HMM2, prob: float) -> HMM2:
    """``model`` (``end="exit"``, in place) made leavable from every state: each state and pair
    that had no exit gets one of probability ``prob``, its moves scaled by ``1 - prob``; the
    learned exits stay. With :func:`enter_anywhere` pair models, a fault starting inside a place
    then switches to the pair model near the place's state instead of first running the place
    to its last state."""
    if model.end != "exit":
        raise ValueError(f"model: side exits need end='exit', got {model.end!r}")
    if not (isinstance(prob, (int, float)) and not isinstance(prob, bool) and 0.0 < prob < 1.0):
        raise ValueError(f"prob: expected a probability in (0, 1), got {prob!r}")
    probs = model.transition_probs()
    s = model.structure_on(model.device)
    new1 = ~model.exit1_mask.clone()
    new2 = ~model.exit2_mask.clone()
    trans1 = torch.where(new1[:, None], probs.trans1 * (1.0 - prob), probs.trans1)
    exit1 = torch.where(new1, torch.full_like(probs.exit1, prob), probs.exit1)
    src = s.src.long()
    trans2 = torch.where(new2[src], probs.trans2 * (1.0 - prob), probs.trans2)
    exit2 = torch.where(new2, torch.full_like(probs.exit2, prob), probs.exit2)
    model.exit1_mask.fill_(True)
    model.exit2_mask.fill_(True)
    model.write_transitions(type(probs)(probs.start, trans1, trans2, exit1, exit2))
    return model


def fault_factor_models(
    place_models: Mapping[str, HMM2],
    factors: Mapping[tuple[str, str], FaultFactor],
    anywhere: bool = False,
) -> dict[str, HMM2]:
    """Pair label -> the pair's model for every place of ``place_models`` and every factor: a
    copy of the place model whose emission, in every state and component, has the factor's
    mean and variance on the factor's columns (diagonal Gaussian mixtures: the density is then
    exactly the place's marginal over the other columns times the factor's density); on the
    factor's ``shift_columns`` the place's means ``mu`` become ``scale * mu + shift`` and its
    variances scale by its ``var_scale``. ``anywhere``: the pair models are enterable in every state (:func:`enter_anywhere`)."""
    out: dict[str, HMM2] = {}
    for place, model in place_models.items():
        em = model.emission
        if not isinstance(em, GaussianMixture) or em.covariance_type != "diag":
            raise ValueError(f"place_models: {place!r} needs a diagonal GaussianMixture emission for fault factors")
        for (kind, sensor), fac in factors.items():
            if max([*fac.columns, *fac.shift_columns]) >= em.n_features:
                raise ValueError(
                    f"factors: ({kind}, {sensor}) columns {fac.columns + list(fac.shift_columns)} "
                    f"beyond {em.n_features} features"
                )
            pair = copy.deepcopy(model)
            cols = torch.as_tensor(fac.columns)
            with torch.no_grad():
                pair.emission.means[:, :, cols] = torch.as_tensor(fac.mean, dtype=em.means.dtype)
                pair.emission.log_var[:, :, cols] = torch.as_tensor(np.log(fac.var), dtype=em.log_var.dtype)
                if len(fac.shift_columns):
                    sc = torch.as_tensor(fac.shift_columns)
                    if len(fac.scale):
                        pair.emission.means[:, :, sc] *= torch.as_tensor(fac.scale, dtype=em.means.dtype)
                    pair.emission.means[:, :, sc] += torch.as_tensor(fac.shift, dtype=em.means.dtype)
                    pair.emission.log_var[:, :, sc] += torch.as_tensor(np.log(fac.var_scale), dtype=em.log_var.dtype)
            if anywhere:
                enter_anywhere(pair)
            out[fault_label(place, kind, sensor)] = pair
    return out


@torch.no_grad()
def with_onset_components(
    models: Mapping[str, HMM2],
    factors: Mapping[tuple[str, str], FaultFactor],
    kinds: Sequence[str],
    weight: float = 0.01,
    var: float = 1e4,
) -> dict[str, HMM2]:
    """Copies of ``models`` (place and pair labels, diagonal Gaussian mixtures of M components)
    with 2M components each, so that a pair model can take the frame where its fault starts: a
    sensor that dies jumps to its dead reading, and the jump (a derivative far out of every
    density, the factor's narrowest of all) would otherwise be taken by whichever clean place
    pays least for it, and the decoder leave the true place to reach it. In the pair models of
    fault ``kinds``, each component ``c`` (weight ``w``) becomes ``c`` with weight ``(1 - weight)
    w`` and an onset twin with weight ``weight * w`` whose variance on the factor's columns is
    ``var`` (feature units); every other model's components are doubled with half their weights,
    its densities unchanged, so that every member has the same number of components."""
    unknown = sorted(set(kinds) - set(EVENT_FAULTS))
    if unknown:
        raise ValueError(f"kinds: {unknown} are not event faults {list(EVENT_FAULTS)}")
    if not (isinstance(weight, (int, float)) and not isinstance(weight, bool) and 0.0 < weight < 1.0):
        raise ValueError(f"weight: expected a probability in (0, 1), got {weight!r}")
    if not (isinstance(var, (int, float)) and not isinstance(var, bool) and var > 0 and math.isfinite(var)):
        raise ValueError(f"var: expected a positive variance, got {var!r}")
    out: dict[str, HMM2] = {}
    for label, model in models.items():
        em = model.emission
        if not isinstance(em, GaussianMixture) or em.covariance_type != "diag":
            raise ValueError(f"models: {label!r} needs a diagonal GaussianMixture emission for onset components")
        _, kind, sensor = split_fault_label(label)
        fac = factors.get((kind, sensor)) if kind in kinds else None
        n, m, d = em.means.shape
        log_w = em.log_weights.detach()
        new = GaussianMixture(n, 2 * m, d, covariance_type="diag", dtype=em.dtype, device=em.means.device)
        log_var = torch.cat([em.log_var.detach(), em.log_var.detach()], 1)
        if fac is None:
            logits = torch.cat([log_w, log_w], 1)
        else:
            logits = torch.cat([log_w + math.log1p(-weight), log_w + math.log(weight)], 1)
            log_var[:, m:, torch.as_tensor(fac.columns)] = math.log(var)
        new.weight_logits.copy_(logits)
        new.means.copy_(torch.cat([em.means.detach(), em.means.detach()], 1))
        new.log_var.copy_(log_var)
        doubled = copy.deepcopy(model)
        doubled.emission = new
        out[label] = doubled
    return out
