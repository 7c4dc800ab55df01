#!/usr/bin/env python
"""Rewrite an old checkpoint that pickles Python objects in the safe format (tensors + plain
data, loads with ``torch.load(weights_only=True)``).

    python scripts/convert_checkpoint.py outputs/recognize/indoor/<run>/checkpoint.pt            # -> checkpoint.safe.pt
    python scripts/convert_checkpoint.py old.pt --out new.pt

Reading the old file UNPICKLES it (``weights_only=False``), which can run code stored in it:
convert only files you trust (your own runs).
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from hmm2torch.checkpoint import load_checkpoint  # noqa: E402
from hmm2torch.recognition.checkpoint import convert_checkpoint  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint", help="the old (trusted) checkpoint file")
    ap.add_argument("--out", default=None, help="where to write the safe file (default: <name>.safe.pt)")
    args = ap.parse_args(argv)
    try:
        out = convert_checkpoint(args.checkpoint, args.out)
        load_checkpoint(out)  # the result reads with weights_only=True
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
