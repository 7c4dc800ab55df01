#!/usr/bin/env python
"""Compare two runs' summary.json, numbers and labels, timings and paths aside:

python scripts/compare_summaries.py BEFORE/summary.json AFTER/summary.json [--rtol 0]

Prints every differing key path (``rows[3].recognized: 81.2 != 80.9``) and exits 1 when there is
one; keys only in one file are differences too. Ignored: ``timings`` (anywhere), the hybrid's
``checkpoints`` (file paths) and ``cache.dir``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

IGNORED_KEYS = {"timings", "checkpoints"}
IGNORED_PATHS = {"cache.dir"}


def differences(a: Any, b: Any, rtol: float = 0.0, path: str = "") -> list[str]:
    """Key paths where ``a`` and ``b`` differ (floats equal within ``rtol``; NaN equals NaN)."""
    if path in IGNORED_PATHS:
        return []
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b), key=str):
            if k in IGNORED_KEYS:
                continue
            sub = f"{path}.{k}" if path else str(k)
            if k not in a or k not in b:
                out.append(f"{sub}: only in {'after' if k not in a else 'before'}")
            else:
                out += differences(a[k], b[k], rtol, sub)
        return out
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [f"{path}: {len(a)} items != {len(b)}"]
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in differences(x, y, rtol, f"{path}[{i}]")]
    if isinstance(a, bool) or isinstance(b, bool) or not isinstance(a, (int, float)) or not isinstance(b, (int, float)):
        return [] if a == b else [f"{path}: {a!r} != {b!r}"]
    if math.isnan(a) and math.isnan(b):
        return []
    same = a == b if rtol == 0 else math.isclose(a, b, rel_tol=rtol, abs_tol=0.0)
    return [] if same else [f"{path}: {a!r} != {b!r}"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("before")
    ap.add_argument("after")
    ap.add_argument("--rtol", type=float, default=0.0, help="relative tolerance of numbers (default: exact)")
    a = ap.parse_args(argv)
    with open(a.before) as f:
        before = json.load(f)
    with open(a.after) as f:
        after = json.load(f)
    diff = differences(before, after, a.rtol)
    for d in diff:
        print(d)
    print(
        f"{a.before} vs {a.after}: " + (f"{len(diff)} difference(s)" if diff else "identical (timings and paths aside)")
    )
    return 1 if diff else 0


if __name__ == "__main__":
    sys.exit(main())
