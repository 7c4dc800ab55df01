import os
import sys

sys.path.insert(0, os.path.dirname(__file__))

# the callbacks / logger groups of both roots (recognize, train) are typed by schemas in the
# ConfigStore: every test composing a config needs them
from hmm2torch.experiments.train import register_configs  # noqa: E402

register_configs()
