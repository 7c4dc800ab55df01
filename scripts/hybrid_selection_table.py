#!/usr/bin/env python
"""One table of a model-selection multirun of a hybrid experiment (each job's summary.json),
ranked by the selection rule: hybrid frame accuracy, then recognised - inserted %.

    python scripts/recognize.py -m experiment=wall_following_hybrid_select \\
        hybrid.train.lr=0.003,0.001 hydra.sweep.dir=outputs/select
    python scripts/hybrid_selection_table.py outputs/select

The jobs of experiment=wall_following_hybrid_select are scored on a validation part carved from
the training part (its test part is never read), so the ranking can choose the final config.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def job_rows(sweep_dir: Path, system: str = "hybrid") -> list[dict]:
    """One row per job of ``sweep_dir``: its overrides and the ``system`` row of its summary.json."""
    rows = []
    for summ in sorted(sweep_dir.glob("*/summary.json")):
        job = summ.parent
        over_file = job / ".hydra" / "overrides.yaml"
        over = []
        if over_file.exists():
            over = [ln.strip()[2:] for ln in over_file.read_text().splitlines() if ln.strip().startswith("- ")]
        s = json.loads(summ.read_text())
        found = [r for r in s["rows"] if r["system"] == system]
        if not found:
            raise ValueError(f"sweep_dir: {summ} has no {system!r} row")
        rows.append(
            {
                "job": job.name,
                "overrides": " ".join(o for o in over if not o.startswith("experiment=")),
                **{k: found[0][k] for k in ("frame_accuracy", "recognized", "substituted", "deleted", "inserted")},
                "references": {r["system"]: r["frame_accuracy"] for r in s["rows"] if r["system"] != system},
            }
        )
    return rows


def ranked(rows: list[dict]) -> list[dict]:
    """The selection rule: highest frame accuracy, then highest recognised - inserted %."""
    return sorted(rows, key=lambda r: (-round(r["frame_accuracy"], 6), -(r["recognized"] - r["inserted"])))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("sweep_dir", type=Path)
    ap.add_argument("--system", default="hybrid")
    a = ap.parse_args()
    if not a.sweep_dir.is_dir():
        raise SystemExit(f"sweep_dir: {a.sweep_dir} is not a folder")
    rows = ranked(job_rows(a.sweep_dir, a.system))
    if not rows:
        raise SystemExit(f"sweep_dir: no */summary.json under {a.sweep_dir}")
    print(f"{'rank':<5}{'frame acc %':>12}{'rec %':>8}{'sub %':>8}{'del %':>8}{'ins %':>8}  overrides")
    for i, r in enumerate(rows, 1):
        print(
            f"{i:<5}{r['frame_accuracy']:>12.2f}{r['recognized']:>8.1f}{r['substituted']:>8.1f}{r['deleted']:>8.1f}"
            f"{r['inserted']:>8.1f}  {r['overrides'] or '(defaults)'}"
        )
    ref = rows[0]["references"]
    print("same-run references (frame acc %): " + ", ".join(f"{k} {v:.2f}" for k, v in ref.items()))


if __name__ == "__main__":
    main()
