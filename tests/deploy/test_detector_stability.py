"""Long runs through the TorchScript detector keep bounded buffers (a small version of
scripts/bench_detector_stability.py: buffer sizes and event bookkeeping, no timing)."""

from __future__ import annotations

import pytest
import torch

from deploy_helpers import make_recogniser, sample_frames
from hmm2torch.deploy import Detector, export, load_detector


@pytest.fixture(autouse=True)
def one_thread():
    """Per-frame pushes are tiny ops: with several intra-op threads on a loaded machine each one
    waits for the pool (the scripts and the benchmark use one thread too)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def artefact(tmp_path_factory):
    rec = make_recogniser("diag", m=1, dtype=torch.float32, seed=31)
    out = tmp_path_factory.mktemp("stab")
    return rec, export(rec, str(out), "det", max_lag=12, onnx_window=None)


def _long_run(det, frames, n):
    """Push ``n`` frames (cycling over ``frames``) one by one; track the decoder's buffers."""
    widths, events = [], []
    shapes = {(det.chart.shape, det.context.shape, det.buffer.shape)}
    for t in range(n):
        events += det.push(frames[t % frames.shape[0]])
        widths.append(int(det.traceback.anc.shape[1]))
        shapes.add((det.chart.shape, det.context.shape, det.buffer.shape))
        assert det.n_frames == t + 1
        assert det.n_committed + det.traceback.anc.shape[1] == t + 1  # every frame committed or undecided
    return widths, events, shapes


# three passes over the 997 frames (a few hundred events, forced decisions) in the default suite;
# twenty thousand frames, the same checks over a longer run, marked slow
@pytest.mark.parametrize(
    "kind, n",
    [
        ("replay", 3_000),
        ("shuffled", 3_000),
        pytest.param("replay", 20_000, marks=pytest.mark.slow),
        pytest.param("shuffled", 20_000, marks=pytest.mark.slow),
    ],
)
def test_long_runs_keep_bounded_buffers(artefact, kind, n):
    rec, paths = artefact
    det = load_detector(paths["torchscript"])
    frames = sample_frames(rec, 997, seed=32)
    if kind == "shuffled":  # frames in random order: labels change often, paths merge late
        frames = frames[torch.randperm(997, generator=torch.Generator().manual_seed(33))]
    widths, events, shapes = _long_run(det, frames, n)
    assert max(widths) <= det.max_lag == 12
    assert len(shapes) == 1  # chart, context and buffer never grow
    events += det.flush()
    assert events[0].start == 0 and events[-1].end == n
    assert all(a.end == b.start for a, b in zip(events[:-1], events[1:]))  # covering, in order
    assert all(1 <= e.latency <= det.max_lag + 1 for e in events[:-1])
    assert len(events) > 100 and det.n_forced > 0  # the fixed-lag fallback was exercised
    # after the flush the decoder is empty again
    assert det.n_frames == 0 and det.traceback.anc.shape[1] == 0


def test_long_run_equals_eager_decoder(artefact):
    """The scripted decoder's bookkeeping over a long run equals the eager one's."""
    rec, paths = artefact
    frames = sample_frames(rec, 500, seed=34)
    x = frames.repeat(4, 1)
    scripted = load_detector(paths["torchscript"]).run(x)
    eager = Detector(rec.decoder(max_lag=12)).run(x)
    assert scripted == eager
