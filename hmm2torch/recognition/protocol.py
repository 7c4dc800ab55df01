"""The experimental protocol around one recognition run: the operating point chosen on
validation data, repeated runs over simulator seeds (mean +- std, per-seed rows), confidence
intervals, and the generated sections of ``docs/recognition.md``.

``choose_operating_point(evaluate, grid)`` decodes the validation runs at every grid point
(entry penalty x grammar scale; training does not depend on them) and keeps the best by the
criterion: ``accuracy`` = recognised - inserted (% of seen, HTK's accuracy) or ``recognized``,
among the points inserting at most ``max_inserted`` % when that is set; ties broken by fewer
insertions, then by the smaller penalty magnitude. ``run_seeds(cfg, run)`` runs the experiment
once per seed (``corpus.seed`` = ``seed`` = each value; optionally once per ``compare`` variant,
e.g. both normalisations on the same corpus), prints and saves the tables.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from ..io_utils import atomic_write_text

__all__ = [
    "choose_operating_point",
    "pick_operating_point",
    "pool_fold_rows",
    "format_validation",
    "run_seeds",
    "seed_overrides",
    "mean_std",
    "t_interval",
    "write_docs_section",
    "seed_row",
    "format_seed_table",
    "confusion_counts",
]

REPO_ROOT = Path(__file__).resolve().parents[2]


def _get(cfg, key, default=None):
    """cfg[key] for dicts, OmegaConf nodes and objects; ``default`` when missing or None."""
    try:
        v = cfg.get(key, default) if hasattr(cfg, "get") else getattr(cfg, key, default)
    except Exception:  # noqa: BLE001 - OmegaConf raises its own errors for missing keys in struct mode
        return default
    return default if v is None else v


def _plain(cfg) -> Any:
    """An OmegaConf node as plain Python containers (anything else unchanged)."""
    try:
        from omegaconf import OmegaConf

        if OmegaConf.is_config(cfg):
            return OmegaConf.to_container(cfg, resolve=True)
    except ImportError:
        pass
    return cfg


CRITERIA = ("accuracy", "recognized")


def _criterion(rates: Mapping[str, float], name: str) -> float:
    if name == "accuracy":
        return rates["recognized"] - rates["inserted"]
    if name == "recognized":
        return rates["recognized"]
    raise ValueError(f"operating_point.criterion: unknown {name!r} (known {CRITERIA})")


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
        "score": _criterion(rates, crit),
    }


def pick_operating_point(rows: list[dict], grid: Mapping[str, Any]) -> dict[str, float]:
    """The best of the grid rows (marks it ``chosen``): the highest score among the points
    inserting at most ``grid["max_inserted"]`` % (all of them if none does); ties broken by fewer
    insertions, then the smaller penalty magnitude, then the grammar scale nearer 1."""
    cap = grid.get("max_inserted")
    pool = [r for r in rows if cap is None or r["inserted"] <= float(cap)] or rows
    best = max(
        pool,
        key=lambda r: (round(r["score"], 9), -r["inserted"], -abs(r["entry_penalty"]), -abs(r["grammar_scale"] - 1.0)),
    )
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
    pens, scales, crit = _grid(grid)
    rows = [_grid_row(pen, sc, evaluate(pen, sc).totals, crit) for sc in scales for pen in pens]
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


def _command() -> str:
    try:
        from hydra.core.hydra_config import HydraConfig

        if HydraConfig.initialized():
            hc = HydraConfig.get()
            over = " ".join(hc.overrides.task)
            return f"python scripts/recognize.py {over}".strip()
    except (ImportError, ValueError):  # no Hydra runtime: no command line to report
        return ""
    return ""


def write_docs_section(path: str | os.PathLike, key: str, body: str) -> Path:
    """Replace (or append) the generated section ``key`` of a markdown file: the text between
    ``<!-- generated:key -->`` and ``<!-- end generated:key -->``. Returns the path."""
    if not re.fullmatch(r"[A-Za-z0-9_.\-]+", key):
        raise ValueError(f"docs section key: letters, digits, '_-.' only, got {key!r}")
    p = Path(path)
    text = p.read_text() if p.exists() else ""
    begin, end = f"<!-- generated:{key} -->", f"<!-- end generated:{key} -->"
    block = f"{begin}\n{body.rstrip()}\n{end}"
    if begin in text and end in text:
        a, b = text.index(begin), text.index(end) + len(end)
        text = text[:a] + block + text[b:]
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    atomic_write_text(p, text)
    return p


def docs_section(cfg) -> str | None:
    """The docs section a run writes: ``docs.section``, only when the run is a command (a Hydra
    application: tests composing a config write nothing) or ``docs.force`` is set."""
    d = _get(cfg, "docs", {}) or {}
    section = _get(d, "section")
    if section and (_command() or bool(_get(d, "force", False))):
        return str(section)
    return None


def docs_path(cfg) -> Path:
    d = _get(cfg, "docs", {}) or {}
    path = _get(d, "path", "docs/recognition.md")
    p = Path(str(path))
    return p if p.is_absolute() else (REPO_ROOT / p)


def _override(cfg, **values):
    from omegaconf import OmegaConf, open_dict

    c = (
        OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))
        if OmegaConf.is_config(cfg)
        else OmegaConf.create(cfg)
    )
    with open_dict(c):
        for k, v in values.items():
            OmegaConf.update(c, k, v, merge=False, force_add=True)
    return c


def seed_overrides(cfg, seed: int) -> dict:
    """The overrides that run an experiment on simulator seed ``seed``: ``seed`` and, when the
    config simulates its corpus, ``corpus.seed``."""
    return {"seed": seed, **({"corpus.seed": seed} if _get(cfg, "corpus") is not None else {})}


def run_seeds(cfg, run: Callable) -> dict:
    """Run the experiment once per seed in ``cfg.seeds`` (and per ``cfg.compare`` variant: a
    mapping ``key: [values]`` of config overrides tried on the same corpus), write
    ``seeds.csv`` (one row per seed and variant) and ``seeds_summary.json`` in the output folder,
    print the mean +- std tables beside the paper's, and write the docs section ``docs.section``."""
    from .paper import PAPER

    seeds = [int(s) for s in _plain(cfg.seeds)]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds: repeated values in {seeds}")
    out_dir = _get(cfg, "output_dir") or os.getcwd()
    os.makedirs(out_dir, exist_ok=True)
    name = str(_get(cfg, "name", "recognize"))
    compare = _plain(_get(cfg, "compare")) or {}
    if len(compare) > 1:
        raise ValueError(f"compare: one key at a time, got {sorted(compare)}")
    variants: list[tuple[str, dict]] = [("", {})]
    if compare:
        ((ck, cv),) = compare.items()
        variants = [(f"{ck}={v}", {ck: v}) for v in cv]
    rows, summaries = [], []
    durations: dict = {}
    empirical: dict = {}
    for s in seeds:
        for vname, over in variants:
            sub = os.path.join(out_dir, f"seed_{s}" + (f"_{vname.split('=')[-1]}" if vname else ""))
            c = _override(
                cfg,
                seeds=None,
                compare=None,
                output_dir=sub,
                **{"docs.section": None},
                **seed_overrides(cfg, s),
                **over,
            )
            print(f"\n===== {name}: seed {s}" + (f", {vname}" if vname else "") + " =====")
            res = run(c)
            rows.append(seed_row(res["summary"], s, vname))
            if s == seeds[0]:
                durations.update(_durations(cfg, res, vname, empirical))
            summaries.append({"seed": s, "variant": vname, "summary": res["summary"]})
    rec = cfg.recognition
    labels = list(_plain(rec.scored_labels))
    paper_key = _get(rec, "paper")
    paper = dict(PAPER[paper_key], key=paper_key) if paper_key in PAPER else None
    short = paper["short"] if paper else None
    keys = sorted({k for r in rows for k in r}, key=lambda k: (k not in rows[0], k))
    with open(os.path.join(out_dir, "seeds.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    texts = [format_seed_table(rows, labels, short, paper, v) for v, _ in variants]
    extra = _study_text(cfg, summaries, variants)
    text = "\n\n".join(texts + ([extra] if extra else []))
    print(f"\n===== {name}: {len(seeds)} seeds =====\n" + text)
    with open(os.path.join(out_dir, "seeds_summary.json"), "w") as f:
        json.dump(
            {"name": name, "seeds": seeds, "variants": [v for v, _ in variants], "rows": rows, "runs": summaries},
            f,
            indent=1,
            default=str,
        )
    section = docs_section(cfg)
    figure = None
    if durations:
        figure = plot_durations(
            durations,
            empirical,
            os.path.join(out_dir, "duration_pmf.png"),
            title=f"{name}, seed {seeds[0]}: model duration pmfs vs training segment lengths",
        )
        print(f"duration pmfs plotted: {figure}")
        text += "\n\n" + _duration_text(durations, empirical)
    if section:
        cmd = _command()
        body = (f"`{cmd}`\n\n" if cmd else "") + "```\n" + text + "\n```"
        if figure:
            img = docs_path(cfg).parent / "img" / f"{section}_duration.png"
            img.parent.mkdir(parents=True, exist_ok=True)
            img.write_bytes(Path(figure).read_bytes())
            body += f"\n\n![duration pmfs, {section}](img/{img.name})"
        p = write_docs_section(docs_path(cfg), str(section), body)
        print(f"docs section {section!r} written to {p}")
    return {"rows": rows, "text": text, "summaries": summaries}


def _study_text(cfg, summaries, variants) -> str:
    """Confusion counts between label groups per variant (``study.groups``: name -> [true
    labels, recognised labels]), with the 95 % t-interval of the per-seed counts."""
    study = _plain(_get(cfg, "study")) or {}
    groups = study.get("groups") or {}
    if not groups:
        return ""
    lines = ["confusion counts per seed (true -> recognised), mean [95 % t-interval] over seeds:"]
    head = f"  {'variant':34s}" + "".join(f" {g:>30s}" for g in groups)
    lines.append(head)
    for vname, _ in variants:
        ss = [s for s in summaries if s["variant"] == vname]
        cells = []
        for tl, hl in groups.values():
            counts = [confusion_counts(s["summary"]["confusion"], tl, hl) for s in ss]
            m, lo, hi = t_interval(counts)
            cells.append(f"{m:.1f} [{lo:.1f}, {hi:.1f}] ({'/'.join(map(str, counts))})")
        lines.append(f"  {vname or 'default':34s}" + "".join(f" {c:>30s}" for c in cells))
    return "\n".join(lines)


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


def plot_durations(
    curves: Mapping[str, Mapping[str, np.ndarray]], empirical: Mapping[str, np.ndarray], path, title: str = ""
) -> str:
    """One panel per label: the empirical segment-length histogram (training runs) and each
    variant's model duration pmf. curves: variant -> label -> pmf; empirical: label -> lengths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = list(empirical)
    fig, axes = plt.subplots(1, len(labels), figsize=(4.2 * len(labels), 3.2), squeeze=False)
    for ax, lab in zip(axes[0], labels):
        lens = empirical[lab]
        hi = int(max([lens.max() if lens.size else 1] + [len(c[lab]) - 1 for c in curves.values() if lab in c]))
        if lens.size:
            ax.hist(
                lens,
                bins=np.arange(0.5, hi + 1.5),
                density=True,
                color="0.8",
                label=f"training segments (n={lens.size})",
            )
        for v, c in curves.items():
            if lab in c:
                ax.plot(np.arange(len(c[lab])), c[lab], label=v or "model")
        ax.set_title(lab, fontsize=9)
        ax.set_xlabel("frames")
        ax.set_xlim(0, min(hi, int(np.percentile(lens, 99.5) * 2.2) if lens.size else hi))
        ax.legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def _durations(cfg, res, variant: str, empirical: dict) -> dict:
    """Model duration pmfs of ``study.duration_labels`` ({track: [labels]}) of one run, and the
    empirical lengths of its training segments (filled into ``empirical``)."""
    study = _plain(_get(cfg, "study")) or {}
    want = study.get("duration_labels") or {}
    if not want:
        return {}
    out: dict[str, np.ndarray] = {}
    train = res["corpus"].split_runs("train")
    for track, labels in want.items():
        for lab in labels:
            lens = segment_lengths(train, track, [lab])
            empirical.setdefault(lab, lens)
            hi = int(max(lens.max() if lens.size else 10, 10) * 2.5)
            out[lab] = model_duration_pmf(res["models"][track][lab], hi)
    return {variant: out}


def _duration_text(durations: Mapping, empirical: Mapping) -> str:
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


def upsert_docs_row(
    path, key: str, header: Sequence[str], row_key: str, cells: Sequence[str], preamble: str = ""
) -> Path:
    """Insert or replace the row ``row_key`` of the markdown table in generated section ``key``
    (one job of a multirun adds its own row; rows sorted by key)."""
    p = Path(path)
    text = p.read_text() if p.exists() else ""
    begin, end = f"<!-- generated:{key} -->", f"<!-- end generated:{key} -->"
    rows: dict[str, str] = {}
    if begin in text and end in text:
        block = text[text.index(begin) + len(begin) : text.index(end)]
        for line in block.splitlines():
            if line.startswith("| `"):
                rows[line.split("`")[1]] = line
    rows[row_key] = "| `" + row_key + "` | " + " | ".join(cells) + " |"
    head = "| " + " | ".join(header) + " |\n|" + "---|" * len(header)
    body = (preamble.rstrip() + "\n\n" if preamble else "") + head + "\n" + "\n".join(rows[k] for k in sorted(rows))
    return write_docs_section(p, key, body)


def job_key() -> str:
    """The Hydra job's override string (``a=1,b=2``), or '' outside a Hydra job."""
    try:
        from hydra.core.hydra_config import HydraConfig

        if HydraConfig.initialized():
            return ",".join(HydraConfig.get().overrides.task)
    except (ImportError, ValueError):  # no Hydra runtime
        return ""
    return ""
