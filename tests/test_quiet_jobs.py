"""A default run prints no third-party noise: the quick jobs run as a user runs them and any
warning line (Lightning's tips, "Skipping val loop", deprecations, accelerator lines) fails.
Simulating a corpus and the demo are checked quiet where the README's first session runs them
(tests/test_readme.py::test_readme_first_session_runs)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NOISE = re.compile(
    r"warn|💡|Tip:|GPU available|TPU available|HPU available|Skipping val loop|_pytree|deprecat|LeafSpec|"
    r"does not have many workers|configure_optimizers",
    re.IGNORECASE,
)


def _run(tmp_path, script, *args):
    r = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / script), *args],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=900,
        env=dict(os.environ, PYTHONPATH=str(ROOT), HMM2_OUTPUT_ROOT=str(tmp_path / "out")),
    )
    assert r.returncode == 0, r.stderr[-3000:]
    return [line for line in (r.stdout + r.stderr).splitlines() if NOISE.search(line)]


def test_the_quick_training_run_is_quiet(tmp_path):
    assert _run(tmp_path, "train.py", "train_experiment=quick", "trainer.max_epochs=2") == []


@pytest.mark.slow
def test_a_tiny_recognition_run_is_quiet(tmp_path):
    args = ["experiment=indoor", "corpus.n_train=5", "corpus.n_test=2", "validation.n_runs=1", "em.n_iter=2"]
    assert _run(tmp_path, "recognize.py", *args) == []
