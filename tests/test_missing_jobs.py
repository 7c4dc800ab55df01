"""The jobs' ``missing`` key: under ``error`` (default) a missing reading stops the job in its
data stage, before any training, naming the file / run, row and column; ``marginalise`` keeps
and counts the missing readings (summary.json's ``missing`` entry), and the place-model EM, the
embedded passes and the decoding (recognize job) and EM (train job) integrate them out; the
stages that cannot (gradient training, the hybrid job, the discriminative step) are refused by
count, before any training; inf is always refused."""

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
    data = prepare_data(cfg, Cache(None))
    assert sum(data.missing_readings.values()) == 1
    assert cfg.em.missing == "marginalise"  # the place EM follows the top-level key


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
    data = prepare_data(to_recognize_config(_compose(overrides + ["missing=marginalise"])), Cache(None))
    assert data.missing_readings == {r.run_id: int(np.isnan(r.frames).sum()) for r in corpus.runs}


def test_training_job_data_is_checked_by_sequence_frame_and_feature():
    x = torch.zeros(3, 5, 2, dtype=torch.float64)
    lengths = torch.tensor([5, 3, 4])
    x[1, 4, 0] = float("nan")  # padding: never read
    dm = types.SimpleNamespace(x=x, lengths=lengths, val=None)
    assert check_training_readings(dm, "d.npz", "error") == 0
    x[2, 1, 1] = float("nan")
    with pytest.raises(ValueError, match=r"^d\.npz: sequence 2, frame 1, feature 1: NaN \(a missing reading\)"):
        check_training_readings(dm, "d.npz", "error")
    assert check_training_readings(dm, "d.npz", "marginalise") == 1
    with pytest.raises(ValueError, match=r"^missing: 'marginalise': d\.npz holds 1 missing readings, but the 'Grad"):
        check_training_readings(dm, "d.npz", "marginalise", "GradientModule")
    val_x = torch.zeros(1, 2, 2, dtype=torch.float64)
    val_x[0, 1, 0] = float("inf")
    dm = types.SimpleNamespace(x=torch.zeros(1, 2, 2), lengths=torch.tensor([2]), val=(val_x, torch.tensor([2])))
    with pytest.raises(ValueError, match=r"^d\.npz: validation sequence 0, frame 1, feature 0: inf is not a finite"):
        check_training_readings(dm, "d.npz", "marginalise")


DROPOUTS = [
    "corpus.faults.enabled=true",
    "corpus.faults.fraction=1.0",
    "corpus.faults.kinds=[dropout]",
    "corpus.faults.dropout_rate=0.05",
]


def test_one_missing_policy_per_recognize_job():
    cfg = to_recognize_config(_compose(["missing=marginalise"]))
    assert cfg.em.missing == "marginalise" and cfg.em.options()["missing"] == "marginalise"
    assert to_recognize_config(_compose([])).em.missing == "error"
    with pytest.raises(ValueError, match=r"^em\.missing: 'error' disagrees with the job's missing: 'marginalise'"):
        to_recognize_config(_compose(["missing=marginalise", "em.missing=error"]))


def test_simulated_dropouts_train_and_decode_under_marginalise(tmp_path):
    import json

    from hmm2torch.experiments.recognize.pipeline import run

    overrides = [
        "corpus.n_train=3",
        "corpus.n_test=1",
        "em.n_iter=1",
        "em.embedded_iter=1",
        "hmm.n_states=3",
        "recognition.penalty_sweep=[]",
        "logger=none",
        "callbacks=none",
        "missing=marginalise",
        *DROPOUTS,
    ]
    cfg = _compose(overrides)
    with open_dict(cfg):
        cfg.output_dir = str(tmp_path)
    corpus = E.load_corpus(to_recognize_config(cfg))
    expected = {r.run_id: int(np.isnan(r.frames).sum()) for r in corpus.runs if np.isnan(r.frames).any()}
    assert expected  # the dropouts reach the training and the test runs
    res = run(cfg)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["missing"] == {"policy": "marginalise", "readings": sum(expected.values()), "per_run": expected}
    fits = [v for track in summary["fit_log_lik_per_frame"].values() for v in track.values()]
    embedded = [v for track in summary["embedded_log_lik"].values() for v in track]
    assert fits and embedded and all(np.isfinite(fits)) and all(np.isfinite(embedded))
    assert res.table.totals["seen"] > 0 and res.table.totals["recognized"] > 0  # decoded through the NaN


def test_decode_marginalises_missing_readings_as_the_model_does():
    from hmm2torch.recognition.decode import recognize
    from hmm2torch.recognition.grammar import parse_grammar
    from hmm2torch.recognition.network import compile_network
    from hmm2torch.training.build import build_emission, build_model

    models = {
        lab: build_model(build_emission(2, 3, 1, "diag", seed=i), 2, topology="left_right", end="exit")
        for i, lab in enumerate("ab")
    }
    net = compile_network(parse_grammar("(a | b)+", models=["a", "b"]), models)
    x = torch.randn(2, 12, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    x[0, 3, 1] = x[1, 7, 0] = x[1, 7, 2] = float("nan")
    x[1, 10:] = float("nan")  # padding: never read
    lengths = torch.tensor([12, 10])
    got = recognize(net, x, lengths, penalties=False, missing="marginalise")
    want = net.model.viterbi(x, lengths, missing="marginalise")
    torch.testing.assert_close(got.log_prob, want.log_prob)
    assert torch.equal(got.states, want.states) and bool(torch.isfinite(got.log_prob).all())
    with pytest.raises(ValueError, match=r"^x: sequence 0, frame 3, feature 1: NaN \(a missing reading"):
        recognize(net, x, lengths, missing="error")


def _train_cfg(tmp_path, overrides):
    from hmm2torch.experiments.train import register_configs

    register_configs()
    rng = np.random.default_rng(0)
    x = rng.normal(size=(8, 12, 2)) + np.arange(8)[:, None, None] % 2 * 3.0
    x[rng.random(x.shape) < 0.05] = np.nan
    np.savez(tmp_path / "d.npz", x=x, lengths=np.full(8, 12), labels=np.arange(8) % 2)
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        cfg = compose(
            "train",
            overrides=[
                "data=arrays",
                f"data.path={tmp_path / 'd.npz'}",
                "model.n_states=2",
                "trainer.max_epochs=2",
                "trainer.enable_progress_bar=false",
                "logger=none",
                *overrides,
            ],
        )
    with open_dict(cfg):
        cfg.paths.output_dir = str(tmp_path / "out")
        cfg.paths.output_root = str(tmp_path / "out")
    return cfg, int(np.isnan(x).sum())


def test_train_job_marginalises_missing_readings_with_em(tmp_path):
    from hmm2torch.experiments.train import train

    cfg, n_missing = _train_cfg(tmp_path, ["missing=marginalise"])
    assert n_missing > 0 and cfg.training.missing == "marginalise"  # training.missing follows missing
    metrics = train(cfg)
    assert np.isfinite(metrics["final/train/loglik_per_frame"])
    with pytest.raises(ValueError, match=r"d\.npz: sequence \d+, frame \d+, feature \d+: NaN \(a missing reading\)"):
        train(_train_cfg(tmp_path, [])[0])
    with pytest.raises(ValueError, match=r"^training\.missing: 'error' disagrees with the job's missing: 'marg"):
        train(_train_cfg(tmp_path, ["missing=marginalise", "training.missing=error"])[0])
    with pytest.raises(ValueError, match=rf"holds {n_missing} missing readings, but the 'GradientModule' training"):
        train(_train_cfg(tmp_path, ["missing=marginalise", "training=mmi"])[0])


def test_stages_that_cannot_marginalise_are_refused_by_name():
    from hmm2torch.experiments.recognize.train import discriminative_step

    small = ["corpus.n_train=2", "corpus.n_test=1", "missing=marginalise", *DROPOUTS]
    with pytest.raises(ValueError, match=r"^missing: 'marginalise': \d+ readings are missing .*hybrid job"):
        prepare_data(to_recognize_config(_compose(["experiment=indoor_hybrid", *small])), Cache(None))
    cfg = to_recognize_config(_compose([*small, "recognition.discriminative.enabled=true"]))
    data = prepare_data(cfg, Cache(None))
    track = data.tracks[0]
    with pytest.raises(ValueError, match=rf"^missing: 'marginalise': the discriminative step .*track '{track}'"):
        discriminative_step(cfg, data, track, None, None)  # refused before it reads the models
