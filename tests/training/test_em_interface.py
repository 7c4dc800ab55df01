"""EM reaches emissions only through the Emission interface, keeps its statistics on the
structure, and runs on the model's device without host round trips."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from hmm2torch import HMM2, Emission, GaussianMixture
from hmm2torch.training import fit
from hmm2torch.training.em import EMConfig, accumulate, m_update, new_stats
from hmm2torch.training.data import known_hmm2, sample_padded


class UnitGaussian(Emission):
    """A minimal family: one unit-variance isotropic Gaussian per state (centres only). It has
    no weights, means or covariances attributes, so training can only use the interface."""

    def __init__(self, n_states: int, n_features: int) -> None:
        super().__init__()
        self.n_states, self.n_features = n_states, n_features
        self.centres = nn.Parameter(torch.zeros(n_states, n_features, dtype=torch.float64))

    @property
    def dtype(self) -> torch.dtype:
        return self.centres.dtype

    def log_prob(self, x):
        d = x[..., None, :] - self.centres
        return -0.5 * (d * d).sum(-1) - 0.5 * self.n_features * math.log(2 * math.pi)

    def init_stats(self):
        z = dict(dtype=torch.float64, device=self.centres.device)
        return {"occ": torch.zeros(self.n_states, **z), "sum": torch.zeros(self.n_states, self.n_features, **z)}

    def accumulate(self, stats, frames, state_weights, scores=None):
        stats["occ"] += state_weights.double().sum(0)
        stats["sum"] += state_weights.double().T @ frames.double()

    @torch.no_grad()
    def update(self, stats, **options):
        occ = stats["occ"]
        new = stats["sum"] / occ.clamp_min(1e-12)[:, None]
        self.centres.copy_(torch.where(occ[:, None] > 0, new, self.centres))
        return {"skipped_states": occ <= 0}

    @torch.no_grad()
    def initialize(self, frames, states, *, variance_floor=None, generator=None):
        for n in range(self.n_states):
            sel = frames[states == n]
            if sel.shape[0]:
                self.centres[n] = sel.double().mean(0)


def _two_state_data(n=40, T=30, seed=0):
    truth = known_hmm2(2, 2, 1, "ergodic", seed=seed, separation=4.0)
    return sample_padded(truth, n, T, T, seed=seed)


def test_a_second_emission_family_trains_through_the_same_em():
    x, ln = _two_state_data()
    em = UnitGaussian(2, 2)
    model = HMM2.from_params(torch.tensor([0.5, 0.5]), torch.full((2, 2), 0.5), torch.full((2, 2, 2), 0.5), em)
    res = fit(model, x, ln, n_iter=15, init="kmeans", tol=0.0)
    lls = [res.initial_log_likelihood] + res.log_likelihoods
    assert all(b >= a - 1e-6 * abs(a) for a, b in zip(lls, lls[1:])), lls
    assert lls[-1] > lls[0]
    # the centres moved to the two clusters of the data
    gmm = GaussianMixture(2, 1, 2, "diag", dtype=torch.float64)
    ref = HMM2.from_params(torch.tensor([0.5, 0.5]), torch.full((2, 2), 0.5), torch.full((2, 2, 2), 0.5), gmm)
    fit(ref, x, ln, n_iter=15, init="kmeans", tol=0.0)
    got = em.centres.detach().sort(0).values
    want = gmm.means.detach()[:, 0].sort(0).values
    torch.testing.assert_close(got, want, atol=0.3, rtol=0)


def test_mixture_schedule_refused_for_a_family_without_components():
    x, ln = _two_state_data(8, 10)
    model = HMM2.from_params(
        torch.tensor([0.5, 0.5]), torch.full((2, 2), 0.5), torch.full((2, 2, 2), 0.5), UnitGaussian(2, 2)
    )
    before = {k: v.clone() for k, v in model.state_dict().items()}
    with pytest.raises(ValueError, match="mixture_schedule"):
        fit(model, x, ln, n_iter=3, mixture_schedule=[1, 2], init="kmeans")
    for k, v in model.state_dict().items():
        assert torch.equal(v, before[k]), k


def test_statistics_live_on_the_structure():
    from hmm2torch.training.build import build_emission, build_model

    model = build_model(build_emission(30, 2, 1, "diag"), 30, topology="left_right")
    s = model.structure
    assert not s.dense and s.n_triples < 4 * 30
    stats = new_stats(model)
    assert stats.trans2.shape == (s.n_triples,) and stats.end2.shape == (s.n_pairs,)


@pytest.mark.parametrize("normalization", ["second_order", "first_order"])
def test_sparse_and_dense_models_train_identically(normalization):
    from hmm2torch.training.build import build_emission

    truth = known_hmm2(3, 2, 1, "left_right", seed=4)
    x, ln = sample_padded(truth, 12, 15, 25, seed=4)
    runs = []
    for sparse in (True, False):
        em = build_emission(3, 2, 1, "diag")
        m = HMM2.from_params(truth.start_probs, truth.trans1, truth.trans2, em, sparse=sparse)
        runs.append(fit(m, x, ln, n_iter=5, tol=0.0, normalization=normalization))
    assert runs[0].log_likelihoods == pytest.approx(runs[1].log_likelihoods, rel=1e-9)


@pytest.mark.parametrize("covariance_type", ["full", "diag"])
@pytest.mark.parametrize("end", ["free", "exit"])
def test_e_step_and_m_step_stay_on_the_meta_device(covariance_type, end):
    """Shape-only run: any host copy or .item() on a meta tensor raises."""
    from hmm2torch.training.build import build_emission, build_model

    model = build_model(build_emission(4, 3, 2, covariance_type), 4, topology="ergodic", end=end)
    model = model.to("meta")
    x = torch.empty(5, 7, 3, dtype=torch.float64, device="meta")
    lengths = torch.empty(5, dtype=torch.long, device="meta")
    stats = new_stats(model)
    accumulate(model, stats, x, lengths, "baum_welch", validate=False)
    floor = torch.empty(3, dtype=torch.float64, device="meta")
    report = m_update(model, stats, EMConfig(), floor)
    assert stats.trans2.device.type == "meta" and stats.log_lik.device.type == "meta"
    assert all(v.device.type == "meta" for v in report.values())
    assert all(p.device.type == "meta" for p in model.parameters())


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_em_on_cuda_matches_cpu():
    from hmm2torch.training.build import build_emission, build_model

    truth = known_hmm2(3, 2, 2, "ergodic", seed=9)
    x, ln = sample_padded(truth, 20, 20, 30, seed=9)
    results = []
    for dev in ("cpu", "cuda"):
        model = build_model(build_emission(3, 2, 2, "full"), 3, topology="ergodic").to(dev)
        res = fit(model, x.to(dev), ln.to(dev), n_iter=5, tol=0.0, init="kmeans", seed=1)
        assert model.trans2_logits.device.type == dev
        results.append(res.log_likelihoods)
    assert results[0] == pytest.approx(results[1], rel=1e-6)


@pytest.mark.parametrize("algorithm", ["baum_welch", "viterbi"])
def test_the_e_step_scores_each_batch_once(algorithm, monkeypatch):
    truth = known_hmm2(3, 2, 2, "left_right", seed=0)
    x, ln = sample_padded(truth, 6, 10, 14, seed=1)
    passes = []
    for method in ("component_log_prob", "_fused"):  # the torch / kernel path, the fused kernel
        original = getattr(GaussianMixture, method)

        def counted(self, frames, *args, _original=original, **kw):
            passes.append(tuple(frames.shape))
            return _original(self, frames, *args, **kw)

        monkeypatch.setattr(GaussianMixture, method, counted)
    stats = accumulate(truth, new_stats(truth), x.to(truth.dtype), ln, algorithm)
    assert passes == [tuple(x.shape)]  # one density pass: the recursion and the statistics share it
    assert float(stats.n_seqs) == 6
