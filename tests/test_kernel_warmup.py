"""The jobs' kernel warm-up (``experiments.warmup.prepare_kernels``) is a step of its own and is
complete: every numba dispatcher's ``signatures`` (compiled or read from numba's cache) are
recorded when "kernels ready" is logged, and the rest of the job, its first epoch, validation,
embedded passes and decoding included, adds none. Each job runs in a fresh interpreter, so no
earlier test has loaded a variant the warm-up missed."""

from __future__ import annotations

import copy
import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]

# Runs a job's console entry point in this interpreter, records every dispatcher's signatures
# when the warm-up returns (or, with SKIP, instead of it) and prints those the job added after.
PROBE = r"""
import json, os, sys
from hmm2torch import density_kernels, kernels
from hmm2torch.experiments import cli, warmup

def dispatchers():
    out = {}
    for mod in (kernels, density_kernels):
        for obj in vars(mod).values():
            for d in (obj, getattr(obj, "serial", None)):
                if d is not None and hasattr(d, "signatures") and hasattr(d, "py_func"):
                    out.setdefault(d.py_func.__module__ + "." + d.py_func.__qualname__, d)
    return out

def snapshot():
    return {k: sorted(map(str, d.signatures)) for k, d in dispatchers().items()}

after = []
real = warmup.prepare_kernels
def recorded(*args, **kwargs):
    seconds = 0.0 if os.environ.get("SKIP") else real(*args, **kwargs)
    if not after:
        after.append(snapshot())
    return seconds
warmup.prepare_kernels = recorded
job = sys.argv[1]
sys.argv = ["hmm2-" + job] + sys.argv[2:]
try:
    getattr(cli, job)()
except SystemExit as exc:
    if exc.code:
        raise
end = snapshot()
new = {k: sorted(set(v) - set(after[0].get(k, []))) for k, v in end.items()} if after else None
print("PROBE " + json.dumps({
    "new": None if new is None else {k: v for k, v in new.items() if v},
    "ready": sum(map(len, after[0].values())) if after else 0,
}))
"""


def _probe(tmp_path, job, *args, skip=False):
    env = dict(os.environ, PYTHONPATH=str(ROOT), HMM2_OUTPUT_ROOT=str(tmp_path / "out"))
    if skip:
        env["SKIP"] = "1"
    r = subprocess.run(
        [sys.executable, "-c", PROBE, job, *args],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,  # one stream, in the order it was written
        text=True,
        timeout=1200,
        env=env,
    )
    assert r.returncode == 0, r.stdout[-3000:]
    line = next(x for x in r.stdout.splitlines() if x.startswith("PROBE "))
    return json.loads(line[len("PROBE ") :]), r.stdout


QUICK_TRAIN = ("train_experiment=quick", "trainer.max_epochs=1")
TINY_RECOGNIZE = (
    "experiment=indoor",
    "corpus.n_train=5",
    "corpus.n_test=2",
    "validation.n_runs=1",
    "em.n_iter=1",
    "logger=none",
)


def test_the_train_job_compiles_nothing_after_kernels_ready(tmp_path):
    res, out = _probe(tmp_path, "train", *QUICK_TRAIN)
    assert res["new"] == {}, res["new"]  # the first epoch and its validation: every variant ready
    assert res["ready"] > 0
    assert out.count("preparing the numba kernels") == 1 and out.count("kernels ready (") == 1
    assert out.index("kernels ready (") < out.index("EM:")  # its own step, before the progress bar


@pytest.mark.slow
def test_the_recognition_job_compiles_nothing_after_kernels_ready(tmp_path):
    res, out = _probe(tmp_path, "recognize", *TINY_RECOGNIZE)
    # both tracks' EM, validation, embedded passes, the validation grid and the test decode
    assert res["new"] == {}, res["new"]
    assert out.count("kernels ready (") == 1  # the second track is of the same kind
    assert out.index("kernels ready (") < out.index("left EM")  # before the first track's bar


@pytest.mark.slow
def test_the_check_sees_what_a_job_compiles_without_the_warm_up(tmp_path):
    res, _ = _probe(tmp_path, "train", *QUICK_TRAIN, skip=True)
    assert res["new"], "the job compiled nothing after an empty warm-up: the check could not fail"


def test_prepare_kernels_leaves_the_models_alone_and_runs_once_per_kind(caplog):
    from hmm2torch.experiments import warmup
    from hmm2torch.training.build import build_emission, build_model

    torch.manual_seed(0)
    models = [
        build_model(build_emission(3, 2, n_components=1, covariance_type="diag", seed=i), 3, end="exit")
        for i in range(2)
    ]
    before = [copy.deepcopy(m.state_dict()) for m in models]
    kind = warmup.kernel_kind(models[0], "error", False, None)
    warmup._PREPARED.discard(kind)
    with caplog.at_level(logging.INFO, logger="hmm2torch.experiments"):
        seconds = warmup.prepare_kernels(models, names=["a", "b"])
    assert seconds > 0.0 and kind in warmup._PREPARED
    messages = [r.getMessage() for r in caplog.records if r.name == "hmm2torch.experiments"]
    assert messages[0].startswith("preparing the numba kernels") and messages[-1].startswith("kernels ready (")
    for m, sd in zip(models, before):
        assert all(torch.equal(v, m.state_dict()[k]) for k, v in sd.items())
    assert warmup.prepare_kernels(models) == 0.0  # this kind is ready in this process
    with pytest.raises(ValueError, match="names: expected 2 names"):
        warmup._PREPARED.discard(kind)
        warmup.prepare_kernels(models, names=["a"])


def test_the_parallel_variants_are_prepared_only_where_the_jobs_sizes_reach_them(monkeypatch):
    from hmm2torch import numba_jit
    from hmm2torch.experiments import warmup
    from hmm2torch.training.build import build_emission, build_model

    model = build_model(build_emission(3, 4, n_components=1, covariance_type="full", seed=0), 3, end="exit")
    per_frame = 3 * model.structure.n_triples + model.n_states * 4 * 4
    monkeypatch.setattr(numba_jit, "num_threads", lambda: 2)
    frames_at_threshold = -(-numba_jit.SERIAL_WORK // per_frame)  # ceil
    assert warmup._reaches_parallel([model], frames_at_threshold)
    assert not warmup._reaches_parallel([model], frames_at_threshold - 1)
    assert warmup._reaches_parallel([model, model], frames_at_threshold // 2 + 1)  # a network holds both
    assert warmup._reaches_parallel([model], None)  # sizes unknown: prepared
    monkeypatch.setattr(numba_jit, "num_threads", lambda: 1)
    assert not warmup._reaches_parallel([model], None)  # one thread: never parallel
