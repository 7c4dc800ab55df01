#!/usr/bin/env python
"""Connected recognition experiments (Hydra):

    python scripts/recognize.py experiment=indoor
    python scripts/recognize.py experiment=rover_8        # rover_6, rover_2
    python scripts/recognize.py experiment=wall_following   # real sonar log from ../shared/data
    python scripts/recognize.py -m experiment=ablation_order   # ablation_order_side, _states, _mixtures
    python scripts/recognize.py -m experiment=sweep_entry_penalty   # trains once (cache_dir), decodes 4x
    python scripts/recognize.py experiment=wall_following_hybrid    # network emissions (indoor_hybrid, rover_8_hybrid)
"""
from __future__ import annotations

import hydra
import numpy as np
from omegaconf import DictConfig

from hmm2torch.recognition.experiment import run
from hmm2torch.train import register_configs

register_configs()      # the schemas of the callbacks and logger groups (shared with scripts/train.py)


@hydra.main(version_base="1.3", config_path="../conf", config_name="recognize")
def main(cfg: DictConfig) -> float:
    if cfg.get("hybrid"):   # network emissions: conf/experiment/*_hybrid.yaml
        from hmm2torch.recognition.hybrid import run_hybrid
        res = run_hybrid(cfg)
        return float(res["table"].rates()["recognized"])
    res = run(cfg)
    if "table" in res:                                   # one run: its test recognition rate
        return float(res["table"].rates()["recognized"])
    if "validation_rows" in res:                         # a validation-only selection job
        return float(res["summary"]["validation_best"]["score"])
    return float(np.mean([r["recognized"] for r in res["rows"]]))   # seeds: the mean over the seeds


if __name__ == "__main__":
    main()
