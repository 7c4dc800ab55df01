"""The recognition job under trainer=ddp (2 CPU processes, gloo; every place-model EM fit on both,
its statistics all-reduced, the one-class batches padded to equal counts; the embedded passes and
the discriminative fine-tuning each process on its share of the runs, 3 training runs split 2 / 1
and 1 validation run 1 / 0) writes the summary.json of one process: the same rates, fits,
embedded log-likelihoods and discriminative histories; the second process writes apart."""

import json
import os
import subprocess
import sys

import pytest
from ddp_launch import ROOT, worker_env

TINY = [
    "experiment=indoor",
    "corpus.n_train=4",
    "corpus.n_test=2",
    "validation.n_runs=1",
    "em.n_iter=2",
    "em.embedded_iter=2",
    "recognition.discriminative.enabled=true",
    "recognition.discriminative.objective=bmmi",
    "recognition.discriminative.boost=0.5",
    "recognition.discriminative.epochs=2",
    "recognition.penalty_sweep=[]",
    "recognition.operating_point.entry_penalty=[0.0,-20.0]",
    "recognition.operating_point.grammar_scale=[1.0]",
    "logger=none",
    "callbacks=none",
]


def _run(tmp_path, name, extra=()):
    run_dir = tmp_path / name
    env = worker_env(master=False, HMM2_OUTPUT_ROOT=str(tmp_path / "outputs"))
    r = subprocess.run(
        [sys.executable, os.path.join(ROOT, "scripts", "recognize.py"), *TINY, *extra, f"hydra.run.dir={run_dir}"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert r.returncode == 0, r.stderr[-4000:]
    return run_dir


@pytest.mark.slow
def test_recognize_job_under_ddp_gives_the_rates_of_one_process(tmp_path):
    one = json.loads((_run(tmp_path, "one") / "summary.json").read_text())
    ddp_dir = _run(tmp_path, "ddp", ["trainer=ddp"])
    ddp = json.loads((ddp_dir / "summary.json").read_text())
    assert (ddp_dir / ".rank1" / "summary.json").exists()
    for key in ("rates_percent", "totals", "recognition_percent", "confusion", "frame_accuracy"):
        assert ddp[key] == one[key], key
    assert ddp["fit_log_lik_per_frame"].keys() == one["fit_log_lik_per_frame"].keys()
    for track, fits in one["fit_log_lik_per_frame"].items():
        assert ddp["fit_log_lik_per_frame"][track].keys() == fits.keys()
        for label, v in fits.items():
            assert abs(ddp["fit_log_lik_per_frame"][track][label] - v) <= 1e-10 * abs(v), (track, label)
        for a, b in zip(one["embedded_log_lik"][track], ddp["embedded_log_lik"][track], strict=True):
            assert abs(a - b) <= 1e-10 * abs(a), track
        h1 = json.loads((tmp_path / "one" / f"discriminative_{track}.json").read_text())
        h2 = json.loads((ddp_dir / f"discriminative_{track}.json").read_text())
        assert h2["best_epoch"] == h1["best_epoch"] and len(h2["val_objective"]) == 3, track
        assert (h1["processes"], h2["processes"]) == (1, 2), track
        for key in ("val_objective", "train_mmi", "train_numerator", "train_denominator"):
            first = 0 if key == "val_objective" else 1  # no training terms at epoch 0 (NaN)
            assert len(h2[key]) == len(h1[key]), (track, key)
            for a, b in zip(h1[key][first:], h2[key][first:]):
                assert abs(a - b) <= 1e-6 * abs(a), (track, key, a, b)
