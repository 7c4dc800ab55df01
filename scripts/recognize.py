#!/usr/bin/env python
"""Connected recognition experiments (Hydra; the same as the ``hmm2-recognize`` command):

python scripts/recognize.py experiment=indoor
python scripts/recognize.py experiment=rover_8        # rover_6, rover_2
python scripts/recognize.py experiment=wall_following   # real sonar log from ../shared/data
python scripts/recognize.py -m experiment=ablation_order   # ablation_order_side, _states, _mixtures
python scripts/recognize.py -m experiment=sweep_entry_penalty   # trains once (cache_dir), decodes 4x
python scripts/recognize.py experiment=wall_following_hybrid    # network emissions (indoor_hybrid, rover_8_hybrid)
"""

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from hmm2torch.experiments.cli import recognize  # noqa: E402

if __name__ == "__main__":
    recognize()
