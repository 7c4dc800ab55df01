#!/usr/bin/env python
"""``python scripts/inspect_corpus.py ...``: the same as the ``hmm2-inspect`` command (hmm2torch/experiments/inspect.py)."""

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from hmm2torch.experiments.inspect import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
