"""Low-memory parsing of the numeric body of a CSV table into one preallocated array.

:func:`read_csv_body` counts the rows first (a byte scan), allocates the ``(T, C)`` float64
result once and fills it block by block: through pyarrow's streaming CSV reader when that is
asked for, else (the default) through ``numpy.loadtxt`` on blocks of lines. Its peak memory is
the result plus one block of lines (a few MiB), not Python float lists. It decides nothing
about bad input: any cell it cannot parse as a finite number, a short or long row, a null,
makes it return None, and the caller (:func:`hmm2torch.corpora.io.read_csv_table`) re-reads the file on its checking path,
which names the file, line and column.
"""

from __future__ import annotations

import itertools
import os
from pathlib import Path

import numpy as np

BLOCK_BYTES = 1 << 20  # bytes per block of the row count and of pyarrow's reader
BLOCK_LINES = 16384  # lines per numpy.loadtxt block


def count_lines(path: str | os.PathLike) -> int:
    """Lines of a text file (a last line without a newline counts), read in 1 MiB blocks."""
    n, last = 0, b"\n"
    with open(path, "rb") as fh:
        while block := fh.read(BLOCK_BYTES):
            n += block.count(b"\n")
            last = block[-1:]
    return n + (last != b"\n")


def _pyarrow_csv():
    try:
        import pyarrow as pa
        import pyarrow.csv as pacsv
    except ImportError:  # pragma: no cover - depends on the environment
        return None
    return pa, pacsv


def read_csv_body(path: str | os.PathLike, n_columns: int, use_pyarrow: bool = False) -> np.ndarray | None:
    """The rows after the header line of a comma-separated numeric file as a ``(T, n_columns)``
    float64 array, or None when a row or cell is not a finite number in ``n_columns`` fields
    (blank lines are skipped). ``use_pyarrow``: parse through pyarrow's streaming reader
    (faster; pyarrow is an optional dependency, and its input buffering keeps about the file's
    size resident on top of the result, where the numpy path keeps one block of lines)."""
    path = Path(path)
    if n_columns < 1:
        return None
    capacity = max(count_lines(path) - 1, 0)
    out = np.empty((capacity, n_columns), dtype=np.float64)
    arrow = _pyarrow_csv() if use_pyarrow else None
    if use_pyarrow and arrow is None:
        raise ValueError("use_pyarrow: pyarrow is not installed")
    try:
        n = _fill_pyarrow(path, out, arrow) if arrow is not None else _fill_numpy(path, out)
    except (ValueError, OSError, UnicodeDecodeError):
        return None
    except Exception as exc:  # noqa: BLE001 - pyarrow's ArrowInvalid and kin: the checking path names the cause
        if arrow is not None and isinstance(exc, arrow[0].ArrowException):
            return None
        raise
    if n is None:
        return None
    return out[:n]


def _fill_pyarrow(path: Path, out: np.ndarray, arrow) -> int | None:
    pa, pacsv = arrow
    with open(path, "rb") as fh:  # a Python file: pyarrow's own file readers buffer the whole file
        return _fill_arrow_stream(fh, out, pa, pacsv)


def _fill_arrow_stream(fh, out: np.ndarray, pa, pacsv) -> int | None:
    C = out.shape[1]
    names = [f"c{i}" for i in range(C)]
    reader = pacsv.open_csv(
        fh,
        read_options=pacsv.ReadOptions(skip_rows=1, column_names=names, block_size=BLOCK_BYTES, use_threads=False),
        parse_options=pacsv.ParseOptions(delimiter=",", newlines_in_values=False),
        convert_options=pacsv.ConvertOptions(column_types={n: pa.float64() for n in names}, strings_can_be_null=False),
    )
    n = 0
    try:
        for batch in reader:
            rows = batch.num_rows
            if n + rows > out.shape[0]:
                return None
            for i in range(C):
                col = batch.column(i)
                if col.null_count:
                    return None
                out[n : n + rows, i] = col.to_numpy(zero_copy_only=False)
            n += rows
    finally:
        reader.close()  # before the file it reads closes
    if not np.isfinite(out[:n]).all():
        return None
    return n


def _fill_numpy(path: Path, out: np.ndarray) -> int | None:
    C = out.shape[1]
    n = 0
    with open(path, encoding="utf-8", newline="") as fh:
        fh.readline()
        while True:
            raw = list(itertools.islice(fh, BLOCK_LINES))
            if not raw:
                break
            lines = [ln for ln in raw if ln.strip("\r\n")]  # the csv module skips empty lines only
            if not lines:
                continue
            block = np.loadtxt(lines, delimiter=",", dtype=np.float64, ndmin=2, quotechar='"')
            if block.shape[1] != C or n + block.shape[0] > out.shape[0]:
                return None
            out[n : n + block.shape[0]] = block
            n += block.shape[0]
    if not np.isfinite(out[:n]).all():
        return None
    return n
