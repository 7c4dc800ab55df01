#!/usr/bin/env python
"""Train HMM2s: ``python scripts/train.py [overrides]`` (``-m`` for sweeps, ``--help`` for the
options; the same as the ``hmm2-train`` command). See conf/train.yaml."""

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from hmm2torch.experiments.cli import train  # noqa: E402

if __name__ == "__main__":
    train()
