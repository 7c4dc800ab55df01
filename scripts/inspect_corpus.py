#!/usr/bin/env python
"""Validate a corpus directory, print its summary, optionally plot a run or export HTK labels.

python scripts/inspect_corpus.py /tmp/indoor
python scripts/inspect_corpus.py /tmp/indoor --plot train_000 --out run.png
python scripts/inspect_corpus.py /tmp/indoor --lab global --lab-dir labs/
"""

from __future__ import annotations

import argparse
import sys

from hmm2torch.corpora import corpus_summary, export_htk_labels, format_summary, read_corpus, validate_corpus
from hmm2torch.corpora.core import CorpusError
from hmm2torch.corpora.plots import default_panels, save_run_plot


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


if __name__ == "__main__":
    sys.exit(main())
