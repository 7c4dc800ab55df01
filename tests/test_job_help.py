"""Each command's ``--help`` lists that command's config groups (not the other commands') and its
main keys, and points to files an install has (the config root it reads), none of the docs/."""

from __future__ import annotations

import os
import sys

import pytest

from hmm2torch.experiments import CONFIG_DIR, cli
from hmm2torch.experiments.train import TRAIN_GROUPS

WANT = {"train": TRAIN_GROUPS, **cli.JOB_GROUPS}
KEYS = {
    "train": ["model.n_states", "training.algorithm", "ckpt_path"],
    "recognize": ["hmm.n_states: 5", "em.n_iter: 8", "decode.device: auto", "recognition.grammar"],
    "simulate": ["out_dir:", "overwrite: False", "format: csv"],
    "export": ["checkpoint: ???", "onnx: {'window': 10}"],
    "detect": ["artefact: ???", "runtime: torchscript"],
}


@pytest.mark.parametrize("job", sorted(WANT))
def test_help_lists_the_commands_own_groups_and_keys(job, monkeypatch, capsys, tmp_path):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "argv", [f"hmm2-{job}", "--help"])
    try:
        getattr(cli, job)()
    except SystemExit as exc:
        assert exc.code in (None, 0)
    out = capsys.readouterr().out
    groups = out.split("== Configuration groups ==")[1].split("== Main keys ==")[0]
    listed = [line.split(":")[0] for line in groups.splitlines() if ": " in line and not line.startswith("(")]
    assert listed == [g for g in WANT[job]], listed
    keys = out.split("== Main keys ==")[1].split("== Config ==")[0]
    for k in KEYS[job]:
        assert k in keys, (k, keys)
    assert f"Config files: {CONFIG_DIR}" in out and os.path.isdir(CONFIG_DIR)
    assert "docs/" not in out.split("== Config ==")[0] + out.split("== Config ==")[1].split("Use --cfg job")[1]
    assert os.listdir(tmp_path) == []
