"""Rover simulator: determinism, labels vs. terrain, the passive wheel, learnability without noise."""

from __future__ import annotations

import time

import numpy as np
import pytest

from hmm2torch.corpora import validate_corpus
from hmm2torch.corpora.summary import segment_probe_accuracy
from hmm2torch.sim.rover import LABELS, RoverConfig, simulate_corpus, simulate_run


def test_same_seed_same_corpus_and_runs_independent_of_order():
    a, b = simulate_corpus(4, 2, seed=5), simulate_corpus(4, 2, seed=5)
    for ra, rb in zip(a.runs, b.runs):
        np.testing.assert_array_equal(ra.frames, rb.frames)
        assert ra.tracks == rb.tracks
    np.testing.assert_array_equal(simulate_run(RoverConfig(), 5, 4, "x").frames, a.runs[4].frames)
    assert not np.array_equal(simulate_corpus(1, 0, seed=6).runs[0].frames, a.runs[0].frames)


@pytest.fixture(scope="module")
def clean():
    return simulate_corpus(30, 10, seed=2, noise_scale=0.0)


def test_labels_cover_and_validate(clean):
    assert validate_corpus(clean) == []
    assert clean.label_sets["global"] == LABELS
    for r in clean.runs:
        assert r.tracks["global"][0].start == 0 and r.tracks["global"][-1].end == r.n_frames
        assert 3.0 <= r.aux["distance"][-1] <= 20.0
        steps = np.diff(r.aux["distance"])
        np.testing.assert_allclose(steps, steps[0])  # constant speed within a run


def test_rocks_hit_front_then_middle_then_rear_wheel_on_their_side(clean):
    names = clean.sensor_names
    seen = set()
    for r in clean.runs:
        for seg in r.tracks["global"]:
            if "rock" not in seg.label:
                continue
            seen.add(seg.label)
            side = "l" if seg.label.endswith("left") else "r"
            x = r.frames[seg.start : seg.end]
            roll = x[:, names.index("roll")]
            assert (
                (roll.max() - roll[0] > 0.5) if side == "l" else (roll.min() - roll[0] < -0.5)
            )  # relative to the slope
            peaks = [np.argmax(x[:, names.index(f"current_{side}{w}")]) for w in "fm"]
            if side == "l":
                peaks.append(np.argmax(x[:, names.index("current_lr")]))
            assert peaks == sorted(peaks) and len(set(peaks)) == len(peaks), (r.run_id, seg)
    assert seen == {"small_rock_left", "small_rock_right", "big_rock_left"}


def test_right_rear_wheel_is_passive_and_hills_pitch(clean):
    names = clean.sensor_names
    allf = np.concatenate([r.frames for r in clean.runs])
    assert allf[:, names.index("current_rr")].max() < 0.2
    assert allf[:, names.index("current_lf")].mean() > 0.8
    pitch = {"small_hill": [], "big_hill": []}
    for r in clean.runs:
        for seg in r.tracks["global"]:
            if seg.label in pitch:
                pitch[seg.label].append(np.abs(r.frames[seg.start : seg.end, names.index("pitch")]).max())
    assert min(pitch["big_hill"]) > 10 and np.mean(pitch["small_hill"]) > 5
    assert np.mean(pitch["big_hill"]) > np.mean(pitch["small_hill"])


def test_noise_off_is_learnable_and_noise_makes_it_harder():
    # separate the small / big rock heights (by default they overlap on purpose)
    sep = dict(small_rock_height=[0.06, 0.12], big_rock_height=[0.18, 0.28])
    currents = list(range(2, 8))
    clean = simulate_corpus(30, 10, seed=2, noise_scale=0.0, **sep)
    noisy = simulate_corpus(30, 10, seed=2, noise_scale=2.0, **sep)
    assert segment_probe_accuracy(clean, "global", exclude=("level_ground",)) == 1.0
    acc_clean = segment_probe_accuracy(clean, "global", columns=currents, exclude=("level_ground",))
    acc_noisy = segment_probe_accuracy(noisy, "global", columns=currents, exclude=("level_ground",))
    assert acc_clean == 1.0 and acc_noisy < 0.9


def test_bad_arguments():
    with pytest.raises(ValueError, match="passive_wheel"):
        simulate_corpus(1, 0, passive_wheel="xx")
    with pytest.raises(ValueError, match="n_train"):
        simulate_corpus(-1, 0)


@pytest.mark.slow
def test_default_corpus_generates_in_under_a_minute():
    t0 = time.perf_counter()
    simulate_corpus()
    assert time.perf_counter() - t0 < 60
