"""Online detection: events equal the offline segments when the lag suffices; latency bounded."""

from __future__ import annotations

import pytest
import torch

from deploy_helpers import make_recogniser, sample_frames
from hmm2torch.deploy import Detector, StreamingDecoder


@pytest.fixture(scope="module")
def rec():
    return make_recogniser("diag", m=1, dtype=torch.float64, seed=11)


@pytest.mark.parametrize("chunk", [1, 4, 50])
def test_events_equal_offline(rec, chunk):
    x = sample_frames(rec, 400, seed=12)
    ref = [tuple(s) for s in rec.segments(x)]
    det = Detector(rec.decoder(max_lag=200))
    ev = det.run(x, chunk=chunk)
    assert [(e.label, e.start, e.end) for e in ev] == ref
    assert det.n_forced == 0
    assert all(e.emitted_at >= e.end - 1 for e in ev)  # never before the feature ends
    # emitted in order, and while streaming (not all at the flush)
    assert [e.end for e in ev] == sorted(e.end for e in ev)
    assert sum(e.emitted_at < x.shape[0] - 1 for e in ev) >= len(ev) - 2


def test_scripted_streaming_equals_eager(rec):
    x = sample_frames(rec, 300, seed=13)
    a = Detector(rec.decoder(max_lag=15)).run(x)
    b = Detector(torch.jit.script(rec.decoder(max_lag=15))).run(x, chunk=3)
    assert a == b


@pytest.mark.parametrize("max_lag", [1, 4])
def test_forced_decisions_do_not_depend_on_the_block_size(rec, max_lag):
    """A forced (lag-exhausted) decision prunes the chart at once: the rest of a pushed block is
    stepped again from the pruned chart, so every chunk size gives the frame-by-frame events."""
    # 60 frames: a block of them all re-steps its rest after every forced decision (quadratic)
    x = sample_frames(rec, 60, seed=16)
    det = Detector(rec.decoder(max_lag=max_lag))
    ref = det.run(x)
    assert det.n_forced > 0
    for chunk in (2, 7, 60):
        assert det.run(x, chunk=chunk) == ref


@pytest.mark.parametrize("max_lag", [1, 3, 8])
def test_latency_bounded_by_lag(rec, max_lag):
    x = sample_frames(rec, 400, seed=14)
    det = Detector(rec.decoder(max_lag=max_lag))
    ev = det.run(x)
    T = x.shape[0]
    assert ev[0].start == 0 and ev[-1].end == T
    assert all(a.end == b.start for a, b in zip(ev[:-1], ev[1:]))  # a covering segmentation
    for e in ev[:-1]:
        assert 1 <= e.latency <= max_lag + 1
    if max_lag == 1:
        assert det.n_forced > 0


def test_reset_and_reuse(rec):
    x = sample_frames(rec, 120, seed=15)
    det = Detector(rec.decoder())
    first = det.run(x)
    det.push(x[:30])
    det.reset()
    assert det.run(x) == first


def test_bad_arguments(rec):
    with pytest.raises(ValueError, match="max_lag"):
        rec.decoder(max_lag=0)
    det = Detector(rec.decoder())
    with pytest.raises(ValueError, match="frames"):
        det.push(torch.zeros(2, 3))
    with pytest.raises(ValueError, match="chunk"):
        det.run(torch.zeros(5, 4), chunk=0)
    with pytest.raises(ValueError, match="frames"):
        rec.decode(torch.zeros(5, 2))
    assert isinstance(rec.decoder(), StreamingDecoder)
