"""``hmm2-tb-tags LOGDIR``: list what a TensorBoard log folder holds, read back with
tensorboard's EventAccumulator (``python scripts/tb_tags.py`` is the same):

    hmm2-tb-tags outputs/recognize/indoor/<run>/tensorboard

one line per scalar tag (its steps), image (figure) and text tag of every run in the folder (the
folder itself and each sub-folder with event files), and the HParams sessions (their hparams and
metrics, every hparam shown, names with ``/`` included). Tags that differ in their last part only and share their steps are listed on one line
(``train/loglik/left/{corridor,door_door}``) unless ``--full``."""

from __future__ import annotations

import argparse
import os
import sys


def _steps(steps: list[int]) -> str:
    if len(steps) > 6 and steps == list(range(steps[0], steps[0] + len(steps))):
        return f"{steps[0]}..{steps[-1]}"
    return ",".join(map(str, steps))


def runs(log_dir: str) -> list[str]:
    """The folder and its sub-folders holding event files (TensorBoard's runs), sorted."""
    out = []
    for d, _, files in os.walk(log_dir):
        if any(f.startswith("events.out.tfevents") for f in files):
            out.append(d)
    return sorted(out)


def _grouped(steps_by_tag: dict[str, list[int]], full: bool) -> list[tuple[str, list[int]]]:
    if full:
        return sorted(steps_by_tag.items())
    groups: dict[tuple[str, tuple], list[str]] = {}
    for tag, steps in steps_by_tag.items():
        head, _, last = tag.rpartition("/")
        groups.setdefault((head, tuple(steps)), []).append(last)
    out = []
    for (head, steps), lasts in groups.items():
        if len(lasts) >= 3 and head:
            out.append((f"{head}/{{{','.join(sorted(lasts))}}}", list(steps)))
        else:
            out.extend(((f"{head}/{last}" if head else last), list(steps)) for last in lasts)
    return sorted(out)


def hparams_experiment(log_dir: str):
    """The HParams column summary TensorBoard's hparams plugin builds for ``log_dir`` (its
    ``api_pb2.Experiment``: ``hparam_infos`` with ``differs``, varying first, then
    ``metric_infos``), through TensorBoard's own loaders and backend, as its HParams tab shows
    it; and the session runs (the runs holding a session start)."""
    from tensorboard import context
    from tensorboard.backend.event_processing import data_provider, plugin_event_multiplexer
    from tensorboard.plugins import base_plugin
    from tensorboard.plugins.hparams import backend_context, metadata

    multiplexer = plugin_event_multiplexer.EventMultiplexer()
    multiplexer.AddRunsFromDirectory(log_dir)
    multiplexer.Reload()
    provider = data_provider.MultiplexerDataProvider(multiplexer, log_dir)
    backend = backend_context.Context(base_plugin.TBContext(data_provider=provider, multiplexer=multiplexer))
    ctx = context.RequestContext()
    content = backend.hparams_metadata(ctx, "")
    experiment = backend.experiment_from_metadata(
        ctx, "", True, content, backend.hparams_from_data_provider(ctx, "", limit=None)
    )
    sessions = sorted(run for run, tags in content.items() if metadata.SESSION_START_INFO_TAG in tags)
    return experiment, sessions


def _value(v) -> str:
    return f"{v:g}" if isinstance(v, float) else repr(v)


def describe(log_dir: str, full: bool = False) -> list[str]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from tensorboard.plugins.hparams import plugin_data_pb2

    lines, sessions = [], []
    for d in runs(log_dir):
        acc = EventAccumulator(d, size_guidance={"scalars": 0, "images": 0, "tensors": 0})
        acc.Reload()
        rel = os.path.relpath(d, log_dir)
        tags = acc.Tags()
        try:
            content = acc.PluginTagToContent("hparams")
        except KeyError:  # no hparams in this run
            content = {}
        if "_hparams_/session_start_info" in content:
            start = plugin_data_pb2.HParamsPluginData.FromString(content["_hparams_/session_start_info"])
            hp = {
                k: (
                    v.number_value
                    if v.HasField("number_value")
                    else v.string_value
                    if v.HasField("string_value")
                    else v.bool_value
                )
                for k, v in start.session_start_info.hparams.items()
            }
            mets = {t: acc.Scalars(t)[-1].value for t in tags["scalars"]}
            sessions.append((rel, hp, mets))
            if rel != ".":  # a session run of its own: listed with the sessions
                continue
        lines.append(f"run {rel}:")
        scalars = {t: [e.step for e in acc.Scalars(t)] for t in tags["scalars"]}
        for t, steps in _grouped(scalars, full):
            lines.append(f"  scalar {t}  steps {_steps(steps)}")
        for t in sorted(tags["images"]):
            lines.append(f"  image  {t}  steps {_steps([e.step for e in acc.Images(t)])}")
        for t in sorted(tags.get("tensors", [])):
            if not t.startswith("_hparams_"):
                lines.append(f"  tensor {t}")
        if "_hparams_/experiment" in content:
            exp = plugin_data_pb2.HParamsPluginData.FromString(content["_hparams_/experiment"]).experiment
            lines.append(
                f"  hparams experiment: hparams {[h.name for h in exp.hparam_infos]}; "
                f"metrics {[m.name.tag for m in exp.metric_infos]}"
            )
    if sessions:
        exp, _ = hparams_experiment(log_dir)
        varying = [h.name for h in exp.hparam_infos if h.differs]
        lines.append(
            f"HParams columns (as TensorBoard builds them): varying {varying}; "
            f"{len(exp.hparam_infos)} hparams; metrics {[m.name.tag for m in exp.metric_infos][:5]}..."
        )
        lines.append(f"HParams sessions ({len(sessions)}):")
        for rel, hp, mets in sessions:
            shown = ", ".join(f"{k}={_value(v)}" for k, v in sorted(hp.items()))
            lines.append(f"  {rel}: {{{shown}}} -> " + ", ".join(f"{k}={v:g}" for k, v in sorted(mets.items())))
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log_dir", help="a TensorBoard log folder (e.g. <run>/tensorboard)")
    ap.add_argument("--full", action="store_true", help="one line per tag")
    args = ap.parse_args(argv)
    if not os.path.isdir(args.log_dir):
        print(f"log_dir: {args.log_dir} is not a folder", file=sys.stderr)
        return 2
    print("\n".join(describe(args.log_dir, args.full)))
    return 0


def console() -> None:
    """The ``hmm2-tb-tags`` command."""
    sys.exit(main())
