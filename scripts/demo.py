"""Sample from a left-right HMM2, decode the samples, print the agreement."""

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from hmm2torch.experiments.demo import main  # noqa: E402

if __name__ == "__main__":
    main()
