"""What a seed study adds to the per-seed runs: confusion counts between label groups with their
t-intervals (``study.groups``) and the models' duration pmfs against the training segments'
lengths (``study.duration_labels``), as text and as a figure in the run folder."""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from ...corpora import Corpus
from ...model import HMM2
from ...recognition.protocol import confusion_counts, model_duration_pmf, segment_lengths, t_interval
from ..config import StudyConfig

__all__ = ["study_text", "duration_curves", "plot_durations"]


def study_text(study: StudyConfig, summaries: Sequence[Mapping], variants: Sequence[str]) -> str:
    """Confusion counts between label groups per variant (``study.groups``: name -> [true
    labels, recognised labels]), with the 95 % t-interval of the per-seed counts."""
    groups = study.groups
    if not groups:
        return ""
    lines = ["confusion counts per seed (true -> recognised), mean [95 % t-interval] over seeds:"]
    lines.append(f"  {'variant':34s}" + "".join(f" {g:>30s}" for g in groups))
    for variant in variants:
        per_seed = [s for s in summaries if s["variant"] == variant]
        cells = []
        for true_labels, hyp_labels in groups.values():
            counts = [confusion_counts(s["summary"]["confusion"], true_labels, hyp_labels) for s in per_seed]
            m, lo, hi = t_interval(counts)
            cells.append(f"{m:.1f} [{lo:.1f}, {hi:.1f}] ({'/'.join(map(str, counts))})")
        lines.append(f"  {variant or 'default':34s}" + "".join(f" {c:>30s}" for c in cells))
    return "\n".join(lines)


def duration_curves(
    study: StudyConfig, corpus: Corpus, models: Mapping[str, Mapping[str, HMM2]], empirical: dict
) -> dict[str, np.ndarray]:
    """Model duration pmfs of ``study.duration_labels`` ({track: [labels]}) of one run (label ->
    pmf), and the lengths of its training segments (filled into ``empirical``: label -> lengths)."""
    out: dict[str, np.ndarray] = {}
    train = corpus.split_runs("train")
    for track, labels in study.duration_labels.items():
        for lab in labels:
            lens = segment_lengths(train, track, [lab])
            empirical.setdefault(lab, lens)
            hi = int(max(lens.max() if lens.size else 10, 10) * 2.5)
            out[lab] = model_duration_pmf(models[track][lab], hi)
    return out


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
