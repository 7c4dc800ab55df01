"""One tiny-config smoke run of each hybrid experiment (writing into tmp_path)."""
import json
import os

import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from hmm2torch.experiments import CONFIG_DIR

CONF = CONFIG_DIR
TINY = ["hybrid.n_rounds=1", "hybrid.train.max_epochs=2", "hybrid.train.patience=1", "hybrid.forest_trees=5",
        "hybrid.penalty_grid=[0.0]", "hybrid.alpha_grid=[1.0]", "hybrid.transition_iter=1", "hybrid.emission.hidden=8",
        "em.n_iter=1"]


def _write_wall_following(path, T=240, seed=0):
    rng = np.random.default_rng(seed)
    labels = ["Move-Forward", "Sharp-Right-Turn", "Slight-Right-Turn", "Slight-Left-Turn"]
    rows, t, k = [], 0, 0
    while t < T:
        L = int(rng.integers(3, 12))
        for _ in range(min(L, T - t)):
            rows.append([f"{v:.3f}" for v in rng.uniform(0.4, 5.0, 24) + k] + [labels[k % 4]])
        t, k = t + L, k + 1
    with open(path, "w") as f:
        f.write(",".join([f"S{i}" for i in range(1, 25)] + ["OUTPUT"]) + "\n")
        for r in rows:
            f.write(",".join(r) + "\n")


@pytest.mark.parametrize("exp, extra", [
    ("wall_following_hybrid", ["hybrid.emission.n_bins=2",
                               "hybrid.sequence={objective: mmi, n_epochs: 1, lr: 1.0e-4, chunk_frames: 60}"]),
    ("indoor_hybrid", ["corpus.n_train=5", "corpus.n_test=2"]),
    ("rover_8_hybrid", ["corpus.n_train=8", "corpus.n_test=3"])])
def test_hybrid_experiment_smoke(tmp_path, capsys, exp, extra):
    from omegaconf import OmegaConf, open_dict
    from hmm2torch.recognition.hybrid import run_hybrid as run
    over = [f"experiment={exp}"] + TINY + extra
    if exp == "wall_following_hybrid":
        csv = tmp_path / "wf.csv"
        _write_wall_following(csv)
        over.append(f"corpus.path={csv}")
    with initialize_config_dir(config_dir=os.path.abspath(CONF), version_base="1.3"):
        cfg = compose("recognize", overrides=over)
    with open_dict(cfg):
        cfg.output_dir = str(tmp_path)
    OmegaConf.resolve(cfg)
    res = run(cfg)
    out = capsys.readouterr().out
    systems = [r["system"] for r in res["rows"]]
    assert systems == ["gaussian", "random_forest", "forest_hmm2", "hybrid"]
    for s in systems:
        assert s in out
    for r in res["rows"]:
        assert 0.0 <= r["frame_accuracy"] <= 100.0 and r["n_seen"] > 0
    summ = json.loads((tmp_path / "summary.json").read_text())
    assert summ["rows"][3]["system"] == "hybrid" and summ["checkpoints"]
    for p in summ["checkpoints"].values():
        assert os.path.exists(p)
    assert (tmp_path / "tb").exists()
