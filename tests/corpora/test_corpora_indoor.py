"""Indoor simulator: determinism, sonar geometry, labels vs. world, the coarse human rule."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from hmm2torch.corpora import validate_corpus
from hmm2torch.sim import indoor
from hmm2torch.sim.indoor import (
    INCH,
    IndoorConfig,
    World,
    build_world,
    human_rule_track,
    side_axis_hits,
    simulate_corpus,
    simulate_pass,
    sonar_ranges,
)


def test_same_seed_same_corpus_and_runs_independent_of_order():
    a = simulate_corpus(2, 1, seed=7)
    b = simulate_corpus(2, 1, seed=7)
    for ra, rb in zip(a.runs, b.runs):
        np.testing.assert_array_equal(ra.frames, rb.frames)
        assert ra.tracks == rb.tracks and ra.meta == rb.meta
    c = simulate_corpus(2, 1, seed=8)
    assert not np.array_equal(a.runs[0].frames, c.runs[0].frames)
    alone = simulate_pass(IndoorConfig(), 7, 2, +1, "test_000")  # third pass, computed on its own
    np.testing.assert_array_equal(alone.frames, a.runs[2].frames)


def _wall_world(y: float) -> World:
    return World(np.array([[-50.0, y, 50.0, y]]), np.array([False]), [])


@pytest.mark.parametrize("sensor", [0, 3, 4, 9, 12])
@pytest.mark.parametrize("dist", [0.6, 1.0, 2.37, 4.5])
def test_wall_at_known_distance_reads_that_distance(sensor, dist):
    cfg = IndoorConfig(noise_scale=0.0)
    heading = math.radians(90.0 - 22.5 * sensor)  # turn so that this sensor faces +y
    wall_y = cfg.robot_radius + dist
    r = sonar_ranges(cfg, _wall_world(wall_y), np.zeros(1), np.zeros(1), np.array([heading]), np.random.default_rng(0))
    assert r[0, sensor] == pytest.approx(dist / INCH, abs=1e-6)
    assert np.all(r[0] >= r[0, sensor] - 1e-6)  # every other sensor sees the wall farther or not at all


def test_ranges_clip_to_17_and_255_inches():
    cfg = IndoorConfig(noise_scale=0.0)
    head = np.array([math.pi / 2])
    near = sonar_ranges(
        cfg, _wall_world(cfg.robot_radius + 0.1), np.zeros(1), np.zeros(1), head, np.random.default_rng(0)
    )
    far = sonar_ranges(
        cfg, _wall_world(cfg.robot_radius + 9.0), np.zeros(1), np.zeros(1), head, np.random.default_rng(0)
    )
    assert near[0, 0] == 17.0 and far[0, 0] == 255.0
    assert near.min() >= 17.0 and far.max() <= 255.0


def test_specular_dropouts_grow_with_incidence():
    cfg = IndoorConfig()
    n = 2000
    rng = np.random.default_rng(1)
    world = _wall_world(cfg.robot_radius + 1.5)
    share = {}
    for inc in (0.0, 45.0):
        head = np.full(n, math.radians(90.0 - inc))
        r = sonar_ranges(cfg, world, np.zeros(n), np.zeros(n), head, rng)
        share[inc] = np.mean(np.abs(r[:, 0] - 1.5 / INCH * (1 / math.cos(math.radians(inc)))) > 10)
    assert share[0.0] < 0.1 < 0.5 < share[45.0]


@pytest.fixture(scope="module")
def small():
    return simulate_corpus(3, 1, seed=3)


def test_tracks_cover_every_frame_and_validate(small):
    assert validate_corpus(small) == []
    for r in small.runs:
        for track in ("left", "right", "global"):
            labels = r.frame_labels(track)
            assert (labels != "").all() and len(labels) == r.n_frames


def test_labels_match_the_world(small):
    cfg = IndoorConfig()
    kind_of = {"open_door": "door", "t": "t"}
    for r in small.runs:
        direction = 1 if r.meta["direction"] == "forward" else -1
        world = build_world(cfg, np.array(r.meta["door_angles_deg"]))
        x, y, h = r.aux["x"], r.aux["y"], r.aux["heading"]
        for side in ("left", "right"):
            xh, wall = side_axis_hits(cfg, x, y, h, side)
            labels = r.frame_labels(side)
            for t in range(r.n_frames):
                inside = {
                    (kind, sign)
                    for sign, x0, x1, kind, _ in world.openings
                    for k in range(3)
                    if wall[t, k] == sign and x0 < xh[t, k] < x1
                }
                lab = labels[t]
                if lab == "corridor":
                    assert not inside, (r.run_id, side, t)
                    continue
                base = lab.rsplit("_", 1)[0]
                if base in ("start", "end"):
                    at_lo = (base == "start") == (direction > 0)
                    assert any(k == ("corner_lo" if at_lo else "corner_hi") for k, _ in inside), (r.run_id, t)
                else:
                    assert any(k == kind_of[base] for k, _ in inside), (r.run_id, side, t)


def test_reverse_pass_swaps_sides_and_corners(small):
    fwd, rev = small.runs[0], small.runs[1]
    assert fwd.meta["direction"] == "forward" and rev.meta["direction"] == "reverse"
    assert "t_left" in {s.label for s in fwd.tracks["left"]}
    assert "t_right" in {s.label for s in rev.tracks["right"]}
    for r in (fwd, rev):
        assert r.tracks["left"][0].label == "start_left" and r.tracks["right"][-1].label == "end_right"
        assert r.aux["distance"][-1] == pytest.approx(IndoorConfig().length + 2 * 0.7, abs=0.3)


def test_durations_match_the_paper_scale(small):
    lengths = {"open_door": [], "t": []}
    for r in small.runs:
        for side in ("left", "right"):
            for s in r.tracks[side]:
                base = s.label.rsplit("_", 1)[0]
                if base in lengths:
                    lengths[base].append(s.length)
    assert 15 <= np.mean(lengths["open_door"]) <= 19
    assert 26 <= np.mean(lengths["t"]) <= 30


def test_coarse_human_rule_agrees_with_geometry_on_noise_free_data():
    cfg = IndoorConfig(noise_scale=0.0, p_open=0.6, p_partly=0.0)
    for i in range(4):
        r = simulate_pass(cfg, 11, i, +1 if i % 2 == 0 else -1, f"r{i}")
        for side in ("left", "right"):
            geo = [s for s in r.tracks[side] if s.label != "corridor"]
            rule = [s for s in human_rule_track(r, side, reference=side) if s.label != "corridor"]
            assert [s.label for s in rule] == [s.label for s in geo]
            for a, b in zip(geo, rule):  # the beam's inner edge echoes first: within 2 frames (20 cm)
                assert abs(a.start - b.start) <= 2 and abs(a.end - b.end) <= 2


def test_bad_arguments_raise_value_error():
    with pytest.raises(ValueError, match="noise_scale"):
        simulate_corpus(1, 0, noise_scale=-1)
    with pytest.raises(ValueError, match="unknown indoor settings"):
        simulate_corpus(1, 0, colour="red")
    with pytest.raises(ValueError, match="side_ranges"):
        indoor.human_rule_intervals(np.zeros((5, 2)))


@pytest.mark.slow
def test_default_corpus_generates_in_under_a_minute():
    t0 = time.perf_counter()
    c = simulate_corpus()
    assert time.perf_counter() - t0 < 60
    assert len(c.splits["train"]) == 50 and len(c.splits["test"]) == 40
