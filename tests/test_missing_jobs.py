"""The jobs' ``missing`` key: under ``error`` (default) a missing reading stops the job in its
data stage, before any training, naming the file / run, row and column; ``marginalise`` keeps
and counts the missing readings (summary.json's ``missing`` entry) and refuses, by count and
before any training, where the job's stages cannot marginalise yet; inf is always refused."""

from __future__ import annotations

import types

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.errors import InstantiationException
from omegaconf import open_dict

from hmm2torch.corpora import CorpusFormatError
from hmm2torch.experiments import CONFIG_DIR
from hmm2torch.experiments import recognize as E
from hmm2torch.experiments.config import to_recognize_config
from hmm2torch.experiments.recognize.cache import Cache
from hmm2torch.experiments.recognize.data import missing_summary, prepare_data
from hmm2torch.experiments.train import check_training_readings

TABLE = [
    "corpus=table",
    "features=table",
    "recognition=table",
    "corpus.path=log.csv",
    "corpus.sensor_prefix=sonar_",
    "corpus.label_column=lab",
    "corpus.time_column=t",
    "corpus.labels=[a,b]",
    'recognition.grammar="(a | b)+"',
    "hmm.n_states=2",
    "em.embedded_iter=0",
]


def _compose(overrides):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        cfg = compose("recognize", overrides=list(overrides))
    with open_dict(cfg):
        cfg.output_dir = "unused"
    return cfg


def _write_log(path, T=120, blank=None):
    rng = np.random.default_rng(0)
    lab = ["a" if (i // 20) % 2 == 0 else "b" for i in range(T)]
    x = np.where(np.array(lab) == "a", 0.0, 3.0)[:, None] + rng.normal(scale=0.5, size=(T, 2))
    rows = []
    for i in range(T):
        cells = [f"{0.5 * i:g}", f"{x[i, 0]:.6f}", f"{x[i, 1]:.6f}", lab[i]]
        if blank is not None and i == blank[0]:
            cells[blank[1]] = ""
        rows.append(",".join(cells))
    path.write_text("t,sonar_1,sonar_2,lab\n" + "\n".join(rows) + "\n")


def test_own_table_with_a_blank_cell_is_refused_before_training_by_default(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    _write_log(tmp_path / "log.csv", blank=(30, 2))
    cfg = to_recognize_config(_compose(TABLE))
    assert cfg.missing == "error"
    # Hydra wraps what the loader raises; the message is the reader's
    with pytest.raises(InstantiationException, match=r"log\.csv:32: column 'sonar_2': NaN \(a missing reading\)"):
        prepare_data(cfg, Cache(None))
    cfg = to_recognize_config(_compose(TABLE + ["missing=marginalise"]))
    corpus = E.load_corpus(cfg)
    assert sum(int(np.isnan(r.frames).sum()) for r in corpus.runs) == 1
    with pytest.raises(ValueError, match=r"^missing: 'marginalise': 1 readings are missing .*do not marginalise yet"):
        prepare_data(cfg, Cache(None))


def test_complete_data_under_marginalise_reports_zero_missing(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    _write_log(tmp_path / "log.csv")
    data = prepare_data(to_recognize_config(_compose(TABLE + ["missing=marginalise"])), Cache(None))
    assert set(data.missing_readings) == {r.run_id for r in data.corpus.runs}
    assert missing_summary("marginalise", data.missing_readings) == {
        "policy": "marginalise",
        "readings": 0,
        "per_run": {},
    }
    assert missing_summary("marginalise", {"r0": 0, "r1": 3}) == {
        "policy": "marginalise",
        "readings": 3,
        "per_run": {"r1": 3},
    }
    with pytest.raises(ValueError, match=r"^missing: expected one of \['error', 'marginalise'\], got 'skip'"):
        prepare_data(to_recognize_config(_compose(TABLE + ["missing=skip"])), Cache(None))


def test_simulated_dropouts_are_refused_by_run_frame_and_column():
    overrides = [
        "corpus.n_train=2",
        "corpus.n_test=1",
        "corpus.faults.enabled=true",
        "corpus.faults.fraction=1.0",
        "corpus.faults.kinds=[dropout]",
        "corpus.faults.dropout_rate=0.05",
    ]
    cfg = to_recognize_config(_compose(overrides))
    corpus = E.load_corpus(cfg)
    run = next(r for r in corpus.runs if np.isnan(r.frames).any())
    frame, col = np.argwhere(np.isnan(run.frames))[0]
    message = rf"^corpus 'indoor': run '{run.run_id}': frame {frame}: column '{run.sensor_names[col]}': NaN"
    with pytest.raises(CorpusFormatError, match=message):
        prepare_data(cfg, Cache(None))
    with pytest.raises(ValueError, match=r"^missing: 'marginalise': \d+ readings are missing"):
        prepare_data(to_recognize_config(_compose(overrides + ["missing=marginalise"])), Cache(None))


def test_training_job_data_is_checked_by_sequence_frame_and_feature():
    x = torch.zeros(3, 5, 2, dtype=torch.float64)
    lengths = torch.tensor([5, 3, 4])
    x[1, 4, 0] = float("nan")  # padding: never read
    dm = types.SimpleNamespace(x=x, lengths=lengths, val=None)
    assert check_training_readings(dm, "d.npz", "error") == 0
    x[2, 1, 1] = float("nan")
    with pytest.raises(ValueError, match=r"^d\.npz: sequence 2, frame 1, feature 1: NaN \(a missing reading\)"):
        check_training_readings(dm, "d.npz", "error")
    with pytest.raises(ValueError, match=r"^missing: 'marginalise': d\.npz holds 1 missing readings"):
        check_training_readings(dm, "d.npz", "marginalise")
    val_x = torch.zeros(1, 2, 2, dtype=torch.float64)
    val_x[0, 1, 0] = float("inf")
    dm = types.SimpleNamespace(x=torch.zeros(1, 2, 2), lengths=torch.tensor([2]), val=(val_x, torch.tensor([2])))
    with pytest.raises(ValueError, match=r"^d\.npz: validation sequence 0, frame 1, feature 0: inf is not a finite"):
        check_training_readings(dm, "d.npz", "marginalise")
