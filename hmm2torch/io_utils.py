"""Atomic file writes: a temporary file in the destination's directory, then ``os.replace``, so a
crash never leaves a half-written file under the destination name. Files get mode 0644."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Callable

FILE_MODE = 0o644


def atomic_write(path: str | os.PathLike, write: Callable[[str], None], mode: int = FILE_MODE) -> str:
    """Create or replace ``path`` atomically: ``write(tmp)`` fills a temporary file beside it
    (any writer that takes a path: ``torch.save``, ``module.save``, ``onnx`` exporters), which
    gets ``mode`` and is then renamed onto ``path``; the temporary file is removed on failure.
    Parent directories are created. Returns ``path`` as a string."""
    path = os.fspath(path)
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix="-" + os.path.basename(path), dir=d)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return path


def atomic_write_text(path: str | os.PathLike, text: str, mode: int = FILE_MODE) -> str:
    """:func:`atomic_write` of a text file (UTF-8)."""
    return atomic_write(path, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"), mode)
