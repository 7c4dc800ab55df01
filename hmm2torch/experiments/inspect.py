"""Validate a corpus directory, print its summary, optionally plot a run or export HTK labels
(the ``hmm2-inspect`` command, ``python scripts/inspect_corpus.py``; ``hmm2-plot DIR RUN_ID`` plots a run).

hmm2-inspect /tmp/indoor
hmm2-inspect /tmp/indoor --plot train_000 --out run.png
hmm2-inspect /tmp/indoor --lab global --lab-dir labs/
hmm2-plot /tmp/indoor train_000 --out run.png
"""

from __future__ import annotations

import argparse
import sys

from ..corpora import corpus_summary, export_htk_labels, format_summary, read_corpus, validate_corpus
from ..corpora.core import CorpusError
from ..corpora.plots import default_panels, save_run_plot


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("path", help="corpus directory")
    ap.add_argument("--plot", metavar="RUN_ID", help="render this run's traces and segments")
    ap.add_argument("--out", default="run.png", help="PNG path for --plot")
    ap.add_argument("--x-axis", default="frame", help="frame, time or an aux column such as distance")
    ap.add_argument("--lab", metavar="TRACK", help="export HTK .lab files of this track")
    ap.add_argument("--lab-dir", default="labs", help="directory for --lab")
    args = ap.parse_args(argv)
    try:
        corpus = read_corpus(args.path)
    except CorpusError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    issues = validate_corpus(corpus)
    print(format_summary(corpus_summary(corpus)))
    print(f"\nvalidation: {len(issues)} issue(s)")
    for issue in issues[:50]:
        print(f"  {issue}")
    if args.plot:
        run = corpus.run(args.plot)
        print("plot:", save_run_plot(run, args.out, default_panels(run), x_axis=args.x_axis))
    if args.lab:
        print(f"wrote {len(export_htk_labels(corpus, args.lab_dir, args.lab))} .lab files to {args.lab_dir}")
    return 1 if issues else 0


def plot_main(argv: list[str] | None = None) -> int:
    """``hmm2-plot DIR RUN_ID [--out run.png] [--x-axis frame]``: one run's traces and segments as a PNG."""
    ap = argparse.ArgumentParser(description=plot_main.__doc__)
    ap.add_argument("path", help="corpus directory")
    ap.add_argument("run_id", help="the run to plot (hmm2-inspect DIR lists them)")
    ap.add_argument("--out", default="run.png", help="PNG path")
    ap.add_argument("--x-axis", default="frame", help="frame, time or an aux column such as distance")
    args = ap.parse_args(argv)
    try:
        run = read_corpus(args.path).run(args.run_id)
    except (CorpusError, KeyError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print("plot:", save_run_plot(run, args.out, default_panels(run), x_axis=args.x_axis))
    return 0


def console() -> None:
    """The ``hmm2-inspect`` command."""
    sys.exit(main())


def plot_console() -> None:
    """The ``hmm2-plot`` command."""
    sys.exit(plot_main())
