"""Atomic writes (hmm2torch.io_utils): mode 0644, replace in one step, nothing left on failure;
the checkpoint writer goes through it."""

import os

import pytest
import torch

from hmm2torch.checkpoint import save_checkpoint
from hmm2torch.io_utils import atomic_write, atomic_write_text


def _mode(path) -> int:
    return os.stat(path).st_mode & 0o777


def test_mode_0644_and_replace(tmp_path):
    p = tmp_path / "sub" / "a.txt"
    atomic_write_text(p, "one")
    assert p.read_text() == "one" and _mode(p) == 0o644
    os.chmod(p, 0o600)
    atomic_write_text(p, "two")
    assert p.read_text() == "two" and _mode(p) == 0o644
    assert os.listdir(p.parent) == ["a.txt"]


def test_failure_leaves_the_old_file_and_no_temporary(tmp_path):
    p = tmp_path / "a.bin"
    atomic_write(p, lambda tmp: open(tmp, "wb").write(b"old"))

    def broken(tmp):
        with open(tmp, "wb") as f:
            f.write(b"half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        atomic_write(p, broken)
    assert p.read_bytes() == b"old"
    assert os.listdir(tmp_path) == ["a.bin"]


def test_checkpoints_are_written_0644(tmp_path):
    p = save_checkpoint({"x": torch.zeros(2)}, tmp_path / "ck.pt")
    assert _mode(p) == 0o644
    assert torch.equal(torch.load(p, weights_only=True)["x"], torch.zeros(2))
