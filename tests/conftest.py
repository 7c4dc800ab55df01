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


@pytest.fixture(scope="session")
def ddp_worker_run(tmp_path_factory):
    """One launch of the two-process DDP worker (``tests/test_ddp_training.py OUT --devices 2
    --hybrid OUT_HYBRID``): the training modules, then the hybrid job's network trainings
    (``test_ddp_hybrid.run_all``) in the same processes, so the two DDP tests start the
    interpreters once. Returns ``(OUT, OUT_HYBRID, exit status, the end of stderr)``."""
    import subprocess

    from ddp_launch import worker_env

    out_dir = tmp_path_factory.mktemp("ddp_worker")
    out, hybrid = out_dir / "modules.pt", out_dir / "hybrid.pt"
    worker = os.path.join(os.path.dirname(__file__), "test_ddp_training.py")
    r = subprocess.run(
        [sys.executable, worker, str(out), "--devices", "2", "--hybrid", str(hybrid)],
        env=worker_env(),
        capture_output=True,
        text=True,
        timeout=600,
    )
    return out, hybrid, r.returncode, r.stderr[-4000:]
