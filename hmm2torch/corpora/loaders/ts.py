"""aeon / sktime ``.ts`` multivariate classification files."""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from hmm2torch.corpora.core import Corpus, Run, Segment, SensorSpec
from hmm2torch.corpora.io import CorpusFormatError, check_missing_policy, not_utf8, regular
from hmm2torch.io_utils import finite_real, short_repr


def read_ts(path: str | os.PathLike, missing: str = "error") -> tuple[dict[str, Any], list[np.ndarray], list[str]]:
    """Parse an aeon/sktime ``.ts`` multivariate classification file.

    Returns (header dict, cases as (T_i, D) arrays, class labels). Variable lengths are allowed
    between cases; all dimensions of one case must have the same length. A missing value ('?',
    NaN) is refused with file, line, dimension and position under ``missing="error"`` and kept
    as NaN under ``"marginalise"``; inf is refused under both.
    """
    check_missing_policy(missing)
    p = Path(path)
    header: dict[str, Any] = {}
    cases: list[np.ndarray] = []
    labels: list[str] = []
    in_data = False
    try:
        if p.exists():
            regular(p)  # a FIFO or device would block the read
        lines = p.read_text(encoding="utf-8").splitlines()
    except OSError as exc:
        raise CorpusFormatError(f"{p}: cannot open ({exc.strerror})") from exc
    except UnicodeDecodeError as exc:
        raise not_utf8(p, exc) from None
    for line_no, raw in enumerate(lines, start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if not in_data:
            if not line.startswith("@"):
                raise CorpusFormatError(f"{p}:{line_no}: expected a '@' header line before @data, got {line[:40]!r}")
            key, _, rest = line[1:].partition(" ")
            key = key.lower()
            if key == "data":
                in_data = True
                if "classlabel" not in header or header["classlabel"] is False:
                    raise CorpusFormatError(
                        f"{p}:{line_no}: @classLabel true ... is required for a classification file"
                    )
                continue
            if key == "classlabel":
                parts = rest.split()
                header[key] = parts[1:] if parts and parts[0].lower() == "true" else False
            else:
                header[key] = rest.strip()
            continue
        dims = line.split(":")
        label = dims.pop().strip()
        if not dims:
            raise CorpusFormatError(f"{p}:{line_no}: no series before the class label")
        if label not in header["classlabel"]:
            raise CorpusFormatError(
                f"{p}:{line_no}: class {label!r} not declared in @classLabel {header['classlabel']}"
            )
        series = []
        for k, dim in enumerate(dims):
            try:
                series.append([float(v) if v.strip() != "?" else np.nan for v in dim.split(",")])
            except ValueError:
                raise CorpusFormatError(f"{p}:{line_no}: dimension {k}: non-numeric value in {dim[:40]!r}") from None
        if len({len(s) for s in series}) != 1:
            raise CorpusFormatError(f"{p}:{line_no}: dimensions have different lengths {[len(s) for s in series]}")
        if "dimensions" in header and header["dimensions"].isdigit() and int(header["dimensions"]) != len(series):
            raise CorpusFormatError(f"{p}:{line_no}: {len(series)} dimensions, header says {header['dimensions']}")
        if cases and cases[0].shape[1] != len(series):
            raise CorpusFormatError(f"{p}:{line_no}: {len(series)} dimensions, earlier cases have {cases[0].shape[1]}")
        case = np.asarray(series, dtype=np.float64).T
        bad = ~np.isfinite(case) if missing == "error" else np.isinf(case)
        if bad.any():
            k, t = (int(v[0]) for v in np.nonzero(bad.T))
            v = float(case[t, k])
            what = "a missing value ('?' or NaN)" if np.isnan(v) else f"{v!r} is not a finite number"
            raise CorpusFormatError(f"{p}:{line_no}: dimension {k}, value {t}: {what}")
        cases.append(case)
        labels.append(label)
    if not in_data:
        raise CorpusFormatError(f"{p}: no @data section")
    return header, cases, labels


def load_ts(
    paths: Mapping[str, str | os.PathLike] | str | os.PathLike,
    name: str | None = None,
    frame_period: float = 1.0,
    missing: str = "error",
) -> Corpus:
    """A per-class segment corpus from ``.ts`` files: one run per case, covered by one segment of its
    class in track ``class``. paths: a file, or split name -> file (e.g. train/test); missing: the
    policy of :func:`read_ts`."""
    if not (finite_real(frame_period) and frame_period > 0 and math.isfinite(frame_period * 1e12)):
        raise ValueError(f"frame_period: expected a finite number of seconds > 0, got {short_repr(frame_period)}")
    frame_period = float(frame_period)
    files = {"all": paths} if isinstance(paths, (str, os.PathLike)) else dict(paths)
    runs, splits, classes, dim = [], {}, [], None
    for split, f in files.items():
        header, cases, labels = read_ts(f, missing)
        for c in header["classlabel"]:
            if c not in classes:
                classes.append(c)
        splits[split] = []
        for i, (x, lab) in enumerate(zip(cases, labels)):
            if dim is None:
                dim = x.shape[1]
            elif x.shape[1] != dim:
                raise CorpusFormatError(f"{f}: case {i} has {x.shape[1]} dimensions, other files {dim}")
            rid = f"{split}_{i:05d}"
            sensors = [SensorSpec(f"dim_{k}", "") for k in range(dim)]
            runs.append(
                Run(rid, x, np.arange(len(x)) * frame_period, sensors, tracks={"class": [Segment(0, len(x), lab)]})
            )
            splits[split].append(rid)
    sensors = [SensorSpec(f"dim_{k}", "") for k in range(dim or 0)]
    return Corpus(
        name=name or Path(next(iter(files.values()))).stem,
        sensors=sensors,
        label_sets={"class": classes},
        runs=runs,
        splits=splits,
        generator={"loader": "load_ts", "sources": {k: str(v) for k, v in files.items()}},
        frame_period=frame_period,
    )
