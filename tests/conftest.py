import os
import sys

sys.path.insert(0, os.path.dirname(__file__))

# the callbacks / logger groups of both roots (recognize, train) are typed by schemas in the
# ConfigStore: every test composing a config needs them
from hmm2torch.experiments.train import register_configs  # noqa: E402

register_configs()

import pytest  # noqa: E402


@pytest.fixture(autouse=True)
def _outside_a_hydra_job():
    """An in-process Hydra job of an earlier test (``--help``, a job run through its main) leaves
    its HydraConfig set, which would make the data paths of later tests relative to that job's
    start folder: every test starts outside a job."""
    yield
    from hydra.core.hydra_config import HydraConfig

    HydraConfig.instance().cfg = None
