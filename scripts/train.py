"""Train HMM2s: ``python scripts/train.py [overrides]`` (``-m`` for sweeps). See conf/train.yaml."""
import os
import sys

import hydra
from omegaconf import DictConfig

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
os.environ.setdefault("PROJECT_ROOT", os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


@hydra.main(version_base="1.3", config_path="../conf", config_name="train")
def main(cfg: DictConfig) -> float:
    from hmm2torch.train import train

    metrics = train(cfg)
    return metrics.get("final/loglik_per_frame/total", float("nan"))


if __name__ == "__main__":
    main()
