"""``run(cfg)``: simulate a corpus from the ``corpus`` config group and write it to disk
(config root ``simulate``; the ``hmm2-simulate`` command)."""

from __future__ import annotations

import time
from pathlib import Path

from ..corpora import corpus_summary, format_summary, validate_corpus, write_corpus


def run(cfg) -> Path:
    """Simulate ``cfg.corpus`` (instantiated), validate it (``cfg.validate``) and write it to
    ``cfg.out_dir`` as ``cfg.format``; prints the corpus summary and returns the folder."""
    from hydra.utils import instantiate, to_absolute_path

    t0 = time.perf_counter()
    corpus = instantiate(cfg.corpus)
    t_sim = time.perf_counter() - t0
    if cfg.validate:
        problems = validate_corpus(corpus)
        if problems:
            raise SystemExit("simulated corpus has issues:\n" + "\n".join(map(str, problems[:20])))
    out = write_corpus(corpus, to_absolute_path(cfg.out_dir), fmt=cfg.format, overwrite=cfg.overwrite)
    print(format_summary(corpus_summary(corpus)))
    print(f"\nwrote {out} (simulated in {t_sim:.1f} s, total {time.perf_counter() - t0:.1f} s)")
    return Path(out)
