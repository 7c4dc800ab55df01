"""Train HMM2s: ``python scripts/train.py [overrides]`` (``-m`` for sweeps, ``--help`` for the
options). See conf/train.yaml."""
import os
import sys

import hydra
from omegaconf import DictConfig

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)
os.environ.setdefault("PROJECT_ROOT", ROOT)

from hmm2torch.train import foreign_override_message, register_configs  # noqa: E402

register_configs()


@hydra.main(version_base="1.3", config_path="../conf", config_name="train")
def main(cfg: DictConfig) -> float:
    from hmm2torch.train import train

    metrics = train(cfg)
    return metrics.get("final/train/loglik_per_frame", float("nan"))


if __name__ == "__main__":
    refused = foreign_override_message(sys.argv[1:], os.path.join(ROOT, "conf"))
    if refused:
        sys.exit(refused)
    main()
