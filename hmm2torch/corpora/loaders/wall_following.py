"""The real SCITOS G5 wall-following sonar log as a one-run corpus."""

from __future__ import annotations

import os
from pathlib import Path

from hmm2torch.corpora.core import Corpus
from hmm2torch.corpora.loaders.table import load_table


DEFAULT_WALL_FOLLOWING = (
    Path(__file__).resolve().parents[3].parent / "shared" / "data" / "wall-following" / "sensor_readings_24.csv"
)


def load_wall_following(path: str | os.PathLike | None = None) -> Corpus:
    """The real SCITOS G5 sonar log (24 sonars, metres, ~9 Hz) as a one-run corpus with track
    ``command`` (the controller's navigation command per frame). S1 points forward, then clockwise
    in 15 degree steps, so ``angle_deg`` = -15 * (i - 1). 5.0 m means no echo; a few readings
    reach 5.09 m, so the valid range is [0, 5.1]."""
    p = Path(path) if path is not None else DEFAULT_WALL_FOLLOWING
    names = [f"S{i}" for i in range(1, 25)]
    return load_table(
        p,
        {n: n for n in names},
        units={n: "m" for n in names},
        ranges={n: (0.0, 5.1) for n in names},
        no_echo={n: 5.0 for n in names},
        angles_deg={n: float((-15.0 * i + 180.0) % 360.0 - 180.0) for i, n in enumerate(names)},
        frame_period=1.0 / 9.0,
        label_columns={"command": "OUTPUT"},
        label_set={"command": ["Move-Forward", "Sharp-Right-Turn", "Slight-Right-Turn", "Slight-Left-Turn"]},
        run_id="wall_following",
        name="wall_following",
    )
