"""The experimental protocol around one recognition run, as pure functions: the operating point
chosen on validation rows, cross-validation folds pooled, statistics over seeds (mean +- std,
Student-t intervals), the per-seed rows and tables, confusion counts between label groups and the
models' duration pmfs. The jobs that run them (seeds, folds, docs) are
:mod:`hmm2torch.experiments.recognize`.

``choose_operating_point(evaluate, grid)`` decodes the validation runs at every grid point
(entry penalty x grammar scale; training does not depend on them) and keeps the best by the
criterion: ``accuracy`` = recognised - inserted (% of seen, HTK's accuracy) or ``recognized``,
among the points inserting at most ``max_inserted`` % when that is set; ties broken by fewer
insertions, then by the smaller penalty magnitude (``best_row``: the one rule, its tie-breaks
named).
"""

from __future__ import annotations

import math
from typing import Any, Callable, Mapping, Sequence

import numpy as np

__all__ = [
    "CRITERIA",
    "criterion_value",
    "best_row",
    "grid_rows",
    "choose_operating_point",
    "pick_operating_point",
    "pool_fold_rows",
    "format_validation",
    "mean_std",
    "t_interval",
    "seed_row",
    "format_seed_table",
    "confusion_counts",
    "model_duration_pmf",
    "segment_lengths",
    "duration_text",
]

CRITERIA = ("accuracy", "recognized")

# tie-breaks of best_row, each a larger-is-better key of a grid row
TIE_BREAKS: dict[str, Callable[[Mapping[str, Any]], float]] = {
    "fewer_insertions": lambda r: -r["inserted"],
    "smaller_penalty": lambda r: -abs(r["entry_penalty"]),
    "scale_nearer_1": lambda r: -abs(r["grammar_scale"] - 1.0),
    "frame_accuracy": lambda r: r["frame_accuracy"],
}
GRID_TIES = ("fewer_insertions", "smaller_penalty", "scale_nearer_1")


def criterion_value(rates: Mapping[str, float], name: str) -> float:
    """``accuracy``: recognised - inserted (% of seen); ``recognized``: recognised %."""
    if name == "accuracy":
        return rates["recognized"] - rates["inserted"]
    if name == "recognized":
        return rates["recognized"]
    raise ValueError(f"operating_point.criterion: unknown {name!r} (known {CRITERIA})")


def best_row(
    rows: Sequence[Mapping[str, Any]],
    criterion: str = "accuracy",
    max_inserted: float | None = None,
    ties: Sequence[str] = GRID_TIES,
    digits: int | None = 9,
) -> Mapping[str, Any]:
    """The operating point rule: the row with the highest ``criterion`` among those inserting at
    most ``max_inserted`` % (all of them if none does), the criterion rounded to ``digits``
    (None: exact), ties broken by ``ties`` (names of ``TIE_BREAKS``) in order, then the first row."""
    if not rows:
        raise ValueError("rows: no operating points")
    pool = [r for r in rows if max_inserted is None or r["inserted"] <= float(max_inserted)] or list(rows)

    def key(r):
        v = criterion_value(r, criterion)
        return (v if digits is None else round(v, digits), *(TIE_BREAKS[t](r) for t in ties))

    return max(pool, key=key)


def _grid(grid: Mapping[str, Any]) -> tuple[list[float], list[float], str]:
    pens = [float(p) for p in grid.get("entry_penalty", [0.0])]
    scales = [float(s) for s in grid.get("grammar_scale", [1.0])]
    crit = str(grid.get("criterion", "accuracy"))
    if crit not in CRITERIA:
        raise ValueError(f"operating_point.criterion: unknown {crit!r} (known {CRITERIA})")
    if not pens or not scales:
        raise ValueError("operating_point: entry_penalty and grammar_scale need at least one value each")
    return pens, scales, crit


def _grid_row(pen: float, sc: float, totals: Mapping[str, int], crit: str) -> dict:
    seen = max(int(totals["seen"]), 1)
    rates = {k: 100.0 * v / seen for k, v in totals.items()}
    return {
        "entry_penalty": pen,
        "grammar_scale": sc,
        **rates,
        **{f"n_{k}": int(v) for k, v in totals.items()},
        "score": criterion_value(rates, crit),
    }


def grid_rows(evaluate: Callable[[float, float], Any], grid: Mapping[str, Any]) -> list[dict]:
    """One row per grid point (scale-major): the rates and counts of ``evaluate(entry_penalty,
    grammar_scale)`` (a ScoreTable) and ``score``, the criterion's value."""
    pens, scales, crit = _grid(grid)
    return [_grid_row(pen, sc, evaluate(pen, sc).totals, crit) for sc in scales for pen in pens]


def pick_operating_point(rows: list[dict], grid: Mapping[str, Any]) -> dict[str, float]:
    """The best of the grid rows by :func:`best_row` (criterion, ``max_inserted``, then fewer
    insertions, the smaller penalty magnitude, the grammar scale nearer 1); marks it ``chosen``."""
    _grid(grid)
    best = best_row(rows, str(grid.get("criterion", "accuracy")), grid.get("max_inserted"))
    for r in rows:
        r["chosen"] = r is best
    return {"entry_penalty": best["entry_penalty"], "grammar_scale": best["grammar_scale"]}


def choose_operating_point(
    evaluate: Callable[[float, float], Any], grid: Mapping[str, Any]
) -> tuple[dict[str, float], list[dict]]:
    """evaluate(entry_penalty, grammar_scale) -> ScoreTable on the validation runs; grid:
    ``entry_penalty`` (list), ``grammar_scale`` (list), ``criterion``, optional ``max_inserted``
    (% of seen: only points inserting at most that many compete, all of them if none does).
    Returns (chosen point, one row per grid point with the rates, the counts and ``score``)."""
    rows = grid_rows(evaluate, grid)
    return pick_operating_point(rows, grid), rows


def pool_fold_rows(rows_by_fold: Sequence[Sequence[Mapping]], grid: Mapping[str, Any]) -> tuple[dict, list[dict]]:
    """k-fold cross-validation: the validation grids of the folds (each from
    ``choose_operating_point`` on its held-out runs, the same grid) pooled into one grid whose
    counts are the sums over the folds (so the rates are those of all held-out runs together);
    returns (chosen point, pooled rows)."""
    if not rows_by_fold:
        raise ValueError("rows_by_fold: no folds")
    pens, scales, crit = _grid(grid)
    keys = [(sc, pen) for sc in scales for pen in pens]
    counts = ("seen", "recognized", "substituted", "deleted", "inserted")
    pooled = {k: dict.fromkeys(counts, 0) for k in keys}
    for f, rows in enumerate(rows_by_fold):
        got = {(float(r["grammar_scale"]), float(r["entry_penalty"])): r for r in rows}
        if sorted(got) != sorted(keys):
            raise ValueError(f"rows_by_fold: fold {f} was not decoded on the grid {keys}")
        for k in keys:
            for c in counts:
                pooled[k][c] += int(got[k][f"n_{c}"])
    rows = [_grid_row(pen, sc, pooled[(sc, pen)], crit) for sc, pen in keys]
    return pick_operating_point(rows, grid), rows


def format_validation(rows: Sequence[Mapping], title: str = "") -> str:
    lines = [title] if title else []
    lines.append("  scale  penalty   recognised  substituted  deleted  inserted   score")
    for r in rows:
        lines.append(
            f"  {r['grammar_scale']:5.2f}  {r['entry_penalty']:7.1f}   {r['recognized']:10.1f}  "
            f"{r['substituted']:11.1f}  {r['deleted']:7.1f}  {r['inserted']:8.1f}  {r['score']:6.1f}"
            + ("   <- chosen" if r.get("chosen") else "")
        )
    return "\n".join(lines)


# ----------------------------------------------------------------------------- statistics
def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof 1; 0 for one value); NaNs are skipped."""
    v = np.asarray([x for x in values if x is not None and not (isinstance(x, float) and math.isnan(x))], float)
    if v.size == 0:
        return float("nan"), float("nan")
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0


_T975 = {
    1: 12.706,
    2: 4.303,
    3: 3.182,
    4: 2.776,
    5: 2.571,
    6: 2.447,
    7: 2.365,
    8: 2.306,
    9: 2.262,
    10: 2.228,
    12: 2.179,
    15: 2.131,
    20: 2.086,
    30: 2.042,
}


def t_interval(values: Sequence[float], level: float = 0.95) -> tuple[float, float, float]:
    """(mean, low, high): the two-sided Student-t confidence interval of the mean over the seeds
    (``level`` 0.95 only; scipy's quantile when installed)."""
    m, s = mean_std(values)
    n = len(values)
    if n < 2:
        return m, float("nan"), float("nan")
    try:
        from scipy.stats import t as student_t

        q = float(student_t.ppf(0.5 + level / 2, n - 1))
    except ImportError:  # pragma: no cover - scipy ships with the dev extra
        if level != 0.95:
            raise ValueError(f"level: only 0.95 without scipy, got {level}") from None
        q = _T975[min((k for k in _T975 if k >= n - 1), default=30)]
    h = q * s / math.sqrt(n)
    return m, m - h, m + h


def confusion_counts(table_dict: Mapping, true_labels: Sequence[str], hyp_labels: Sequence[str]) -> int:
    """Sum of ``confusion[true][recognised]`` over the given labels (from ``ScoreTable.to_dict``)."""
    conf = table_dict["confusion"]
    return int(sum(conf.get(t, {}).get(h, 0) for t in true_labels for h in hyp_labels))


# ----------------------------------------------------------------------------- per-seed runs
def seed_row(summary: Mapping, seed: int, variant: str = "") -> dict:
    """One flat row of a run's summary: rates, counts, per-class recognition, operating point."""
    row: dict[str, Any] = {"seed": seed, "variant": variant}
    row.update({k: summary["rates_percent"][k] for k in ("recognized", "substituted", "deleted", "inserted")})
    row.update({f"n_{k}": v for k, v in summary["totals"].items()})
    row.update({f"reco_{k}": v for k, v in summary["recognition_percent"].items()})
    pen = summary["entry_penalty"]
    row["entry_penalty"] = float(pen) if isinstance(pen, (int, float)) else str(pen)
    row["grammar_scale"] = float(summary["grammar_scale"])
    for t, a in summary.get("frame_accuracy", {}).items():
        row[f"frame_acc_{t}"] = 100.0 * float(a)
    row["total_s"] = float(summary["timings"]["total_s"])
    return row


def _pm(values, digits=1) -> str:
    m, s = mean_std(values)
    return "-" if math.isnan(m) else f"{m:.{digits}f} +- {s:.{digits}f}"


def format_seed_table(
    rows: Sequence[Mapping],
    labels: Sequence[str],
    short: Mapping[str, str] | None = None,
    paper: Mapping | None = None,
    variant: str = "",
) -> str:
    """The mean +- std table over seeds: global rates and per-class recognition (%), with the
    paper's numbers beside them when given (``paper``: PAPER entry)."""
    sh = short or {}
    rs = [r for r in rows if r.get("variant", "") == variant]
    out = [
        f"mean +- std over {len(rs)} seeds (seeds {', '.join(str(r['seed']) for r in rs)})"
        + (f", variant {variant}" if variant else "")
    ]
    pg = None
    if paper is not None:
        t = paper["global"]
        pg = {k: 100.0 * t[k] / t["seen"] for k in ("recognized", "substituted", "deleted", "inserted")}
    out.append(f"  {'':22s} {'ours':>16s}" + (f"  {'paper':>6s}" if pg else ""))
    out.append(
        f"  {'seen (per seed)':22s} {_pm([r['n_seen'] for r in rs], 0):>16s}"
        + (f"  {paper['global']['seen']:6d}" if pg else "")
    )
    for k in ("recognized", "substituted", "deleted", "inserted"):
        out.append(f"  {k + ' %':22s} {_pm([r[k] for r in rs]):>16s}" + (f"  {pg[k]:6.1f}" if pg else ""))
    prec = _paper_recognition(paper) if paper is not None else {}
    for lab in labels:
        vals = [r.get(f"reco_{lab}") for r in rs]
        out.append(
            f"  {'reco ' + sh.get(lab, lab):22s} {_pm(vals):>16s}" + (f"  {prec[lab]:6.0f}" if lab in prec else "")
        )
    pens = sorted({str(r["entry_penalty"]) for r in rs})
    scs = sorted({r["grammar_scale"] for r in rs})
    out.append(
        f"  chosen on validation: entry penalty {{{', '.join(pens)}}}, grammar scale "
        f"{{{', '.join(f'{s:g}' for s in scs)}}}"
    )
    return "\n".join(out)


def _paper_recognition(paper: Mapping) -> dict[str, float]:
    from .paper import paper_table

    key = paper.get("key")
    if key is None:
        return {}
    return paper_table(key).per_label_recognition()


# ----------------------------------------------------------------------------- durations
def model_duration_pmf(model, max_len: int) -> np.ndarray:
    """(max_len + 1,) pmf of the number of frames a left-right model without skips spends from
    its entry to its exit: the convolution of its states' ``duration_pmf`` (state j entered from
    j - 1, the first from the start). Mass beyond ``max_len`` is dropped."""
    n = model.n_states
    total = np.zeros(max_len + 1)
    total[0] = 1.0
    for j in range(n):
        d = model.duration_pmf(j, max_len, prev_state="start" if j == 0 else j - 1).double().cpu().numpy()
        total = np.convolve(total, d)[: max_len + 1]
    return total


def segment_lengths(runs, track: str, labels: Sequence[str]) -> np.ndarray:
    """Lengths (frames) of the segments of ``track`` labelled one of ``labels``."""
    return np.asarray([s.end - s.start for r in runs for s in r.tracks[track] if s.label in set(labels)], int)


def duration_text(durations: Mapping, empirical: Mapping) -> str:
    lines = ["duration (frames): training segments vs model pmf, mean / sd / P(length <= 3)"]
    for lab, lens in empirical.items():
        lines.append(f"  {lab:18s} segments: mean {lens.mean():5.1f} sd {lens.std():4.1f} (n={lens.size})")
        for v, c in durations.items():
            p = c[lab]
            n = np.arange(len(p))
            m = float((n * p).sum() / max(p.sum(), 1e-300))
            sd = float(np.sqrt(max((n * n * p).sum() / max(p.sum(), 1e-300) - m * m, 0.0)))
            lines.append(f"  {'':18s} {v or 'model':28s}: mean {m:5.1f} sd {sd:4.1f} P(<=3) {p[:4].sum():.3f}")
    return "\n".join(lines)
