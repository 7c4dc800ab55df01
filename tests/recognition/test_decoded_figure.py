"""The true / decoded figure of a recognition run has a decoded panel for every track: one figure
when the tracks share their frames (two pipelines of the same frames included), one per pipeline
otherwise."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch

import hmm2torch.corpora.plots as plots
from hmm2torch.experiments.config import RecognizeConfig
from hmm2torch.experiments.recognize.report import _decoded_figures


def _job(lengths: dict[str, int]):
    features = {
        t: SimpleNamespace(frames={"r0": torch.zeros(n, 2)}, prepared={"r0": SimpleNamespace(run_id="r0", track=t)})
        for t, n in lengths.items()
    }
    data = SimpleNamespace(tracks=list(lengths), features=features, test_runs=[SimpleNamespace(run_id="r0")])
    test = SimpleNamespace(hyps={t: [[f"{t}-segments"]] for t in lengths})
    return data, test


@pytest.mark.parametrize(
    "lengths,figures",
    [
        ({"left": 50, "right": 50}, {"test/decoded/r0": {"left", "right"}}),
        ({"left": 50, "right": 48}, {"test/decoded/r0/left": {"left"}, "test/decoded/r0/right": {"right"}}),
    ],
)
def test_every_track_has_its_decoded_panel(monkeypatch, lengths, figures):
    logged = {}
    monkeypatch.setattr(plots, "default_panels", lambda run: [(["s1"], "left"), (["s2"], "right")])
    monkeypatch.setattr(
        plots, "log_run_plot", lambda writer, tag, run, panels, step, decoded, **kw: logged.update({tag: set(decoded)})
    )
    data, test = _job(lengths)
    _decoded_figures(None, RecognizeConfig(), data, test, step=3)
    assert logged == figures
