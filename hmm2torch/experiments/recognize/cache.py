"""The trained-model cache (``cache_dir``): the corpus and each track's place models, stored as
safe checkpoints under keys that hash what they depend on (the package's sources included), so
that decode-time settings (entry penalty, grammar scale, decode.*, scoring) reuse them."""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path
from typing import Any, Callable

from ...checkpoint import load_checkpoint, save_checkpoint

__all__ = ["Cache", "code_fingerprint"]

log = logging.getLogger("hmm2torch.recognition")


def code_fingerprint() -> str:
    """Hash of the package's Python sources: any code change invalidates the cache."""
    h = hashlib.sha256()
    pkg = Path(__file__).resolve().parents[2]
    for f in sorted(pkg.rglob("*.py")):
        h.update(str(f.relative_to(pkg)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


class Cache:
    """A cache folder, or none (``folder=None``: every ``load`` misses, ``save`` does nothing)."""

    def __init__(self, folder: Path | None):
        self.folder = folder
        self.code = code_fingerprint() if folder is not None else ""

    @staticmethod
    def key(obj: Any) -> str:
        return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:20]

    def load(self, name: str, rebuild: Callable[[Any], Any]) -> Any:
        """``rebuild`` of the checkpoint ``name``; None when absent, unreadable or without a folder."""
        if self.folder is None:
            return None
        path = self.folder / name
        if path.exists():
            try:
                return rebuild(load_checkpoint(path, "cache file"))
            except (ValueError, KeyError, TypeError) as exc:
                log.warning("cache %s unreadable (%s): recomputing", path, exc)
        return None

    def save(self, name: str, obj: Any) -> None:
        if self.folder is not None:
            save_checkpoint(obj, self.folder / name)  # plain tensors + data, atomic
