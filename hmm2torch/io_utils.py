"""File helpers: atomic writes (a temporary file in the destination's directory, then ``os.replace``,
so a crash never leaves a half-written file under the destination name; files get mode 0644)
and safe reading (regular files only, JSON of bounded nesting)."""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterable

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


# ----------------------------------------------------------------------------------------
# reading: regular files only, bounded JSON

MAX_JSON_DEPTH = 64
"""Deepest nesting of objects and lists accepted in a JSON file the project reads (its own
files nest at most 6 deep); deeper documents are refused before parsing, so the parser never
recurses past it."""


def check_regular_file(path: str | os.PathLike, what: str = "file") -> str:
    """``path`` as a string when it names a regular file (following links); a ``ValueError``
    naming it otherwise (missing, a directory, a FIFO / socket / device that would block or
    never end)."""
    import stat

    path = os.fspath(path)
    try:
        st = os.stat(path)
    except OSError as exc:
        raise ValueError(f"{path}: cannot open the {what} ({exc.strerror or type(exc).__name__})") from None
    if stat.S_ISDIR(st.st_mode):
        raise ValueError(f"{path}: is a directory, expected a {what}")
    if not stat.S_ISREG(st.st_mode):
        raise ValueError(f"{path}: not a regular file (a FIFO, socket or device), expected a {what}")
    return path


def json_depth(text: str) -> int:
    """Deepest nesting of ``[`` / ``{`` in a JSON text (brackets inside strings ignored), without
    recursion."""
    depth = deepest = 0
    in_string = escaped = False
    for ch in text:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif ch in "]}":
            depth -= 1
    return deepest


def parse_json(text: str, source: str, max_depth: int = MAX_JSON_DEPTH) -> Any:
    """``json.loads(text)`` with every failure a ``ValueError`` naming ``source``: invalid JSON
    (with the line), nesting deeper than ``max_depth``, integers too long to convert, NaN /
    Infinity literals (not JSON)."""
    import json

    deepest = json_depth(text)
    if deepest > max_depth:
        raise ValueError(f"{source}: JSON nested {deepest} levels deep (at most {max_depth} accepted)")

    def no_constant(name: str) -> Any:
        raise ValueError(f"{name} is not a JSON number")

    try:
        return json.loads(text, parse_constant=no_constant)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{source}:{exc.lineno}: invalid JSON ({exc.msg})") from None
    except (ValueError, RecursionError) as exc:  # int digits limit, NaN literals, pathological input
        raise ValueError(f"{source}: invalid JSON ({type(exc).__name__}: {str(exc).splitlines()[0]})") from None


def read_json(path: str | os.PathLike, what: str = "JSON file", max_depth: int = MAX_JSON_DEPTH) -> Any:
    """A JSON file read with :func:`check_regular_file` and :func:`parse_json` (UTF-8)."""
    path = check_regular_file(path, what)
    try:
        with open(path, encoding="utf-8") as fh:
            text = fh.read()
    except UnicodeDecodeError as exc:
        raise ValueError(
            f"{path}: not a UTF-8 text file (byte {exc.object[exc.start]:#04x} at offset {exc.start})"
        ) from None
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the {what} ({exc.strerror})") from None
    return parse_json(text, path, max_depth)


def finite_real(value: Any) -> bool:
    """Whether ``value`` is a real number (not a bool) that is finite as a float (an integer
    beyond the float range is not)."""
    import numbers

    if isinstance(value, bool) or not isinstance(value, numbers.Real) or type(value).__name__ == "bool_":
        return False
    try:
        return math.isfinite(value)
    except (OverflowError, TypeError, ValueError):
        return False


def short_repr(value: Any, n: int = 60) -> str:
    """``repr(value)`` cut to ``n`` characters, safe for any value (an integer too long for
    ``repr``, an object whose ``repr`` fails), for error messages."""
    try:
        text = repr(value)
    except ValueError:  # int beyond sys.get_int_max_str_digits()
        if isinstance(value, int):
            return f"an integer of {int(value.bit_length() * 0.30103) + 1} digits"
        text = f"<{type(value).__name__}>"
    except Exception:  # noqa: BLE001 - a broken __repr__ must not hide the real error
        text = f"<{type(value).__name__}>"
    return text if len(text) <= n else text[: n - 3] + "..."


def missing_packages(names: Iterable[str]) -> list[str]:
    """The packages of ``names`` that this install cannot import (looked up, not imported)."""
    import importlib.util

    out = []
    for n in names:
        try:
            found = importlib.util.find_spec(n) is not None
        except (ImportError, ValueError):
            found = False
        if not found:
            out.append(n)
    return out
