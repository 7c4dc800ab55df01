"""Plots of a run: sensor traces with the segments of a label track shaded and labelled, and the
decoded segments beside the true ones (:func:`plot_decoded`)."""

from __future__ import annotations

import logging
import os
from dataclasses import replace
from typing import Mapping, Sequence

import numpy as np

from hmm2torch.corpora.core import CorpusError, Run, Segment


def _pyplot():
    import matplotlib

    if matplotlib.get_backend().lower() not in ("agg", "module://matplotlib_inline.backend_inline"):
        try:
            matplotlib.use("Agg")
        except (ImportError, ValueError) as exc:  # an interactive backend already in use
            logging.getLogger("hmm2torch.corpora").debug("keeping the matplotlib backend: %s", exc)
    import matplotlib.pyplot as plt

    return plt


def plot_run(
    run: Run,
    panels: Sequence[tuple[Sequence[str], str]],
    title: str | None = None,
    x_axis: str = "frame",
    background: Sequence[str] = ("corridor", "level_ground"),
    figsize=None,
):
    """Figure with one panel per (sensor names, track): traces plus shaded labelled segments.

    x_axis: 'frame', 'time' or an aux column (e.g. 'distance'). Background labels are not shaded.
    """
    plt = _pyplot()
    if not panels:
        raise ValueError("panels: need at least one (sensors, track) pair")
    if x_axis == "frame":
        xs = np.arange(run.n_frames, dtype=float)
    elif x_axis == "time":
        xs = run.time
    else:
        xs = run.column(x_axis)
    edges = np.concatenate([xs, [xs[-1] + (xs[-1] - xs[-2] if len(xs) > 1 else 1.0)]]) if len(xs) else xs
    fig, axes = plt.subplots(
        len(panels), 1, sharex=True, squeeze=False, figsize=figsize or (10, 2.4 * len(panels) + 0.4)
    )
    cmap = plt.get_cmap("tab10")
    palette: dict[str, tuple] = {}
    for ax, (names, track) in zip(axes[:, 0], panels):
        if track not in run.tracks:
            raise CorpusError(f"run {run.run_id!r}: no track {track!r}")
        for name in names:
            ax.plot(xs, run.column(name), lw=0.9, label=name)
        top = ax.get_ylim()[1]
        for seg in run.tracks[track]:
            if seg.label in background:
                continue
            color = palette.setdefault(seg.label, cmap(len(palette) % 10))
            ax.axvspan(edges[seg.start], edges[seg.end], color=color, alpha=0.25, lw=0)
            ax.text(
                0.5 * (edges[seg.start] + edges[seg.end]),
                top,
                seg.label,
                ha="center",
                va="bottom",
                fontsize=7,
                rotation=20,
                color="k",
            )
        unit = next((s.unit for s in run.sensors if s.name in names), "")
        ax.set_ylabel(f"{track} [{unit}]" if unit else track)
        ax.legend(loc="upper right", fontsize=6, ncol=min(len(names), 4), framealpha=0.6)
    axes[-1, 0].set_xlabel(x_axis)
    fig.suptitle(title or run.run_id, fontsize=10)
    fig.tight_layout()
    return fig


def plot_decoded(run: Run, decoded: Mapping[str, Sequence], panels=None, title: str | None = None, **kwargs):
    """:func:`plot_run` with a panel of the decoded segments (anything with ``start``, ``end``,
    ``label``, frame indices of ``run``) under each panel of the true ones: ``decoded`` maps a
    track to its decoded segments; a label has one colour in both panels. ``panels``: as in
    :func:`plot_run` (default :func:`default_panels`)."""
    panels = list(panels) if panels is not None else default_panels(run)
    for track in decoded:
        if track not in run.tracks:
            raise CorpusError(
                f"run {run.run_id!r}: decoded track {track!r} is not one of its tracks {sorted(run.tracks)}"
            )
    tracks = dict(run.tracks)
    shown = []
    for names, track in panels:
        shown.append((names, track))
        if track in decoded:
            key = f"{track} decoded"
            tracks[key] = [Segment(int(s.start), int(s.end), str(s.label)) for s in decoded[track]]
            shown.append((names, key))
    return plot_run(replace(run, tracks=tracks), shown, title=title or f"{run.run_id}: true / decoded", **kwargs)


def save_run_plot(run: Run, path: str | os.PathLike, panels, dpi: int = 90, **kwargs) -> str:
    """Render :func:`plot_run` to a PNG file; returns the path."""
    plt = _pyplot()
    fig = plot_run(run, panels, **kwargs)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return str(path)


def log_run_plot(
    writer, tag: str, run: Run, panels, step: int = 0, decoded: Mapping[str, Sequence] | None = None, **kwargs
) -> None:
    """Log :func:`plot_run` (with ``decoded``: :func:`plot_decoded`) to a TensorBoard
    ``SummaryWriter`` (``add_figure``)."""
    fig = plot_decoded(run, decoded, panels, **kwargs) if decoded is not None else plot_run(run, panels, **kwargs)
    writer.add_figure(tag, fig, global_step=step, close=True)


def default_panels(run: Run) -> list[tuple[list[str], str]]:
    """Sensible panels: per-side sonars for indoor runs, attitude and currents for rover runs."""
    from hmm2torch.corpora.core import side_sensor_indices

    if {"left", "right"} <= set(run.tracks) and sum(s.angle_deg is not None for s in run.sensors) >= 3:
        return [
            ([run.sensors[i].name for i in side_sensor_indices(run.sensors, side)], side) for side in ("left", "right")
        ]
    track = next(iter(run.tracks)) if run.tracks else None
    if track is None:
        raise CorpusError(f"run {run.run_id!r}: no label track to plot")
    by_unit: dict[str, list[str]] = {}
    for s in run.sensors:
        by_unit.setdefault(s.unit, []).append(s.name)
    return [(names, track) for names in by_unit.values()]
