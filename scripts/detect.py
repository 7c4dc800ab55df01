#!/usr/bin/env python
"""Replay a recorded run (or CSV frames from stdin) through an exported artefact (Hydra; the same
as the ``hmm2-detect`` command; see hmm2torch/experiments/detect.py).

    python scripts/detect.py artefact=outputs/deploy/indoor/detector_left.json runtime=onnx csv=/tmp/run.csv
"""

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from hmm2torch.experiments.cli import detect  # noqa: E402

if __name__ == "__main__":
    detect()
