"""Features propagate missing readings (NaN) without spreading them: a derived value is missing
exactly when an input it uses is missing, its value never depends on a missing reading, and
normalisation statistics come from the readings present; fully observed input is unchanged."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hmm2torch.features import Derivative, FeaturePipeline, Normalize, RollingMin

NAN = float("nan")


def _with_gaps(seed: int, T: int = 12, D: int = 3) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(T, D, generator=g, dtype=torch.float64)
    x[torch.rand(T, D, generator=g) < 0.25] = NAN
    x[0, 0] = NAN  # the stand-in for frames before the start
    return x


def _used_frames(t: int, lags) -> list[int]:
    return [max(t - lag, 0) for lag in lags]


@pytest.mark.parametrize("window", [2, 3, 4, 5])
def test_derivative_missing_exactly_where_a_weighted_input_is(window):
    step = Derivative(window=window)
    x = _with_gaps(window)
    d = step(x)
    used = [lag for lag in range(window) if step.lag_weights[lag] != 0]
    missing = torch.isnan(x)
    for t in range(x.shape[0]):
        expect = missing[_used_frames(t, used)].any(0)
        assert torch.equal(torch.isnan(d[t]), expect), t
    # present values do not depend on the missing readings
    other = torch.where(missing, torch.full_like(x, 1e3), x)
    d_other = step(other)
    present = ~torch.isnan(d)
    assert torch.equal(d[present], d_other[present])


@pytest.mark.parametrize("window", [2, 3, 5])
def test_derivative_of_fully_observed_input_is_unchanged(window):
    """Against the formula with every lag, the zero-weight centre included."""
    step = Derivative(window=window, keep=True)
    x = torch.randn(2, 9, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    ref = torch.zeros_like(x)
    n = x.shape[-2]
    first = x.narrow(-2, 0, 1)
    for lag in range(window):
        shifted = x if lag == 0 else torch.cat([first.expand_as(x.narrow(-2, 0, lag)), x.narrow(-2, 0, n - lag)], -2)
        ref = ref + step.lag_weights[lag] * shifted
    assert torch.equal(step(x), torch.cat([x, ref], -1))


def test_rolling_min_missing_exactly_where_its_window_is():
    step = RollingMin(window=3)
    x = _with_gaps(7)
    y = step(x)
    missing = torch.isnan(x)
    for t in range(x.shape[0]):
        expect = missing[max(0, t - 2) : t + 1].any(0)
        assert torch.equal(torch.isnan(y[t]), expect), t
    present = ~torch.isnan(y)
    assert torch.equal(y[present], step(torch.where(missing, torch.full_like(x, 1e3), x))[present])


def test_normalize_statistics_over_readings_present():
    xs = [_with_gaps(1).float(), _with_gaps(2, T=7).float()]
    step = Normalize()
    step.fit(xs)
    cat = torch.cat(xs).double().numpy()
    np.testing.assert_allclose(step.mean.numpy(), np.nanmean(cat, 0), rtol=1e-6)
    np.testing.assert_allclose(step.std.numpy(), np.nanstd(cat, 0), rtol=1e-6)
    out = step(xs[0])
    assert torch.equal(torch.isnan(out), torch.isnan(xs[0]))  # nothing spreads
    with pytest.raises(ValueError, match="column 1 has no reading"):
        Normalize().fit([torch.tensor([[1.0, NAN], [2.0, NAN]])])


def test_normalize_of_fully_observed_input_is_unchanged():
    xs = [torch.randn(10, 3, generator=torch.Generator().manual_seed(3)), torch.randn(4, 3)]
    step = Normalize()
    step.fit(xs)
    cat = torch.cat(xs).double()
    assert torch.equal(step.mean, cat.mean(0).float())
    assert torch.equal(step.std, cat.std(0, unbiased=False).clamp_min(1e-6).float())


def test_pipeline_propagates_missing_and_refuses_inf():
    pipe = FeaturePipeline([Derivative(keep=True, window=3), Normalize()])
    xs = [_with_gaps(4).float(), _with_gaps(5).float()]
    pipe.fit(xs)
    out = pipe(xs[0])
    assert bool(torch.isfinite(out[~torch.isnan(out)]).all())
    assert not bool(torch.isnan(out).all(0).any())  # no column lost to one NaN
    bad = xs[1].clone()
    bad[4, 2] = float("inf")
    with pytest.raises(ValueError, match=r"data\[1\]: inf at frame 4, column 2"):
        FeaturePipeline([Normalize()]).fit([xs[0], bad])
