"""The semi-supervised passes score frames by their complete densities: a job under
``missing: marginalise`` whose training runs' features hold a missing value is refused by name
before any track trains, and complete features pass."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from recognition_helpers import recognize_cfg

from hmm2torch.experiments.config import to_recognize_config
from hmm2torch.experiments.recognize import run
from hmm2torch.experiments.recognize.cache import Cache
from hmm2torch.experiments.recognize.data import prepare_data
from hmm2torch.experiments.recognize.semi import refuse_missing_readings

DROPOUTS = [
    "experiment=indoor_dropouts",  # missing: marginalise, a fifth of the readings missing
    "seeds=null",
    "compare=null",
    "corpus.n_train=6",
    "corpus.n_test=1",
    "validation.n_runs=1",
    "em.n_iter=1",
    "recognition.penalty_sweep=[]",
    "recognition.semi_supervised.labelled_fraction=0.5",
    "recognition.semi_supervised.n_iter=1",
]


def test_missing_feature_values_in_the_training_runs_are_refused_before_training(tmp_path, monkeypatch):
    from hmm2torch.experiments.recognize import train as train_stage

    def no_training(*args, **kwargs):
        raise AssertionError("a track trained before the refusal")

    monkeypatch.setattr(train_stage, "_supervised_track", no_training)
    with pytest.raises(ValueError, match=r"^missing: 'marginalise': the semi-supervised passes") as exc:
        run(recognize_cfg(tmp_path, DROPOUTS))
    msg = str(exc.value)
    assert "recognition.semi_supervised" in msg and "labelled_fraction=1" in msg
    assert "missing feature value(s)" in msg


def test_complete_features_and_no_passes_are_not_refused(tmp_path):
    typed = to_recognize_config(recognize_cfg(tmp_path, DROPOUTS))
    data = prepare_data(typed, Cache(None))
    counted = {
        t: sum(int(torch.isnan(data.features[t].frames[r.run_id]).sum()) for r in data.train_runs) for t in data.tracks
    }
    assert all(n > 0 for n in counted.values()), counted
    with pytest.raises(ValueError, match=rf"training run\(s\) hold {counted[data.tracks[0]]} missing"):
        refuse_missing_readings(typed, data)
    no_passes = dataclasses.replace(
        typed,
        recognition=dataclasses.replace(
            typed.recognition,
            semi_supervised=dataclasses.replace(typed.recognition.semi_supervised, n_iter=0),
        ),
    )
    refuse_missing_readings(no_passes, data)
    for t in data.tracks:
        feats = data.features[t]
        feats.frames = {k: torch.nan_to_num(v) for k, v in feats.frames.items()}
    refuse_missing_readings(typed, data)
