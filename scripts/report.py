#!/usr/bin/env python
"""The generated docs sections from run folders (the same as the ``hmm2-report`` command):

python scripts/report.py outputs/recognize/indoor/<run>
python scripts/report.py outputs/recognize/multirun/<run>     # every job of a multirun
python scripts/report.py --latest outputs                     # make docs
"""

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from hmm2torch.experiments.report import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
