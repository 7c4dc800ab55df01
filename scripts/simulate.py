#!/usr/bin/env python
"""Simulate a corpus and write it to disk (Hydra; the same as the ``hmm2-simulate`` command).

python scripts/simulate.py corpus=indoor out_dir=/tmp/indoor
python scripts/simulate.py corpus=rover corpus.noise_scale=0 out_dir=/tmp/rover0 format=parquet
"""

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from hmm2torch.experiments.cli import simulate  # noqa: E402

if __name__ == "__main__":
    simulate()
