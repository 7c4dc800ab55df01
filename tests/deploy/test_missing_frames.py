"""The missing-reading policy of the recogniser, the streaming decoder, the online detectors and
the exported artefacts: ``"error"`` refuses a NaN frame naming its frame and sensor;
``"marginalise"`` drops a NaN feature from the density (oracle: the Gaussian of the observed
features, computed directly), is bit-identical to ``"error"`` on complete frames, and is refused
honestly where the runtime cannot do it."""

from __future__ import annotations

import dataclasses
import inspect
import math

import numpy as np
import pytest
import torch

from deploy_helpers import make_recogniser, sample_frames
from hmm2torch.deploy import Detector
from hmm2torch.deploy.bridge import Recogniser
from hmm2torch.deploy.host import ModuleDetector, check_frames, load_detector
from hmm2torch.model import HMM2


def _marginal(rec: Recogniser, rec_m: Recogniser):
    return rec.decoder(max_lag=200), rec_m.decoder(max_lag=200)


def _oracle_log_obs(em, feats: np.ndarray) -> np.ndarray:
    """(T, N) log-density of the observed features of every frame: per component the Gaussian
    of the observed dimensions (diagonal or spherical), log-sum-exp over components."""
    w = em.log_weights.detach().double().numpy()  # (N, M)
    mu = em.means.detach().double().numpy()  # (N, M, D)
    lv = em.log_var.detach().double().numpy()
    N, M, D = mu.shape
    if lv.ndim == 2:
        lv = np.repeat(lv[..., None], D, -1)
    out = np.empty((feats.shape[0], N))
    for t, x in enumerate(feats):
        obs = ~np.isnan(x)
        comp = w - 0.5 * (
            obs.sum() * math.log(2 * math.pi)
            + lv[..., obs].sum(-1)
            + ((x[obs] - mu[..., obs]) ** 2 * np.exp(-lv[..., obs])).sum(-1)
        )
        out[t] = np.logaddexp.reduce(comp, axis=-1)
    return out


@pytest.mark.parametrize("cov,m", [("diag", 1), ("diag", 3), ("spherical", 2)])
def test_streaming_density_is_the_marginal_of_the_observed_features(cov, m):
    rec = make_recogniser(cov, m=m, dtype=torch.float64, seed=3)
    dec_e, dec_m = _marginal(rec, dataclasses.replace(rec, missing="marginalise"))
    gen = torch.Generator().manual_seed(0)
    feats = torch.randn(40, rec.network.emission.n_features, generator=gen, dtype=torch.float64)
    feats[torch.rand(feats.shape, generator=gen) < 0.3] = float("nan")
    feats[5] = float("nan")  # nothing observed: log-density 0
    feats[6:9] = torch.randn(3, feats.shape[1], generator=gen, dtype=torch.float64)  # complete frames
    got = dec_m.log_obs(feats).numpy()
    np.testing.assert_allclose(got, _oracle_log_obs(rec.network.emission, feats.numpy()), rtol=1e-12, atol=1e-12)
    assert np.abs(got[5]).max() < 1e-12  # 0 up to rounding of the constant terms
    assert torch.equal(dec_m.log_obs(feats[6:9]), dec_e.log_obs(feats[6:9]))  # complete: bit-identical


def test_error_policy_names_frame_and_sensor_everywhere():
    rec = make_recogniser("diag", m=1, dtype=torch.float64, seed=11)
    x = sample_frames(rec, 60, seed=12)
    x[17, 2] = float("nan")
    match = r"frame 17, sensor 's2': NaN \(a missing reading\)"
    with pytest.raises(ValueError, match=match):
        rec.segments(x)
    det = Detector(rec.decoder())  # a bare module knows no sensor names: the column number
    column = r"frame 17, sensor 'column 2': NaN \(a missing reading\)"
    with pytest.raises(ValueError, match=column):
        det.run(x)
    det.reset()
    det.push(x[:10])
    with pytest.raises(ValueError, match=column):
        det.push(x[10:30])
    with pytest.raises(torch.jit.Error, match=r"frame 17, sensor 2"):  # TorchScript wraps its ValueError
        torch.jit.script(rec.decoder())(x)


def test_inf_is_never_missing():
    rec = dataclasses.replace(make_recogniser("diag", seed=11), missing="marginalise")
    x = sample_frames(rec, 30, seed=12)
    x[4, 0] = float("inf")
    with pytest.raises(ValueError, match=r"frame 4, sensor 's0': inf is not finite"):
        rec.features(x)
    with pytest.raises(ValueError, match=r"frame 4, sensor 'column 0': inf is not finite"):
        Detector(rec.decoder(), missing="marginalise").run(x)
    with pytest.raises(ValueError, match=r"frame 4, sensor 0"):
        rec.decoder()(x)
    with pytest.raises(ValueError, match=r"beyond the float32 range"):
        check_frames(np.full((1, 2), 1e300), 2, missing="marginalise")


def test_policy_values_and_runtimes_that_cannot_marginalise():
    rec = make_recogniser("diag", seed=11)
    with pytest.raises(ValueError, match=r"^missing: expected one of \['error', 'marginalise'\]"):
        dataclasses.replace(rec, missing="drop")
    with pytest.raises(ValueError, match=r"^missing: expected one of"):
        Detector(rec.decoder(), missing=None)
    with pytest.raises(ValueError, match=r"built with missing='error' and cannot marginalise"):
        Detector(rec.decoder(), missing="marginalise")
    full = dataclasses.replace(make_recogniser("full", seed=2), missing="marginalise")
    with pytest.raises(ValueError, match=r"not available for a full-covariance Gaussian emission"):
        full.decoder()


def test_online_marginalising_detector_equals_offline_and_counts_missing():
    rec = dataclasses.replace(make_recogniser("diag", m=1, dtype=torch.float64, seed=11), missing="marginalise")
    x = sample_frames(rec, 400, seed=12)
    clean = [(rec.label_names[int(l)], int(s), int(e)) for l, s, e in rec.decoder()(x)[3].tolist()]
    x[150:170, 3] = float("nan")  # a burst on one sensor
    x[260, :] = float("nan")  # a frame with nothing observed
    dec = rec.decoder(max_lag=200)
    labels, _, score, segs = dec(x)
    assert math.isfinite(float(score))
    offline = [(rec.label_names[int(l)], int(s), int(e)) for l, s, e in segs.tolist()]
    # not one segment to the end of the run: the decode goes on after the missing readings
    assert len(offline) > 3 and offline[-1][1] > 270
    # far from the missing readings the decode is the clean one
    assert [s for s in offline if s[2] < 140] == [s for s in clean if s[2] < 140]
    for chunk in (1, 7):
        det = Detector(dec, missing="marginalise")
        ev = det.run(x, chunk=chunk)
        assert [(e.label, e.start, e.end) for e in ev] == offline
        assert det.n_missing == 20 + 4
    scripted = Detector(torch.jit.script(dec), missing="marginalise").run(x, chunk=5)
    assert [(e.label, e.start, e.end) for e in scripted] == offline


def test_export_records_the_policy_and_the_onnx_host_refuses_what_it_cannot(tmp_path):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    from hmm2torch.deploy.export import export

    rec = make_recogniser("diag", m=2, dtype=torch.float64, seed=5)
    plain = export(rec, str(tmp_path / "e"), "det", max_lag=60, onnx_window=8)
    for runtime, path in (("onnx", plain["metadata"]), ("torchscript", plain["torchscript"])):
        with pytest.raises(ValueError, match=r"exported with missing='error' and its step cannot marginalise"):
            load_detector(path, runtime=runtime, missing="marginalise")
    rec_m = dataclasses.replace(rec, missing="marginalise")
    paths = export(rec_m, str(tmp_path / "m"), "det", max_lag=60, onnx_window=8)
    x = sample_frames(rec, 230, seed=6)
    x[40:55, 0] = float("nan")
    x[120, :] = float("nan")
    ref = [(rec.label_names[int(l)], int(s), int(e)) for l, s, e in rec_m.decoder(max_lag=60)(x)[3].tolist()]
    for runtime, path in (("onnx", paths["metadata"]), ("torchscript", paths["torchscript"])):
        det = load_detector(path, runtime=runtime, missing="marginalise")
        assert det.meta["missing"] == "marginalise"
        ev = det.run(x.numpy(), chunk=13)
        assert [(e.label, e.start, e.end) for e in ev] == ref
        assert det.n_missing == 15 + 4
        with pytest.raises(ValueError, match=r"frame 40, sensor 's0': NaN"):
            load_detector(path, runtime=runtime).run(x.numpy())


def test_recogniser_checkpoint_keeps_the_policy(tmp_path):
    rec = dataclasses.replace(make_recogniser("diag", seed=11), missing="marginalise")
    back = Recogniser.load(rec.save(str(tmp_path / "r.pt")))
    assert back.missing == "marginalise"
    st = rec.state()
    del st["missing"]  # a checkpoint written before the policy existed
    assert Recogniser.from_state(st).missing == "error"


@pytest.mark.skipif(
    "missing" not in inspect.signature(HMM2.viterbi).parameters,
    reason="the model's marginalising path (HMM2.viterbi(missing=...)) is not in this tree yet",
)
def test_recogniser_decode_goes_through_the_models_marginalising_path():
    rec = dataclasses.replace(make_recogniser("diag", m=1, dtype=torch.float64, seed=11), missing="marginalise")
    x = sample_frames(rec, 300, seed=12)
    x[100:120, 2] = float("nan")
    x[200, :] = float("nan")
    ref = [(rec.label_names[int(l)], int(s), int(e)) for l, s, e in rec.decoder()(x)[3].tolist()]
    assert [tuple(s) for s in rec.segments(x)] == ref


def test_module_detector_on_a_foreign_module_with_marginalise():
    class NotADecoder(torch.nn.Module):
        missing = "marginalise"

    with pytest.raises(ValueError, match=r"^decoder: not a StreamingDecoder"):
        ModuleDetector(NotADecoder(), missing="marginalise")
