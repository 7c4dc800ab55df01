#!/usr/bin/env python
"""Export a recogniser checkpoint to TorchScript + ONNX + metadata (Hydra; the same as the
``hmm2-export`` command; see hmm2torch/experiments/export.py).

    python scripts/export.py checkpoint=outputs/recognize/indoor/<run>/checkpoint.pt out_dir=outputs/deploy/indoor
"""

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from hmm2torch.experiments.cli import export  # noqa: E402

if __name__ == "__main__":
    export()
