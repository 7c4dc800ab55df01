"""Indoor corridor simulator (experiment 1): a Nomad200-like robot with a 16-sonar ring.

World coordinates: the corridor runs along x in [0, length], walls at y = +-width/2 ("north" wall
y > 0). Forward passes drive +x (north wall on the robot's left), reverse passes drive -x (north
wall on its right, start and end corners swapped). Beyond both ends lies a hall (the corners).

Sonar i points at ``i * 22.5`` degrees counter-clockwise from the heading (0 front, 4 left,
8 back, 12 right); each beam is cast as ``n_rays`` rays across ``beam_deg``; ranges are in inches,
clipped to [17, 255]. Specular surfaces echo with a probability that falls with the angle of
incidence; corners, jambs and people echo always; a beam with no echo reads a multipath range
or the maximum; small range noise and rare crosstalk. ``noise_scale`` scales every noise source
(0: every surface echoes, no noise, no people, no heading/speed noise).

Labels per side (tracks ``left``, ``right``): a place starts when the forward-most side sensor's
axis meets the opening in the wall line and ends when the rear-most side sensor's axis leaves
it. Track ``global`` merges overlapping places of both sides (two open doors -> ``door_door``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from collections.abc import Mapping
from typing import Any

import numpy as np

from hmm2torch.corpora.core import Corpus, Run, Segment, SensorSpec, fill_track
from hmm2torch.sim.geometry import cast_circles, cast_segments, reflect
from hmm2torch.sim.common import corpus_config, simulate_splits, split_ids
from hmm2torch.sim.faults import (
    FaultConfig,
    apply_sensor_faults,
    check_targets,
    draw_faults,
    fault_rng,
    faults_record,
    select_faulty_runs,
)

INCH = 0.0254
SIDE_LABELS = {
    "left": ["corridor", "t_left", "open_door_left", "start_left", "end_left"],
    "right": ["corridor", "t_right", "open_door_right", "start_right", "end_right"],
}
PLACES = [
    "corridor",
    "t_left",
    "t_right",
    "open_door_left",
    "open_door_right",
    "start_left",
    "start_right",
    "end_left",
    "end_right",
    "door_door",
]
_KIND_NAME = {"door": "open_door", "t": "t", "start": "start", "end": "end"}
_BOTH_NAME = {"door": "door_door", "t": "t_both", "start": "start_both", "end": "end_both"}


def global_label_set() -> list[str]:
    """All labels of the ``global`` track: the ten places plus combinations of overlapping places."""
    kinds = ["t", "open_door", "start", "end"]
    combos = []
    for a in kinds:
        for b in kinds:
            name = f"{a}_left+{b}_right"
            if a == b:
                name = {"t": "t_both", "open_door": "door_door", "start": "start_both", "end": "end_both"}[a]
            if name not in combos:
                combos.append(name)
    return PLACES + [c for c in combos if c not in PLACES]


@dataclass
class IndoorConfig:
    """Settings of the indoor world, robot, sonar and corpus (lengths in m, angles in deg)."""

    length: float = 30.0
    width: float = 2.0
    door_width: float = 0.9
    doors_north: list[float] = field(default_factory=lambda: [4.0, 9.0, 19.5, 24.0])
    doors_south: list[float] = field(default_factory=lambda: [6.5, 9.1, 18.0, 21.5, 23.9])
    t_north: list[float] = field(default_factory=lambda: [14.0, 16.0])
    t_depth: float = 6.0  # how far the side corridor of the T-intersection reaches behind the wall
    door_width_spread: float = 0.0  # per pass and door: width uniform in door_width +- this (0: fixed)
    t_width_spread: float = 0.0  # per pass: T opening width uniform in its width +- this (0: fixed)
    shelves_north: list[float] = field(default_factory=lambda: [27.0])
    shelves_south: list[float] = field(default_factory=lambda: [12.0, 26.4])
    shelf_depth: float = 0.35
    shelf_length: float = 1.2
    room_depth: float = 3.5
    hall_north: list[float] = field(default_factory=lambda: [2.6, 2.0])  # hall half-widths (start x=0, end x=L)
    hall_south: list[float] = field(default_factory=lambda: [2.2, 3.0])
    hall_depth: float = 2.0
    p_open: float = 0.3
    p_partly: float = 0.25
    partly_range_deg: list[float] = field(default_factory=lambda: [20.0, 70.0])
    open_label_deg: float = 30.0
    min_open_doors: int = 4
    people_rate: float = 0.5
    robot_radius: float = 0.25
    speed: float = 0.4
    frame_period: float = 0.25
    start_offset: float = 0.7
    heading_noise_deg: float = 1.5
    steer_gain: float = 0.5
    n_rays: int = 7
    beam_deg: float = 23.6
    min_range_in: float = 17.0
    max_range_in: float = 255.0
    specular_deg: float = 20.0
    specular_power: float = 4.0
    edge_sensitivity: float = 0.6
    p_multipath: float = 0.5
    p_crosstalk: float = 0.01
    range_noise_in: float = 0.5
    range_noise_rel: float = 0.01
    noise_scale: float = 1.0


SONAR_ANGLES_DEG = np.arange(16) * 22.5


def sonar_sensors(cfg: IndoorConfig | None = None) -> list[SensorSpec]:
    cfg = cfg or IndoorConfig()
    return [
        SensorSpec(
            f"sonar_{i:02d}",
            "inch",
            cfg.min_range_in,
            cfg.max_range_in,
            float((a + 180.0) % 360.0 - 180.0),
            cfg.max_range_in,
        )
        for i, a in enumerate(SONAR_ANGLES_DEG)
    ]


# ----------------------------------------------------------------------------- world
@dataclass
class World:
    """segs (S, 4) walls; diffuse (S,) always-echoing surfaces; openings: (wall sign, x0, x1, kind, door id)."""

    segs: np.ndarray
    diffuse: np.ndarray
    openings: list[tuple[int, float, float, str, int]]


def _box_world(cfg: IndoorConfig, door_widths: np.ndarray | None = None) -> tuple[list, list, list]:
    """Static walls (without door leaves) and the door list [(sign, x0)]; ``door_widths`` (one per
    door, north then south) default to ``cfg.door_width``."""
    segs: list[tuple[float, float, float, float]] = []
    diffuse: list[bool] = []

    def add(x0, y0, x1, y1, is_diffuse=False):
        segs.append((x0, y0, x1, y1))
        diffuse.append(is_diffuse)

    half, L, th = cfg.width / 2, cfg.length, 0.1
    doors = [(+1, x) for x in cfg.doors_north] + [(-1, x) for x in cfg.doors_south]
    widths = np.full(len(doors), cfg.door_width) if door_widths is None else np.asarray(door_widths, float)
    n_north = len(cfg.doors_north)
    for sign, gaps_doors, dw, t_span, shelves, hall in [
        (+1, cfg.doors_north, widths[:n_north], cfg.t_north, cfg.shelves_north, cfg.hall_north),
        (-1, cfg.doors_south, widths[n_north:], [], cfg.shelves_south, cfg.hall_south),
    ]:
        yw = sign * half
        gaps = sorted([(x, x + w) for x, w in zip(gaps_doors, dw)] + ([tuple(t_span)] if t_span else []))
        pos = 0.0
        for g0, g1 in gaps:
            add(pos, yw, g0, yw)
            pos = g1
        add(pos, yw, L, yw)
        for x, w in zip(gaps_doors, dw):  # jambs, room, wall back faces
            y1, yd = yw + sign * th, yw + sign * (th + cfg.room_depth)
            add(x, yw, x, y1, True)
            add(x + w, yw, x + w, y1, True)
            r0, r1 = x - 0.6, x + w + 0.6
            add(r0, y1, x, y1)
            add(x + w, y1, r1, y1)
            add(r0, y1, r0, yd)
            add(r0, yd, r1, yd)
            add(r1, yd, r1, y1)
        if t_span:
            t0, t1 = t_span
            yd = yw + sign * cfg.t_depth
            add(t0, yw, t0, yd)
            add(t1, yw, t1, yd)
            add(t0, yd, t1, yd)
        for x in shelves:
            yf = yw - sign * cfg.shelf_depth
            add(x, yw, x, yf)
            add(x, yf, x + cfg.shelf_length, yf)
            add(x + cfg.shelf_length, yf, x + cfg.shelf_length, yw)
        for x_end, out, hw in [(0.0, -1.0, hall[0]), (L, +1.0, hall[1])]:
            yh = sign * hw
            x_back = x_end + out * cfg.hall_depth
            add(x_end, yw, x_end, yh)
            add(x_end, yh, x_back, yh)
            add(x_back, yh, x_back, 0.0)
    return segs, diffuse, doors


def draw_door_angles(cfg: IndoorConfig, rng: np.random.Generator) -> np.ndarray:
    """Opening angle (deg) of every door for one pass; at least ``min_open_doors`` labelled open."""
    n = len(cfg.doors_north) + len(cfg.doors_south)
    need = min(cfg.min_open_doors, n)
    for _ in range(1000):
        u = rng.random(n)
        partly = rng.uniform(*cfg.partly_range_deg, size=n)
        angles = np.where(u < cfg.p_open, 90.0, np.where(u < cfg.p_open + cfg.p_partly, partly, 0.0))
        if np.sum(angles >= cfg.open_label_deg) >= need:
            return angles
    raise ValueError(f"min_open_doors={cfg.min_open_doors}: cannot be met with p_open={cfg.p_open}")


def build_world(cfg: IndoorConfig, door_angles_deg: np.ndarray, door_widths: np.ndarray | None = None) -> World:
    """Walls for one pass (door leaves at the given angles, doors ``door_widths`` wide, default
    ``cfg.door_width``) and the labelled openings."""
    segs, diffuse, doors = _box_world(cfg, door_widths)
    half, th = cfg.width / 2, 0.1
    widths = np.full(len(doors), cfg.door_width) if door_widths is None else np.asarray(door_widths, float)
    openings: list[tuple[int, float, float, str, int]] = []
    for k, ((sign, x), ang, w) in enumerate(zip(doors, door_angles_deg, widths)):
        hinge = np.array([x, sign * (half + th)])
        a = math.radians(ang)
        tip = hinge + w * np.array([math.cos(a), sign * math.sin(a)])
        segs.append((hinge[0], hinge[1], tip[0], tip[1]))
        diffuse.append(False)
        if ang >= cfg.open_label_deg:
            openings.append((sign, x, x + w, "door", k))
    if cfg.t_north:
        openings.append((+1, cfg.t_north[0], cfg.t_north[1], "t", -1))
    for sign in (+1, -1):
        openings.append((sign, -np.inf, 0.0, "corner_lo", -1))
        openings.append((sign, cfg.length, np.inf, "corner_hi", -1))
    return World(np.asarray(segs, dtype=np.float64), np.asarray(diffuse, dtype=bool), openings)


# ----------------------------------------------------------------------------- sonar
def sonar_ranges(
    cfg: IndoorConfig,
    world: World,
    x: np.ndarray,
    y: np.ndarray,
    heading: np.ndarray,
    rng: np.random.Generator,
    people: np.ndarray | None = None,
) -> np.ndarray:
    """(T, 16) sonar ranges in inches for poses x, y, heading (T,) (m, m, rad).

    people: (T, P, 3) circles (x, y, radius), radius 0 where absent.
    """
    s = cfg.noise_scale
    n_frames = len(x)
    sensor_angle = heading[:, None] + np.radians(SONAR_ANGLES_DEG)[None, :]  # (T, 16)
    offsets = np.radians(np.linspace(-cfg.beam_deg / 2, cfg.beam_deg / 2, cfg.n_rays))
    ray_angle = sensor_angle[:, :, None] + offsets[None, None, :]  # (T, 16, J)
    origin = np.stack(
        [x[:, None] + cfg.robot_radius * np.cos(sensor_angle), y[:, None] + cfg.robot_radius * np.sin(sensor_angle)],
        axis=-1,
    )  # (T, 16, 2)
    origins = np.broadcast_to(origin[:, :, None, :], ray_angle.shape + (2,))
    dirs = np.stack([np.cos(ray_angle), np.sin(ray_angle)], axis=-1)
    hits = cast_segments(origins, dirs, world.segs)
    dist = hits.dist
    near_end = np.minimum(hits.u, 1 - hits.u) * hits.seg_len < 0.06
    strong = (world.diffuse[np.maximum(hits.seg, 0)] & (hits.seg >= 0)) | near_end
    if people is not None and people.shape[1] > 0:
        n_rays = 16 * cfg.n_rays
        pdist = cast_circles(origins.reshape(n_frames, n_rays, 2), dirs.reshape(n_frames, n_rays, 2), people).reshape(
            dist.shape
        )
        person = pdist < dist
        dist = np.where(person, pdist, dist)
        strong = strong | person
    inc = np.degrees(np.arccos(np.clip(hits.cos_inc, 0.0, 1.0)))
    p_echo = 1.0 / (1.0 + (inc / cfg.specular_deg) ** cfg.specular_power)
    sensitivity = np.exp(-0.5 * (offsets / (np.radians(cfg.beam_deg / 2) / max(cfg.edge_sensitivity, 1e-6))) ** 2)
    p_echo = np.where(strong, 1.0, p_echo * sensitivity[None, None, :])
    p_echo = p_echo**s if s > 0 else np.ones_like(p_echo)
    p_echo = np.where(np.isfinite(dist), p_echo, 0.0)
    u_beam = rng.random((n_frames, 16, 1))
    echo = u_beam < p_echo
    rng_m = np.where(echo, dist, np.inf).min(axis=2)  # (T, 16)
    max_m = cfg.max_range_in * INCH
    # multipath: a beam without a direct echo may return the two-leg path of its central ray
    centre = cfg.n_rays // 2
    no_echo = ~np.isfinite(rng_m)
    if s > 0 and no_echo.any():
        c_seg = hits.seg[:, :, centre]
        c_dist = hits.dist[:, :, centre]
        valid = no_echo & (c_seg >= 0) & (rng.random(no_echo.shape) < min(1.0, cfg.p_multipath * s))
        if valid.any():
            hit_pt = origin + dirs[:, :, centre] * np.where(np.isfinite(c_dist), c_dist, 0.0)[..., None]
            new_dir = reflect(dirs[:, :, centre][valid], world.segs, c_seg[valid])
            second = cast_segments(hit_pt[valid] + 1e-6 * new_dir, new_dir, world.segs)
            p2 = hit_pt[valid] + new_dir * np.where(np.isfinite(second.dist), second.dist, 0.0)[:, None]
            back = np.linalg.norm(p2 - origin[valid], axis=-1)
            path = 0.5 * (c_dist[valid] + second.dist + back)
            mp = rng_m[valid]
            rng_m[valid] = np.where(np.isfinite(path), path, mp)
    inches = np.where(np.isfinite(rng_m), rng_m, max_m) / INCH
    if s > 0:
        inches = inches + rng.normal(0.0, 1.0, inches.shape) * s * (cfg.range_noise_in + cfg.range_noise_rel * inches)
        cross = rng.random(inches.shape) < min(1.0, cfg.p_crosstalk * s)
        inches = np.where(cross, rng.uniform(cfg.min_range_in, np.maximum(inches, cfg.min_range_in + 1)), inches)
    return np.clip(inches, cfg.min_range_in, cfg.max_range_in)


# ----------------------------------------------------------------------------- robot
def _people(cfg: IndoorConfig, rng: np.random.Generator, n_frames: int) -> np.ndarray:
    """(T, P, 3) walking people (x, y, radius); radius 0 outside the corridor."""
    n_people = rng.poisson(cfg.people_rate * cfg.noise_scale) if cfg.noise_scale > 0 else 0
    t = np.arange(n_frames) * cfg.frame_period
    out = np.zeros((n_frames, n_people, 3))
    for p in range(n_people):
        x0 = rng.uniform(0, cfg.length)
        v = rng.uniform(0.5, 1.2) * rng.choice([-1, 1])
        y0 = rng.uniform(-0.4, 0.4) * cfg.width / 2
        xs = x0 + v * t
        inside = (xs > 0) & (xs < cfg.length)
        out[:, p] = np.stack([xs, np.full(n_frames, y0), np.where(inside, 0.22, 0.0)], axis=1)
    return out


def drive(
    cfg: IndoorConfig, rng: np.random.Generator, direction: int, people: np.ndarray, world: World | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robot poses x, y, heading (T,) for one pass: mid-corridor heading control, heading noise and
    sideways avoidance of people ahead."""
    s = cfg.noise_scale
    x_start = -cfg.start_offset if direction > 0 else cfg.length + cfg.start_offset
    x_end = cfg.length + cfg.start_offset if direction > 0 else -cfg.start_offset
    base = 0.0 if direction > 0 else math.pi
    step = cfg.speed * cfg.frame_period
    n_frames = int(math.floor(abs(x_end - x_start) / step)) + 1
    xs, ys, hs = np.zeros(n_frames), np.zeros(n_frames), np.zeros(n_frames)
    x, y, h = x_start, 0.0, base
    lim = cfg.width / 2 - cfg.robot_radius - 0.15
    heading_noise = np.radians(cfg.heading_noise_deg) * s * rng.standard_normal(n_frames)
    speed_noise = 1.0 + 0.03 * s * rng.standard_normal(n_frames)
    for t in range(n_frames):
        xs[t], ys[t], hs[t] = x, y, h
        target = 0.0
        for p in range(people.shape[1]):
            px, py, pr = people[t, p]
            ahead = (px - x) * direction
            if pr > 0 and -0.3 < ahead < 2.5 and abs(py - y) < 0.75:
                target = float(np.clip(py - 0.75 if py >= 0 else py + 0.75, -lim, lim))
        delta = float(np.clip(cfg.steer_gain * (target - y) * direction, -0.3, 0.3))
        h = base + delta + heading_noise[t]
        x += step * speed_noise[t] * math.cos(h)
        y += step * speed_noise[t] * math.sin(h)
    return xs, ys, hs


# ----------------------------------------------------------------------------- labels
def side_axis_hits(
    cfg: IndoorConfig, x: np.ndarray, y: np.ndarray, heading: np.ndarray, side: str
) -> tuple[np.ndarray, np.ndarray]:
    """Where the axes of a side's three sensors (front, perpendicular, rear) meet the wall lines:
    x_hit (T, 3) and wall sign (T, 3) (+1 north wall, -1 south wall)."""
    sgn = 1.0 if side == "left" else -1.0
    ang = heading[:, None] + np.radians(sgn * np.array([67.5, 90.0, 112.5]))[None, :]
    px = x[:, None] + cfg.robot_radius * np.cos(ang)
    py = y[:, None] + cfg.robot_radius * np.sin(ang)
    uy = np.sin(ang)
    wall = np.where(uy > 0, 1.0, -1.0)
    t = (wall * cfg.width / 2 - py) / uy
    return px + t * np.cos(ang), wall


def geometric_tracks(
    cfg: IndoorConfig, world: World, x: np.ndarray, y: np.ndarray, heading: np.ndarray, direction: int
) -> dict[str, list[Segment]]:
    """Label tracks ``left``, ``right`` and ``global`` from the geometry (see module docstring)."""
    n_frames = len(x)
    intervals: dict[str, list[tuple[int, int, str]]] = {}
    for side in ("left", "right"):
        xh, wall = side_axis_hits(cfg, x, y, heading, side)
        found = []
        for sign, x0, x1, kind, _ in world.openings:
            inside = ((wall == sign) & (xh > x0) & (xh < x1)).any(axis=1)
            frames = np.flatnonzero(inside)
            if len(frames) == 0:
                continue
            if kind.startswith("corner"):
                at_lo = kind == "corner_lo"
                kind = "start" if at_lo == (direction > 0) else "end"
            found.append((int(frames[0]), int(frames[-1]) + 1, f"{_KIND_NAME[kind]}_{side}"))
        intervals[side] = sorted(found)
    tracks = {side: fill_track(intervals[side], n_frames, "corridor") for side in ("left", "right")}
    tracks["global"] = fill_track(_merge_sides(intervals["left"], intervals["right"]), n_frames, "corridor")
    return tracks


def _kind(label: str) -> str:
    return label.rsplit("_", 1)[0].replace("open_door", "door")


def _merge_sides(left: list[tuple[int, int, str]], right: list[tuple[int, int, str]]) -> list[tuple[int, int, str]]:
    """Union overlapping places of both sides into global places."""
    items = sorted([(a, b, lab, "left") for a, b, lab in left] + [(a, b, lab, "right") for a, b, lab in right])
    clusters: list[list] = []
    for a, b, lab, side in items:
        if clusters and a < clusters[-1][1]:
            clusters[-1][1] = max(clusters[-1][1], b)
            clusters[-1][2].append((lab, side))
        else:
            clusters.append([a, b, [(lab, side)]])
    out = []
    for a, b, members in clusters:
        lefts = [lab for lab, side in members if side == "left"]
        rights = [lab for lab, side in members if side == "right"]
        if not rights:
            name = lefts[0]
        elif not lefts:
            name = rights[0]
        elif _kind(lefts[0]) == _kind(rights[0]):
            name = _BOTH_NAME[_kind(lefts[0])]
        else:
            name = f"{lefts[0]}+{rights[0]}"
        out.append((a, b, name))
    return out


# ----------------------------------------------------------------------------- the coarse human rule
def human_rule_intervals(side_ranges: np.ndarray, jump: float = 30.0) -> list[tuple[int, int]]:
    """The paper's coarse labelling rule on one side.

    side_ranges: (T, 3) ranges of the side's sensors ordered front, perpendicular, rear. A place
    starts when the front sensor's range jumps up by more than ``jump`` and ends when the rear
    sensor's range drops by more than ``jump`` (after it has risen above its corridor level, the
    median). A place already open at frame 0 (any sensor above its level) starts there; one
    still open at the end runs to the last frame. Returns half-open frame intervals.
    """
    x = np.asarray(side_ranges, dtype=float)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"side_ranges: expected (T, 3) front/perpendicular/rear ranges, got {x.shape}")
    front, rear = x[:, 0], x[:, 2]
    n = len(x)
    base = np.median(x, axis=0) if n else np.zeros(3)
    out: list[tuple[int, int]] = []
    state, start = 0, 0
    if n and (x[0] > base + jump).any():
        state = 2 if rear[0] > base[2] + jump else 1
    for t in range(1, n):
        if state == 0 and front[t] - front[t - 1] > jump:
            state, start = 1, t
        if state == 1 and rear[t] > base[2] + jump:
            state = 2
        elif state == 2 and rear[t] - rear[t - 1] < -jump and rear[t] < base[2] + jump:
            out.append((start, t))
            state = 0
    if state:
        out.append((start, n))
    return out


def human_rule_track(run: Run, side: str, reference: str | None = None, jump: float = 30.0) -> list[Segment]:
    """Label track of a side by the coarse rule; places are named by their largest overlap with the
    ``reference`` track (the person labelling knows what he saw) or ``place_<side>``."""
    from hmm2torch.corpora.core import side_sensor_indices

    idx = side_sensor_indices(run.sensors, side)
    intervals = human_rule_intervals(run.frames[:, idx], jump)
    ref = run.frame_labels(reference) if reference else None
    named = []
    for a, b in intervals:
        name = f"place_{side}"
        if ref is not None:
            labs, counts = np.unique([r for r in ref[a:b] if r != "corridor"] or ["corridor"], return_counts=True)
            name = str(labs[np.argmax(counts)])
        named.append((a, b, name))
    return fill_track(named, run.n_frames, "corridor")


# ----------------------------------------------------------------------------- corpus
def simulate_pass(
    cfg: IndoorConfig,
    seed: int,
    index: int,
    direction: int,
    run_id: str,
    faults: FaultConfig | None = None,
    faulty: bool = False,
) -> Run:
    """One pass; its random stream is derived from (seed, index) only. With ``faulty`` (and
    ``faults`` enabled) sensor faults drawn from the pass's own fault stream are injected and
    recorded in ``meta["faults"]``; a pass of a corpus with faults enabled but not ``faulty``
    records none."""
    rng = np.random.default_rng([seed, index])
    angles = draw_door_angles(cfg, rng)
    widths = None
    if cfg.door_width_spread > 0:  # drawn only then: the default corpora keep their random streams
        n_doors = len(cfg.doors_north) + len(cfg.doors_south)
        widths = cfg.door_width + rng.uniform(-cfg.door_width_spread, cfg.door_width_spread, n_doors)
    if cfg.t_width_spread > 0 and cfg.t_north:
        t0, t1 = cfg.t_north
        cfg = replace(cfg, t_north=[t0, t1 + float(rng.uniform(-cfg.t_width_spread, cfg.t_width_spread))])
    world = build_world(cfg, angles, widths)
    step = cfg.speed * cfg.frame_period
    n_guess = int(math.floor((cfg.length + 2 * cfg.start_offset) / step)) + 1
    people = _people(cfg, rng, n_guess)
    x, y, h = drive(cfg, rng, direction, people, world)
    frames = sonar_ranges(cfg, world, x, y, h, rng, people[: len(x)])
    travelled = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])
    time = np.arange(len(x)) * cfg.frame_period
    records = None
    if faults is not None and faults.enabled:
        sensors = sonar_sensors(cfg)
        drawn = draw_faults(faults, fault_rng(seed, index, faults), len(x), cfg.frame_period, sensors) if faulty else []
        frames, records = apply_sensor_faults(frames, time, cfg.frame_period, sensors, drawn)
    return Run(
        run_id=run_id,
        frames=frames,
        time=time,
        sensors=sonar_sensors(cfg),
        tracks=geometric_tracks(cfg, world, x, y, h, direction),
        aux={"x": x, "y": y, "heading": h, "distance": travelled},
        aux_units={"x": "m", "y": "m", "heading": "rad", "distance": "m"},
        meta={
            "direction": "forward" if direction > 0 else "reverse",
            **({"door_widths": [round(float(w), 4) for w in widths]} if widths is not None else {}),
            **({"t_width": round(cfg.t_north[1] - cfg.t_north[0], 4)} if cfg.t_width_spread > 0 else {}),
            "door_angles_deg": [round(float(a), 3) for a in angles],
            "n_people": int(people.shape[1]),
            **({"faults": records} if records is not None else {}),
        },
    )


def simulate_corpus(
    n_train: int = 50,
    n_test: int = 40,
    seed: int = 0,
    noise_scale: float = 1.0,
    name: str = "indoor",
    faults: FaultConfig | Mapping[str, Any] | None = None,
    **settings: Any,
) -> Corpus:
    """The indoor corpus: ``n_train`` + ``n_test`` passes alternating forward / reverse; ``faults``
    (off by default, see :mod:`hmm2torch.sim.faults`) injects sensor faults into some of them."""
    cfg = corpus_config(IndoorConfig, "indoor", n_train, n_test, noise_scale, settings)
    fcfg = FaultConfig.from_value(faults)
    check_targets(fcfg, [s.name for s in sonar_sensors(cfg)])
    faulty = select_faulty_runs(fcfg, int(seed), split_ids(n_train, n_test))
    runs, splits = simulate_splits(
        n_train,
        n_test,
        lambda i, k, run_id: simulate_pass(cfg, int(seed), i, +1 if k % 2 == 0 else -1, run_id, fcfg, run_id in faulty),
    )
    generator: dict[str, Any] = {
        "target": "hmm2torch.sim.indoor.simulate_corpus",
        "n_train": n_train,
        "n_test": n_test,
        "settings": asdict(cfg),
    }
    if fcfg.enabled:
        generator["faults"] = faults_record(fcfg)
    return Corpus(
        name=name,
        sensors=sonar_sensors(cfg),
        label_sets={"left": SIDE_LABELS["left"], "right": SIDE_LABELS["right"], "global": global_label_set()},
        runs=runs,
        splits=splits,
        generator=generator,
        seed=int(seed),
        frame_period=cfg.frame_period,
        aux_units={"x": "m", "y": "m", "heading": "rad", "distance": "m"},
    )
