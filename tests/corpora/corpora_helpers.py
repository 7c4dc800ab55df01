"""Shared helpers for the corpora tests."""

from __future__ import annotations

import numpy as np

from hmm2torch.corpora import Corpus, Run, Segment, SensorSpec


def small_corpus(n_runs: int = 3, seed: int = 0) -> Corpus:
    rng = np.random.default_rng(seed)
    sensors = [SensorSpec("a", "inch", 0.0, 10.0, 90.0), SensorSpec("b", "A", None, None)]
    runs = []
    for i in range(n_runs):
        n = 20 + 5 * i
        cut = int(rng.integers(3, n - 3))
        runs.append(
            Run(
                f"r{i}",
                rng.uniform(0, 10, (n, 2)),
                np.arange(n) * 0.25,
                sensors,
                tracks={"side": [Segment(0, cut, "x"), Segment(cut, n, "y")], "other": [Segment(0, n, "x")]},
                aux={"distance": np.cumsum(rng.uniform(0.05, 0.15, n))},
                aux_units={"distance": "m"},
                meta={"k": i},
            )
        )
    return Corpus(
        "toy",
        sensors,
        {"side": ["x", "y"], "other": ["x"]},
        runs,
        splits={"train": ["r0", "r1"], "test": [f"r{i}" for i in range(2, n_runs)]},
        generator={"target": "toy", "n": n_runs},
        seed=seed,
        frame_period=0.25,
        aux_units={"distance": "m"},
    )


def assert_same(a: Corpus, b: Corpus) -> None:
    assert a.name == b.name and a.sensors == b.sensors and a.label_sets == b.label_sets
    assert a.splits == b.splits and a.generator == b.generator and a.seed == b.seed
    assert [r.run_id for r in a.runs] == [r.run_id for r in b.runs]
    for ra, rb in zip(a.runs, b.runs):
        np.testing.assert_array_equal(ra.frames, rb.frames)
        np.testing.assert_array_equal(ra.time, rb.time)
        assert ra.tracks == rb.tracks and ra.meta == rb.meta
        assert set(ra.aux) == set(rb.aux)
        for k in ra.aux:
            np.testing.assert_array_equal(ra.aux[k], rb.aux[k])
