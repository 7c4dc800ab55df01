"""Windowed features over the readings present (``min_present``): the running minimum and the
derivative of a window equal the brute-force value over the window's present readings (missing
only when fewer than ``min_present`` are present); a window with every reading present, and so
a fully observed input, gives the default's value bit for bit; the option is stored in the
pipeline's config only when set, scripts, and the indoor dropouts experiment turns it on."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from hmm2torch.experiments import CONFIG_DIR
from hmm2torch.features import Derivative, FeaturePipeline, Normalize, RollingMin

NAN = float("nan")


def _with_gaps(seed: int, shape=(13, 3), rate: float = 0.35) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(*shape, generator=g, dtype=torch.float64)
    x[torch.rand(*shape, generator=g) < rate] = NAN
    return x


def _window(x: np.ndarray, t: int, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Positions 0 (oldest) .. window - 1 (frame t) and the readings there, the first frame
    standing in for frames before the start. x (T,) -> ((window,), (window,))."""
    positions = np.arange(window, dtype=np.float64)
    values = np.array([x[max(t - (window - 1 - k), 0)] for k in range(window)])
    return positions, values


def _brute_min(x: torch.Tensor, window: int, k: int) -> torch.Tensor:
    xs = x.numpy()
    out = np.full_like(xs, np.nan)
    for t in range(xs.shape[0]):
        for d in range(xs.shape[1]):
            _, values = _window(xs[:, d], t, window)
            present = values[~np.isnan(values)]
            if present.size >= k:
                out[t, d] = present.min()
    return torch.from_numpy(out)


def _brute_min_reaching_back(x: torch.Tensor, window: int, k: int, reach: int) -> torch.Tensor:
    """The minimum of the last ``window`` present readings among the last ``reach`` frames
    (newest first), NaN where fewer than ``k`` are present."""
    xs = x.numpy()
    out = np.full_like(xs, np.nan)
    for t in range(xs.shape[0]):
        for d in range(xs.shape[1]):
            _, values = _window(xs[:, d], t, reach)
            present = [v for v in values[::-1] if not np.isnan(v)][:window]
            if len(present) >= k:
                out[t, d] = min(present)
    return torch.from_numpy(out)


def _brute_slope(x: torch.Tensor, window: int, k: int) -> torch.Tensor:
    xs = x.numpy()
    out = np.full_like(xs, np.nan)
    for t in range(xs.shape[0]):
        for d in range(xs.shape[1]):
            positions, values = _window(xs[:, d], t, window)
            keep = ~np.isnan(values)
            if keep.sum() >= k:
                out[t, d] = np.polyfit(positions[keep], values[keep], 1)[0]
    return torch.from_numpy(out)


def _same(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Equal bit for bit, NaN where the other is NaN."""
    return torch.equal(torch.isnan(a), torch.isnan(b)) and torch.equal(a[~torch.isnan(a)], b[~torch.isnan(b)])


@pytest.mark.parametrize(("window", "k"), [(1, 1), (2, 1), (3, 1), (3, 2), (3, 3), (5, 2)])
@pytest.mark.parametrize("seed", [0, 1])
def test_rolling_min_of_present_readings_equals_the_brute_force_window(window, k, seed):
    x = _with_gaps(seed)
    x[0, 0] = NAN  # the stand-in for frames before the start is missing too
    assert _same(RollingMin(window, min_present=k)(x), _brute_min(x, window, k))


def test_rolling_min_of_present_readings_keeps_the_default_where_the_window_is_complete():
    x = _with_gaps(3, shape=(40, 4))
    default = RollingMin(3)(x)
    present = RollingMin(3, min_present=1)(x)
    complete = ~torch.isnan(default)
    assert bool(complete.any()) and bool((~complete).any())
    assert torch.equal(present[complete], default[complete])
    # 35 % missing: a default minimum is missing in about 1 - 0.65^3 = 73 % of the cells, one
    # over the readings present in about 0.35^3 = 4 % (only where all three are)
    assert float(torch.isnan(present).double().mean()) < 0.5 * float(torch.isnan(default).double().mean())


@pytest.mark.parametrize(("window", "k", "reach"), [(1, 1, 3), (2, 1, 2), (3, 1, 4), (3, 1, 6), (3, 2, 6), (3, 3, 5)])
@pytest.mark.parametrize("seed", [0, 1])
def test_rolling_min_reaching_back_equals_the_brute_force_last_readings_present(window, k, reach, seed):
    x = _with_gaps(seed + 20, shape=(17, 3), rate=0.4)
    x[0, 0] = NAN
    x[5:11, 1] = NAN  # a gap longer than the window
    got = RollingMin(window, min_present=k, reach=reach)(x)
    assert _same(got, _brute_min_reaching_back(x, window, k, reach))
    if reach == window:  # the rule without reaching back
        assert _same(got, RollingMin(window, min_present=k)(x))


def test_rolling_min_reaching_back_takes_more_readings_than_the_window_alone():
    """Where a window misses readings, reaching back takes the minimum over more of them: it is
    never above the window's minimum over its readings present, and missing less often."""
    x = _with_gaps(4, shape=(60, 4), rate=0.3)
    near = RollingMin(3, min_present=1)(x)
    back = RollingMin(3, min_present=1, reach=6)(x)
    both = ~torch.isnan(near)
    assert bool((back[both] <= near[both]).all()) and bool((back[both] < near[both]).any())
    assert int(torch.isnan(back).sum()) < int(torch.isnan(near).sum())


@pytest.mark.parametrize("bad", [2, 0, 2.5, True, "4"])
def test_reach_shorter_than_the_window_or_without_min_present_is_refused_naming_it(bad):
    with pytest.raises(ValueError, match="reach"):
        RollingMin(3, min_present=1, reach=bad)
    with pytest.raises(ValueError, match="reach"):
        RollingMin(3, reach=5)


@pytest.mark.parametrize(("window", "k"), [(2, 2), (3, 2), (3, 3), (4, 2), (5, 3), (6, 2)])
@pytest.mark.parametrize("seed", [0, 1])
def test_derivative_of_present_readings_equals_the_least_squares_slope_of_the_window(window, k, seed):
    x = _with_gaps(seed + 10, shape=(15, 3), rate=0.3)
    x[0, 1] = NAN
    got = Derivative(window=window, min_present=k)(x)
    ref = _brute_slope(x, window, k)
    assert torch.equal(torch.isnan(got), torch.isnan(ref))
    torch.testing.assert_close(got[~torch.isnan(got)], ref[~torch.isnan(ref)], rtol=1e-10, atol=1e-10)
    # where every weighed frame is present (and k readings are): the default's slope, bit for bit
    default = Derivative(window=window)(x)
    complete = ~torch.isnan(default) & ~torch.isnan(got)
    assert bool(complete.any())
    assert torch.equal(got[complete], default[complete])


@pytest.mark.parametrize("shape", [(2, 9, 3), (1, 3), (2, 2)])
@pytest.mark.parametrize("window", [2, 3, 5])
def test_fully_observed_input_is_bit_identical_to_the_default(shape, window):
    """Batches and sequences shorter than the window included; float32 and float64."""
    for dtype in (torch.float32, torch.float64):
        x = torch.randn(*shape, generator=torch.Generator().manual_seed(window), dtype=dtype)
        for k in range(1, window + 1):
            assert torch.equal(RollingMin(window, min_present=k)(x), RollingMin(window)(x))
            assert torch.equal(RollingMin(window, min_present=k, reach=window + 3)(x), RollingMin(window)(x))
        for k in range(2, window + 1):
            for keep in (False, True):
                assert torch.equal(Derivative(keep, window, min_present=k)(x), Derivative(keep, window)(x))


def test_a_batch_equals_its_sequences_one_by_one():
    x = _with_gaps(5, shape=(3, 11, 2))
    for step in (
        RollingMin(3, min_present=2),
        RollingMin(3, min_present=1, reach=5),
        Derivative(window=4, min_present=2),
    ):
        y = step(x)
        for b in range(x.shape[0]):
            assert _same(y[b], step(x[b]))


def test_the_option_is_stored_only_when_set_and_a_pipeline_rebuilds_from_its_state():
    assert RollingMin(3).config() == {"type": "RollingMin", "window": 3}
    assert Derivative(window=3).config() == {"type": "Derivative", "keep": False, "window": 3}
    assert RollingMin(3, min_present=1, reach=3).config() == {"type": "RollingMin", "window": 3, "min_present": 1}
    assert RollingMin(3, min_present=1, reach=6).config() == {
        "type": "RollingMin",
        "window": 3,
        "min_present": 1,
        "reach": 6,
    }
    pipe = FeaturePipeline(
        [
            {"type": "RollingMin", "window": 3, "min_present": 1},
            {"type": "Derivative", "keep": True, "window": 4, "min_present": 3},
            Normalize(),
        ]
    )
    assert pipe.config()["steps"][:2] == [
        {"type": "RollingMin", "window": 3, "min_present": 1},
        {"type": "Derivative", "keep": True, "window": 4, "min_present": 3},
    ]
    xs = [_with_gaps(6, shape=(30, 3), rate=0.2).float(), _with_gaps(7, shape=(25, 3), rate=0.2).float()]
    pipe.fit(xs)
    out = pipe(xs[0])
    assert bool(torch.isfinite(out[~torch.isnan(out)]).all())
    again = FeaturePipeline.from_state_dict(pipe.state_dict())
    assert _same(again(xs[0]), out)


@pytest.mark.parametrize("bad", [0, 4, -1, 1.5, True, "1"])
def test_min_present_outside_the_window_is_refused_naming_it(bad):
    with pytest.raises(ValueError, match="min_present"):
        RollingMin(3, min_present=bad)
    with pytest.raises(ValueError, match="min_present"):
        Derivative(window=3, min_present=bad if bad != 0 else 1)  # a slope needs two readings


def test_the_steps_script_with_the_option():
    x = _with_gaps(8, shape=(12, 3)).float()
    for step in (
        RollingMin(3, min_present=1),
        RollingMin(3, min_present=1, reach=5),
        RollingMin(3),
        Derivative(True, 3, min_present=2),
        Derivative(True, 3),
    ):
        scripted = torch.jit.script(step)
        assert _same(scripted(x), step(x))


def _track_steps(overrides):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        cfg = compose("recognize", overrides=overrides)
    nodes = OmegaConf.to_container(cfg.recognition.track_features, resolve=True)
    return {track: node["steps"] for track, node in nodes.items()}


def test_the_indoor_dropouts_experiment_takes_the_minimum_over_the_readings_present():
    """The indoor features with ``min_present: 1`` added to the running minimum, nothing else."""
    clean = _track_steps(["experiment=indoor"])
    dropouts = _track_steps(["experiment=indoor_dropouts"])
    assert sorted(dropouts) == sorted(clean) == ["left", "right"]
    for track, steps in clean.items():
        expected = [{**s, "min_present": 1} if s["_target_"] == "hmm2torch.features.RollingMin" else s for s in steps]
        assert dropouts[track] == expected
        assert any(s["_target_"] == "hmm2torch.features.RollingMin" for s in steps)


@pytest.mark.parametrize("reach", [None, 6])
def test_online_detector_and_exported_steps_equal_offline_decoding_with_the_option(tmp_path, reach):
    """A pipeline taking both windows over the readings present (the minimum reaching back or
    not), under ``marginalise``: the online detector (any chunk), the scripted decoder and the
    exported ONNX step give the offline decoder's segments, and the features behind it are the
    pipeline's own."""
    import dataclasses

    from deploy.deploy_helpers import RAW, make_recogniser, sample_frames

    from hmm2torch.deploy import Detector
    from hmm2torch.features import SelectSensors

    rec = make_recogniser("diag", m=1, dtype=torch.float64, seed=11)
    pipe = FeaturePipeline(
        [
            SelectSensors(["s0", "s2", "s3"]),
            RollingMin(3, min_present=1, reach=reach),
            Derivative(keep=True, window=3, min_present=2),
            Normalize(),
        ]
    )
    pipe.bind(RAW)
    pipe.fit([torch.randn(200, 4, generator=torch.Generator().manual_seed(4)) * 2 + 1])
    rec = dataclasses.replace(rec, pipeline=pipe, missing="marginalise")
    x = sample_frames(rec, 300, seed=12)
    gaps = torch.rand(x.shape, generator=torch.Generator().manual_seed(5)) < 0.2
    x[gaps] = NAN
    x[100:104, 2] = NAN  # a burst longer than the window: features missing there
    dec = rec.decoder(max_lag=120)
    feats = pipe(x)
    assert bool(torch.isnan(feats).any()) and float(torch.isnan(feats).double().mean()) < 0.1
    offline = [(rec.label_names[int(lab)], int(s), int(e)) for lab, s, e in dec(x)[3].tolist()]
    assert len(offline) > 2
    for chunk in (1, 7):
        ev = Detector(dec, missing="marginalise").run(x, chunk=chunk)
        assert [(e.label, e.start, e.end) for e in ev] == offline
    scripted = Detector(torch.jit.script(dec), missing="marginalise").run(x, chunk=5)
    assert [(e.label, e.start, e.end) for e in scripted] == offline
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    from hmm2torch.deploy.export import export
    from hmm2torch.deploy.host import load_detector

    paths = export(rec, str(tmp_path / "m"), "det", max_lag=120, onnx_window=8)
    ev = load_detector(paths["metadata"], runtime="onnx", missing="marginalise").run(x.numpy(), chunk=13)
    assert [(e.label, e.start, e.end) for e in ev] == offline


def _features_steps(overrides):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        cfg = compose("recognize", overrides=overrides)
    return OmegaConf.to_container(cfg.features, resolve=True)["steps"], cfg


def test_the_rover_dropouts_experiment_takes_the_slope_over_the_readings_present():
    """rover_8's features with ``min_present: 6`` added to the derivative, nothing else; dropouts
    in every run, the three ways compared."""
    clean, clean_cfg = _features_steps(["experiment=rover_8_seeds"])
    dropouts, cfg = _features_steps(["experiment=rover_8_dropouts"])
    expected = [{**s, "min_present": 6} if s["_target_"] == "hmm2torch.features.Derivative" else s for s in clean]
    assert dropouts == expected and any(s["_target_"] == "hmm2torch.features.Derivative" for s in clean)
    assert cfg.corpus.faults.enabled and list(cfg.corpus.faults.kinds) == ["dropout"]
    assert cfg.missing == "marginalise" and list(cfg.compare.missing) == ["marginalise", "drop_frames", "impute_mean"]
    assert cfg.corpus.n_test == clean_cfg.corpus.n_test and cfg.seeds == clean_cfg.seeds
