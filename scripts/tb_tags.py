#!/usr/bin/env python
"""``python scripts/tb_tags.py ...``: the same as the ``hmm2-tb-tags`` command (hmm2torch/experiments/tb_tags.py)."""

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from hmm2torch.experiments.tb_tags import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
