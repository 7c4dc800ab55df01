"""Neural emissions take missing readings as input: NaN read as 0 after standardisation plus one
indicator channel per feature (an approximation, not a marginalisation); without the option a
NaN is refused clearly; the export copy scores the same."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hmm2torch import HMM2
from hmm2torch.neural import build_neural_emission, context_windows, emission_from_config

NAN = float("nan")


def _emission(indicators: bool, encoding: str = "standard", ring_pool=()):
    em = build_neural_emission(
        3,
        4,
        network="mlp",
        hidden=8,
        layers=1,
        dropout=0.0,
        context=(1, 1),
        encoding=encoding,
        n_bins=4,
        ring_pool=ring_pool,
        missing_indicators=indicators,
        net_dtype="float64",
    )
    frames = torch.randn(50, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    em.initialize(frames, torch.arange(50) % 3)
    return em.eval()


def _gappy(seed: int = 1) -> torch.Tensor:
    x = torch.randn(2, 6, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))
    x[0, 2, 1] = x[1, 0] = x[1, 4, 3] = NAN
    return x


@pytest.mark.parametrize("encoding", ["standard", "ple"])
def test_network_sees_zero_filled_standardised_frames_and_the_mask(encoding):
    em = _emission(True, encoding)
    x = _gappy()
    absent = torch.isnan(x)
    z = torch.where(absent, torch.zeros_like(x), (x - em.input_mean) / em.input_std)
    if encoding == "ple":
        edges = em.bin_edges
        e = ((z.unsqueeze(-1) - edges[:, :-1]) / (edges[:, 1:] - edges[:, :-1]).clamp_min(1e-6)).clamp(0, 1)
        z = torch.cat([z, e.flatten(-2)], -1)
    z = torch.cat([z, absent.double()], -1)
    assert em.encoded_features == z.shape[-1]
    with torch.no_grad():
        ref = torch.log_softmax(em.network(context_windows(z, 1, 1)), -1) - em.log_prior
        got = em.log_prob(x)
    assert torch.allclose(got, ref, rtol=0, atol=1e-12)
    assert bool(torch.isfinite(got).all())
    # without the option a gap reaches the network as NaN
    with torch.no_grad(), pytest.raises(ValueError, match="network: produced NaN"):
        _emission(False, encoding).log_prob(x)
    # the export copy scores the same, ring pooling included
    pooled = _emission(True, encoding, ring_pool=(3,))
    with torch.no_grad():
        assert torch.allclose(pooled.scorer()(x), pooled.log_prob(x), rtol=0, atol=1e-12)


def test_model_marginalise_uses_the_indicators_and_refuses_without_them():
    x = _gappy()
    with_mask = HMM2(3, _emission(True))
    ll = with_mask.log_likelihood(x, missing="marginalise")
    assert bool(torch.isfinite(ll).all())
    with pytest.raises(ValueError, match="x: contains NaN"):
        with_mask.log_likelihood(x)
    plain = HMM2(3, _emission(False))
    with pytest.raises(ValueError, match="missing: NeuralEmission cannot marginalise"):
        plain.log_likelihood(x, missing="marginalise")


def test_normalisation_from_readings_present_and_config_round_trip():
    em = _emission(True)
    frames = torch.randn(40, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    frames[::3, 2] = NAN
    em.fit_normalization(frames)
    f = frames.numpy()
    np.testing.assert_allclose(em.input_mean.numpy(), np.nanmean(f, 0), rtol=1e-12)
    np.testing.assert_allclose(em.input_std.numpy(), np.nanstd(f, 0, ddof=1), rtol=1e-12)
    again = emission_from_config(em.to_config(), em.state_dict()).eval()
    assert again.missing_indicators
    with torch.no_grad():
        assert torch.equal(again.log_prob(_gappy()), em.log_prob(_gappy()))
    assert not emission_from_config(_emission(False).to_config()).missing_indicators
