"""Datasets, padding collate and feature pipelines (selection, derivatives, normalisation, resampling)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf
from torch.utils.data import DataLoader

from hmm2torch.corpora import Run, RunDataset, Segment, SegmentDataset, SensorSpec, pad_collate
from hmm2torch.experiments import CONFIG_DIR
from hmm2torch.features import (
    Derivative,
    FeaturePipeline,
    Normalize,
    SelectSensors,
    SideSelect,
    resample_run_by_distance,
    side_sensor_indices,
)
from hmm2torch.sim.indoor import sonar_sensors

from corpora_helpers import small_corpus

CONF = Path(CONFIG_DIR)


def test_run_dataset_and_pad_collate():
    c = small_corpus()
    ds = RunDataset(c, split=None, track="side")
    batch = next(iter(DataLoader(ds, batch_size=3, collate_fn=pad_collate)))
    lengths = [r.n_frames for r in c.runs]
    assert batch.x.shape == (3, max(lengths), 2) and batch.x.dtype == torch.float32
    assert batch.lengths.dtype == torch.long and batch.lengths.tolist() == lengths
    for b, r in enumerate(c.runs):
        n = r.n_frames
        np.testing.assert_allclose(batch.x[b, :n].numpy(), r.frames.astype(np.float32))
        assert (batch.x[b, n:] == 0).all() and (batch.labels[b, n:] == -1).all()
        names = [c.label_sets["side"][k] for k in batch.labels[b, :n].tolist()]
        assert names == list(r.frame_labels("side"))
    assert batch.ids == [r.run_id for r in c.runs]


def test_segment_dataset_slices_features_of_the_whole_run():
    c = small_corpus()
    pipe = FeaturePipeline([Derivative()]).fit(c.runs)
    ds = SegmentDataset(c, label="y", track="side", pipeline=pipe)
    assert len(ds) == sum(1 for r in c.runs for s in r.tracks["side"] if s.label == "y")
    for item, (r, seg) in zip(ds, [(r, s) for r in c.runs for s in r.tracks["side"] if s.label == "y"]):
        expected = np.diff(r.frames, axis=0)[seg.start - 1 : seg.end - 1]  # uses the frame before the segment
        np.testing.assert_allclose(item["x"].numpy(), expected, rtol=1e-5, atol=1e-4)
    batch = pad_collate([ds[0], ds[1]])
    assert batch.labels is None and batch.x.shape[0] == 2
    with pytest.raises(ValueError, match="label"):
        SegmentDataset(c, label="nope", track="side")


def test_derivative_and_normalize_and_state_dict_round_trip():
    c = small_corpus()
    pipe = FeaturePipeline([SelectSensors(["b", 0]), Derivative(keep=True), Normalize()]).fit(
        [r for r in c.split_runs("train")]
    )
    assert pipe.output_names == ["b", "a", "d_b", "d_a"]
    train = torch.cat([pipe.transform_run(r)[0] for r in c.split_runs("train")])
    np.testing.assert_allclose(train.mean(0).numpy(), 0, atol=1e-4)
    np.testing.assert_allclose(train.std(0, unbiased=False).numpy(), 1, atol=1e-4)
    x = torch.as_tensor(c.runs[2].frames, dtype=torch.float32)
    raw = Derivative(keep=True)(x[:, [1, 0]])
    assert (raw[0, 2:] == 0).all() and torch.allclose(raw[1:, 2:], x[1:, [1, 0]] - x[:-1, [1, 0]])
    state = pipe.state_dict()
    again = FeaturePipeline.from_state_dict(state)
    assert torch.allclose(again(x), pipe(x)) and again.output_names == pipe.output_names
    batched = pipe(torch.stack([x, x]))
    assert torch.allclose(batched[1], pipe(x))
    scripted = torch.jit.script(pipe)
    assert torch.allclose(scripted(x), pipe(x))


@pytest.mark.parametrize("window", [2, 3, 5, 8])
def test_derivative_window_is_the_causal_least_squares_slope(window):
    """Each frame's slope equals numpy's degree-1 fit over the last ``window`` frames (the first
    frame repeated before the start); a ramp gives its slope once the window is inside it; the
    future never changes the past; the window travels through the state dict and scripting."""
    gen = torch.Generator().manual_seed(window)
    x = torch.randn(40, 3, generator=gen, dtype=torch.float64)
    d = Derivative(window=window)(x)
    padded = torch.cat([x[:1].expand(window - 1, 3), x]).numpy()
    for t in range(40):
        ref = np.polyfit(np.arange(window), padded[t : t + window], 1)[0]
        np.testing.assert_allclose(d[t].numpy(), ref, rtol=1e-9, atol=1e-12)
    ramp = 0.7 * torch.arange(30, dtype=torch.float64)[:, None]
    torch.testing.assert_close(
        Derivative(window=window)(ramp)[window - 1 :], torch.full((31 - window, 1), 0.7, dtype=torch.float64)
    )
    changed = x.clone()
    changed[25:] += 3.0
    torch.testing.assert_close(Derivative(window=window)(changed)[:25], d[:25])
    pipe = FeaturePipeline([Derivative(keep=True, window=window), Normalize()]).fit([x])
    again = FeaturePipeline.from_state_dict(pipe.state_dict())
    assert again.steps[0].window == window
    torch.testing.assert_close(again(x), pipe(x))
    torch.testing.assert_close(torch.jit.script(pipe)(x), pipe(x))
    assert torch.equal(Derivative(window=window)(x[:1]), torch.zeros(1, 3, dtype=torch.float64))


def test_derivative_window_two_is_the_first_difference_and_bad_windows_are_refused():
    x = torch.randn(2, 17, 4, generator=torch.Generator().manual_seed(3))
    first_difference = torch.cat([torch.zeros_like(x[:, :1]), x[:, 1:] - x[:, :-1]], dim=1)
    assert torch.equal(Derivative()(x), first_difference)
    for bad in (1, 0, 2.5, True, "3"):
        with pytest.raises(ValueError, match="window"):
            Derivative(window=bad)
    with pytest.raises(ValueError, match="window"):
        FeaturePipeline([{"type": "Derivative", "window": 1}])


def test_selection_errors_name_the_argument():
    with pytest.raises(ValueError, match="columns: no input named 'zz'"):
        FeaturePipeline([SelectSensors(["zz"])]).bind([SensorSpec("a", "")])
    with pytest.raises(ValueError, match="columns: index 5 out of range"):
        FeaturePipeline([SelectSensors([5])]).bind([SensorSpec("a", "")])
    with pytest.raises(ValueError, match="side"):
        SideSelect("up")


def test_side_selection_is_the_perpendicular_sonar_and_its_neighbours():
    sensors = sonar_sensors()
    assert [sensors[i].name for i in side_sensor_indices(sensors, "left")] == ["sonar_03", "sonar_04", "sonar_05"]
    assert [sensors[i].name for i in side_sensor_indices(sensors, "right")] == ["sonar_13", "sonar_12", "sonar_11"]
    pipe = FeaturePipeline([SideSelect("right")])
    assert pipe.bind(sensors) == ["sonar_13", "sonar_12", "sonar_11"]


def test_resample_to_constant_distance_keeps_labels_in_place():
    n = 60
    speed = np.where(np.arange(n) < 30, 0.05, 0.15)
    dist = np.concatenate([[0.0], np.cumsum(speed[:-1])])
    frames = np.column_stack([dist * 10, np.sin(dist)])
    run = Run(
        "r",
        frames,
        np.arange(n) * 0.2,
        [SensorSpec("a", ""), SensorSpec("b", "")],
        tracks={"t": [Segment(0, 40, "slow"), Segment(40, n, "fast")]},
        aux={"distance": dist},
    )
    out = resample_run_by_distance(run, 0.1)
    np.testing.assert_allclose(np.diff(out.aux["distance"]), 0.1, atol=1e-9)
    np.testing.assert_allclose(out.frames[:, 0], out.aux["distance"] * 10, atol=1e-9)  # linear in distance
    labels = out.frame_labels("t")
    boundary = dist[40]
    assert (labels[out.aux["distance"] < boundary - 0.06] == "slow").all()
    assert (labels[out.aux["distance"] > boundary + 0.06] == "fast").all()
    pipe = FeaturePipeline([Derivative()], resample_step=0.1)
    x, prepared = pipe.transform_run(run)
    assert x.shape[0] == prepared.n_frames == out.n_frames
    np.testing.assert_allclose(x[1:, 0].numpy(), 1.0, atol=1e-4)  # d(10 * distance) per 0.1 m


@pytest.mark.parametrize(
    "name", ["indoor_left", "indoor_right", "indoor_all", "rover_all", "rover_currents", "rover_attitude"]
)
def test_hydra_feature_configs_instantiate_and_fit(name):
    from hmm2torch.sim.indoor import simulate_corpus as indoor
    from hmm2torch.sim.rover import simulate_corpus as rover

    pipe = instantiate(OmegaConf.load(CONF / "features" / f"{name}.yaml"))
    assert isinstance(pipe, FeaturePipeline)
    corpus = indoor(1, 0, seed=0) if name.startswith("indoor") else rover(2, 0, seed=0)
    pipe.fit(corpus.runs)
    x, _ = pipe.transform_run(corpus.runs[0])
    expected = {
        "indoor_left": 3,
        "indoor_right": 3,
        "indoor_all": 16,
        "rover_all": 16,  # values and derivatives
        "rover_currents": 12,
        "rover_attitude": 4,
    }[name]
    assert x.shape == (corpus.runs[0].n_frames, expected) and torch.isfinite(x).all()


@pytest.mark.parametrize("name", ["indoor", "rover"])
def test_hydra_corpus_configs_instantiate(name):
    cfg = OmegaConf.load(CONF / "corpus" / f"{name}.yaml")
    assert cfg.n_train == 50 and cfg.n_test == 40
    cfg.n_train, cfg.n_test = 1, 1
    c = instantiate(cfg)
    assert len(c.runs) == 2 and c.generator["target"] == cfg._target_
