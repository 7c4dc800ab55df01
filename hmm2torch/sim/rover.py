"""Outdoor rover simulator (experiment 2): a Marsokhod-like six-wheeled rover in a 20 x 20 m sandbox.

Terrain: smooth Gaussian hills (one big ~1 m, three small 0.3-0.5 m) plus per-run rocks placed under
one wheel track (small / big heights overlap a little around 15 cm), unlabelled flat rocks, holes
and gravel roughness as noise. The rover drives straight runs (3-20 m) at a constant speed per run;
each wheel follows the terrain. Sensors: roll and pitch (deg), six wheel currents (A; order lf, lm,
lr, rf, rm, rr). The right-rear wheel rolls passively (broken gear): it draws no load current.
Wheel current = rolling resistance + slope term, scaled by the wheel's load (load transfer with
roll and pitch), plus correlated (AR(1)) noise and spikes. ``noise_scale`` scales every noise
source (0: no noise, no flat rocks / holes, no roughness).

Labels (track ``global``): ``small_rock_left``, ``small_rock_right``, ``big_rock_left`` from the first
wheel contact to the last wheel leaving the rock; ``small_hill`` / ``big_hill`` while an axle is on
the hill above 15 % of its height; ``level_ground`` elsewhere.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from collections.abc import Mapping
from typing import Any

import numpy as np

from hmm2torch.corpora.core import Corpus, Run, SensorSpec, fill_track
from hmm2torch.sim.common import corpus_config, simulate_splits, split_ids
from hmm2torch.sim.faults import (
    WHEEL_KINDS,
    Fault,
    RoverFaultConfig,
    apply_sensor_faults,
    check_targets,
    draw_faults,
    fault_rng,
    faults_record,
    select_faulty_runs,
)

LABELS = ["level_ground", "small_rock_left", "small_rock_right", "big_rock_left", "small_hill", "big_hill"]
WHEELS = ["lf", "lm", "lr", "rf", "rm", "rr"]


@dataclass
class RoverConfig:
    """Sandbox, rover and noise settings (m, s, A, deg)."""

    box: float = 20.0
    hills: list[list[float]] = field(
        default_factory=lambda: [  # x, y, height, sigma
            [12.5, 12.0, 1.0, 1.8],
            [5.0, 14.5, 0.4, 1.0],
            [14.5, 4.5, 0.35, 0.9],
            [5.0, 5.0, 0.5, 1.1],
        ]
    )
    big_hill_min: float = 0.7
    hill_label_frac: float = 0.15
    p_hill_run: float = 0.5
    min_length: float = 3.0
    max_length: float = 20.0
    speed_range: list[float] = field(default_factory=lambda: [0.08, 0.2])
    frame_period: float = 0.2
    axle_offset: float = 0.65
    half_track: float = 0.5
    wheel_radius: float = 0.17
    small_rock_height: list[float] = field(default_factory=lambda: [0.06, 0.16])
    big_rock_height: list[float] = field(default_factory=lambda: [0.14, 0.28])
    rock_radius: list[float] = field(default_factory=lambda: [0.1, 0.22])
    max_rocks: int = 4
    rock_spacing: float = 2.8
    flat_rock_rate: float = 1.0
    roughness: float = 0.004
    rolling_current: float = 1.2
    slope_current: float = 5.0
    load_pitch: float = 1.5
    load_roll: float = 1.5
    passive_wheel: str = "rr"
    current_ar: float = 0.95
    current_corr_noise: float = 0.12
    current_white_noise: float = 0.05
    spike_rate: float = 0.004
    spike_amp: list[float] = field(default_factory=lambda: [1.0, 3.0])
    attitude_noise_deg: float = 0.25
    noise_scale: float = 1.0


def rover_sensors() -> list[SensorSpec]:
    return [SensorSpec("roll", "deg", -45.0, 45.0), SensorSpec("pitch", "deg", -45.0, 45.0)] + [
        SensorSpec(f"current_{w}", "A", 0.0, 20.0) for w in WHEELS
    ]


def _bump(q: np.ndarray) -> np.ndarray:
    return np.where(q < 1.0, np.cos(0.5 * np.pi * np.minimum(q, 1.0)) ** 2, 0.0)


def _hill_height(cfg: RoverConfig, px: np.ndarray, py: np.ndarray) -> np.ndarray:
    """(K, ...) height of each hill at points px, py."""
    return np.stack([h * np.exp(-((px - x) ** 2 + (py - y) ** 2) / (2 * s * s)) for x, y, h, s in cfg.hills])


def _draw_path(cfg: RoverConfig, rng: np.random.Generator):
    """Start point, heading, length and the crossed hill (or -1) of one straight run."""
    margin = 0.8
    hill_run = rng.random() < cfg.p_hill_run
    for _ in range(5000):
        if hill_run:
            k = int(rng.integers(len(cfg.hills)))
            hx, hy, hh, hs = cfg.hills[k]
            head = rng.uniform(-np.pi, np.pi)
            off = rng.normal(0.0, 0.25 * hs)
            cx, cy = hx - off * math.sin(head), hy + off * math.cos(head)
            half = hs * math.sqrt(2 * math.log(1 / cfg.hill_label_frac)) + cfg.axle_offset + 0.5
            length = rng.uniform(min(cfg.max_length, max(cfg.min_length, 2 * half + 2.0)), cfg.max_length)
            before = rng.uniform(half, length - half) if length > 2 * half else length / 2
            sx, sy = cx - before * math.cos(head), cy - before * math.sin(head)
        else:
            k = -1
            head = rng.uniform(-np.pi, np.pi)
            length = rng.uniform(cfg.min_length, cfg.max_length)
            sx, sy = rng.uniform(margin, cfg.box - margin, size=2)
        ex, ey = sx + length * math.cos(head), sy + length * math.sin(head)
        if not (
            margin <= min(sx, ex)
            and max(sx, ex) <= cfg.box - margin
            and margin <= min(sy, ey)
            and max(sy, ey) <= cfg.box - margin
        ):
            continue
        s = np.linspace(0, length, 200)
        hills = _hill_height(cfg, sx + s * math.cos(head), sy + s * math.sin(head)).max(axis=1)
        peaks = np.array([h for _, _, h, _ in cfg.hills])
        others = np.delete(hills / peaks, k) if k >= 0 else hills / peaks
        if np.all(others < 0.08) and (k < 0 or hills[k] / peaks[k] > 0.6):
            return sx, sy, head, length, k
    raise RuntimeError("could not draw a rover path; sandbox too crowded")


def _ar1(rng: np.random.Generator, n: int, m: int, phi: float, std: float) -> np.ndarray:
    """(n, m) stationary AR(1) noise with marginal std ``std``."""
    e = rng.standard_normal((n, m)) * std * math.sqrt(1 - phi * phi)
    out = np.empty((n, m))
    out[0] = rng.standard_normal(m) * std
    for t in range(1, n):
        out[t] = phi * out[t - 1] + e[t]
    return out


def _wheel_motion(
    wheel_faults: list[Fault], cx: np.ndarray, cy: np.ndarray, s: np.ndarray, head: float, step: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Centre x, y, heading and travelled distance (T,) of a run whose wheel faults slow the rover
    down (their speed factors multiply) and turn it towards the faulty wheel's side; the planned
    straight line ``cx, cy, s`` (T,) up to the first fault's onset."""
    n = len(cx)
    factor, turn = np.ones(n), np.zeros(n)  # per frame: speed factor, turn rate (rad per m)
    for f in wheel_faults:
        side = 1.0 if f.params["wheel"].startswith("l") else -1.0  # left wheel: turn left (ccw)
        factor[f.start : f.end] *= f.params["speed_factor"]
        turn[f.start : f.end] += side * math.radians(f.params["turn_deg_per_m"])
    onset = min(f.start for f in wheel_faults)
    ds = step * factor[:-1]  # distance from frame t to t + 1
    heading = np.full(n, head)
    heading[onset + 1 :] = head + np.cumsum(turn[onset:-1] * ds[onset:])
    s, cx, cy = s.copy(), cx.copy(), cy.copy()
    s[onset + 1 :] = s[onset] + np.cumsum(ds[onset:])
    cx[onset + 1 :] = cx[onset] + np.cumsum(ds[onset:] * np.cos(heading[onset:-1]))
    cy[onset + 1 :] = cy[onset] + np.cumsum(ds[onset:] * np.sin(heading[onset:-1]))
    return cx, cy, heading, s


def _hill_interval(cfg: RoverConfig, hill_k: int, hill_axle: np.ndarray) -> list[tuple[int, int, str]]:
    """The labelled interval of the crossed hill (none when no axle climbs it)."""
    if hill_k < 0:
        return []
    hh = cfg.hills[hill_k][2]
    on = np.flatnonzero((hill_axle[hill_k] >= cfg.hill_label_frac * hh).any(axis=1))
    if len(on) == 0:
        return []
    return [(int(on[0]), int(on[-1]) + 1, "big_hill" if hh >= cfg.big_hill_min else "small_hill")]


def simulate_run(
    cfg: RoverConfig,
    seed: int,
    index: int,
    run_id: str,
    faults: RoverFaultConfig | None = None,
    faulty: bool = False,
) -> Run:
    """One straight run; its random stream is derived from (seed, index) only. With ``faulty``
    (and ``faults`` enabled) faults drawn from the run's own fault stream are injected and recorded
    in ``meta["faults"]``; a run of a corpus with faults enabled but not ``faulty`` records none."""
    rng = np.random.default_rng([seed, index])
    ns = cfg.noise_scale
    sx, sy, head, length, hill_k = _draw_path(cfg, rng)
    speed = rng.uniform(*cfg.speed_range)
    step = speed * cfg.frame_period
    n = int(math.floor(length / step)) + 1
    time = np.arange(n) * cfg.frame_period
    drawn: list[Fault] = []
    if faults is not None and faults.enabled and faulty:
        driven = [w for w in WHEELS if w != cfg.passive_wheel and (not faults.wheels or w in faults.wheels)]
        drawn = draw_faults(
            faults,
            fault_rng(seed, index, faults),
            n,
            cfg.frame_period,
            rover_sensors(),
            {w: f"current_{w}" for w in driven},
        )
    wheel_faults = [f for f in drawn if f.kind in WHEEL_KINDS]
    s = np.arange(n) * step  # travelled distance of the rover centre
    cx, cy = sx + s * math.cos(head), sy + s * math.sin(head)
    axle = np.array([cfg.axle_offset, 0.0, -cfg.axle_offset] * 2)  # lf lm lr rf rm rr
    lat = np.array([cfg.half_track] * 3 + [-cfg.half_track] * 3)
    hill_axle = _hill_height(cfg, cx[:, None] + axle[:3] * math.cos(head), cy[:, None] + axle[:3] * math.sin(head))
    # the world (rocks) is laid out along the planned straight line
    intervals = _hill_interval(cfg, hill_k, hill_axle)
    level = np.ones(n, dtype=bool)  # rocks keep 1 m clear of the labelled hill
    if intervals:
        a, b, _ = intervals[0]
        level[max(0, a - int(1.0 / step)) : b + int(1.0 / step)] = False
    if wheel_faults:  # the motion the faults make; the labels follow it
        cx, cy, heading, s = _wheel_motion(wheel_faults, cx, cy, s, head, step)
        cos_h, sin_h = np.cos(heading)[:, None], np.sin(heading)[:, None]
        hill_axle = _hill_height(cfg, cx[:, None] + axle[:3] * cos_h, cy[:, None] + axle[:3] * sin_h)
        intervals = _hill_interval(cfg, hill_k, hill_axle)
    else:
        heading = np.full(n, head)
        cos_h, sin_h = math.cos(head), math.sin(head)
    wx = cx[:, None] + axle * cos_h - lat * sin_h
    wy = cy[:, None] + axle * sin_h + lat * cos_h
    z = _hill_height(cfg, wx, wy).sum(axis=0)  # (T, 6)
    # rocks along the path, on level ground, under the left or right track
    rocks = []
    target = int(rng.integers(1, cfg.max_rocks + 1)) if hill_k < 0 else int(rng.integers(0, cfg.max_rocks))
    for _ in range(20):
        if len(rocks) >= target:
            break
        kind = ["small_rock_left", "small_rock_right", "big_rock_left"][int(rng.integers(3))]
        pos = rng.uniform(1.3, max(1.3, length - 1.3))
        i = min(int(pos / step), n - 1)
        if length < 2.6 or not level[max(0, i - int(1.3 / step)) : i + int(1.3 / step) + 1].all():
            continue
        if any(abs(pos - p) < cfg.rock_spacing for p, *_ in rocks):
            continue
        height = rng.uniform(*(cfg.big_rock_height if kind.startswith("big") else cfg.small_rock_height))
        radius = rng.uniform(*cfg.rock_radius)
        side = 1.0 if kind.endswith("left") else -1.0
        rocks.append((pos, side * cfg.half_track + rng.normal(0, 0.04), height, radius, kind))
    if ns > 0:
        for _ in range(rng.poisson(cfg.flat_rock_rate * ns)):
            pos = rng.uniform(0, length)
            h = rng.uniform(0.02, 0.05) * (1 if rng.random() < 0.6 else -1)
            rocks.append((pos, rng.choice([-1, 1]) * cfg.half_track, h, rng.uniform(0.15, 0.4), None))
    if wheel_faults:  # each wheel along and across the planned line (where the rocks lie)
        along = (wx - sx) * math.cos(head) + (wy - sy) * math.sin(head)
        across = -(wx - sx) * math.sin(head) + (wy - sy) * math.cos(head)
    else:
        along, across = s[:, None] + axle, lat  # (T, 6) distance of each wheel along the path
    for pos, lat_r, h, r, kind in rocks:
        reach = r + cfg.wheel_radius
        q = np.hypot(along - pos, across - lat_r) / reach
        z = z + h * _bump(q)
        if kind is not None:
            under = np.abs(along - pos) < reach
            if wheel_faults:  # a rover turned away from the rock passes beside it
                under &= np.abs(across - lat_r) < reach
            contact = np.flatnonzero(under.any(axis=1))
            if len(contact):
                intervals.append((int(contact[0]), int(contact[-1]) + 1, kind))
    if ns > 0 and cfg.roughness > 0:  # gravel: the same bumps pass under front, middle, rear wheels
        grid = np.arange(-1.0, length + 1.0, 0.02)
        for side_cols in ([0, 1, 2], [3, 4, 5]):
            rough = _ar1(rng, len(grid), 1, 0.8, cfg.roughness * ns)[:, 0]
            z[:, side_cols] += np.interp(along[:, side_cols], grid, rough)
    # attitude
    z_left, z_right = z[:, :3].mean(axis=1), z[:, 3:].mean(axis=1)
    z_front, z_rear = z[:, [0, 3]].mean(axis=1), z[:, [2, 5]].mean(axis=1)
    roll = np.degrees(np.arctan2(z_left - z_right, 2 * cfg.half_track))
    pitch = np.degrees(np.arctan2(z_front - z_rear, 2 * cfg.axle_offset))
    # currents: load-weighted rolling resistance + slope under each wheel
    if n <= 1:
        slope = np.zeros_like(z)
    elif wheel_faults:
        slope = np.gradient(z, s, axis=0)
    else:
        slope = np.gradient(z, step, axis=0)
    fr = np.array([1.0, 0.0, -1.0] * 2)  # +1 front, -1 rear
    lr = np.array([1.0] * 3 + [-1.0] * 3)  # +1 left
    load = (
        1.0
        - cfg.load_pitch * np.sin(np.radians(pitch))[:, None] * fr
        - cfg.load_roll * np.sin(np.radians(roll))[:, None] * lr
    )
    load = np.clip(load, 0.2, None)
    passive = WHEELS.index(cfg.passive_wheel)
    current = load * (cfg.rolling_current + cfg.slope_current * slope) * (6.0 / 5.0)
    if wheel_faults:
        current *= _wheel_shares(faults, wheel_faults, n, passive)
    current = np.maximum(current, 0.1)
    current[:, passive] = 0.05
    if ns > 0:
        current += _ar1(rng, n, 6, cfg.current_ar, cfg.current_corr_noise * ns)
        current += rng.standard_normal((n, 6)) * cfg.current_white_noise * ns
        spikes = rng.random((n, 6)) < cfg.spike_rate * ns
        for t, w in zip(*np.nonzero(spikes)):
            current[t : t + int(rng.integers(1, 4)), w] += rng.uniform(*cfg.spike_amp)
        current[:, passive] = 0.05 + np.abs(rng.standard_normal(n)) * 0.02 * ns
        roll = roll + rng.standard_normal(n) * cfg.attitude_noise_deg * ns
        pitch = pitch + rng.standard_normal(n) * cfg.attitude_noise_deg * ns
    f_rng = fault_rng(seed, index, faults, part=1) if wheel_faults else None
    for f in wheel_faults:  # the faulty wheel's own motor: stalled or idle
        w, m = WHEELS.index(f.params["wheel"]), f.end - f.start
        if f.kind == "wheel_stuck":
            current[f.start : f.end, w] = f.params["current"] + f_rng.standard_normal(m) * 0.1 * ns
        else:
            current[f.start : f.end, w] = 0.05 + np.abs(f_rng.standard_normal(m)) * 0.02 * ns
    current = np.clip(current, 0.0, 20.0)
    frames = np.column_stack([roll, pitch, current])
    meta: dict[str, Any] = {
        "speed": round(float(speed), 6),
        "length": round(float(length), 6),
        "hill": int(hill_k),
        "rocks": [[round(float(v), 4) for v in r[:4]] + [r[4]] for r in rocks if r[4] is not None],
    }
    if faults is not None and faults.enabled:
        frames, meta["faults"] = apply_sensor_faults(frames, time, cfg.frame_period, rover_sensors(), drawn)
    return Run(
        run_id=run_id,
        frames=frames,
        time=time,
        sensors=rover_sensors(),
        tracks={"global": fill_track(sorted(intervals), n, "level_ground")},
        aux={"x": cx, "y": cy, "heading": heading, "z": z.mean(axis=1), "distance": s},
        aux_units={"x": "m", "y": "m", "heading": "rad", "z": "m", "distance": "m"},
        meta=meta,
    )


def _wheel_shares(cfg: RoverFaultConfig, wheel_faults: list[Fault], n: int, passive: int) -> np.ndarray:
    """(T, 6) factors on the load currents: while a wheel is broken (stuck) the other driven wheels
    carry its share of the rolling resistance (plus the drag of the locked wheel)."""
    shares = np.ones((n, 6))
    driven = [j for j in range(6) if j != passive]
    for f in wheel_faults:
        w = WHEELS.index(f.params["wheel"])
        extra = cfg.wheel_stuck_drag if f.kind == "wheel_stuck" else 0.0
        others = [j for j in driven if j != w]
        shares[f.start : f.end, others] *= (len(driven) + extra) / max(len(others), 1)
    return shares


def simulate_corpus(
    n_train: int = 50,
    n_test: int = 40,
    seed: int = 0,
    noise_scale: float = 1.0,
    name: str = "rover",
    faults: RoverFaultConfig | Mapping[str, Any] | None = None,
    **settings: Any,
) -> Corpus:
    """The rover corpus: ``n_train`` + ``n_test`` straight runs; ``faults`` (off by default, see
    :mod:`hmm2torch.sim.faults`) injects sensor and wheel faults into some of them."""
    cfg = corpus_config(RoverConfig, "rover", n_train, n_test, noise_scale, settings)
    if cfg.passive_wheel not in WHEELS:
        raise ValueError(f"passive_wheel: {cfg.passive_wheel!r} not in {WHEELS}")
    fcfg = RoverFaultConfig.from_value(faults)
    check_targets(fcfg, [s.name for s in rover_sensors()], [w for w in WHEELS if w != cfg.passive_wheel])
    faulty = select_faulty_runs(fcfg, int(seed), split_ids(n_train, n_test))
    runs, splits = simulate_splits(
        n_train,
        n_test,
        lambda i, k, run_id: simulate_run(cfg, int(seed), i, run_id, fcfg, run_id in faulty),
    )
    generator: dict[str, Any] = {
        "target": "hmm2torch.sim.rover.simulate_corpus",
        "n_train": n_train,
        "n_test": n_test,
        "settings": asdict(cfg),
    }
    if fcfg.enabled:
        generator["faults"] = faults_record(fcfg)
    return Corpus(
        name=name,
        sensors=rover_sensors(),
        label_sets={"global": list(LABELS)},
        runs=runs,
        splits=splits,
        generator=generator,
        seed=int(seed),
        frame_period=cfg.frame_period,
        aux_units={"x": "m", "y": "m", "heading": "rad", "z": "m", "distance": "m"},
    )
