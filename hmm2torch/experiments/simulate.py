"""``run(cfg)``: simulate a corpus from the ``corpus`` config group and write it to disk
(config root ``simulate``; the ``hmm2-simulate`` command)."""

from __future__ import annotations

import filecmp
import os
import shutil
import tempfile
import time
from pathlib import Path

from ..corpora import corpus_summary, format_summary, validate_corpus, write_corpus


def run(cfg) -> Path:
    """Simulate ``cfg.corpus`` (instantiated), validate it (``cfg.validate``) and write it to
    ``cfg.out_dir`` as ``cfg.format``; prints the corpus summary and returns the folder. An existing
    ``cfg.out_dir`` holding the same corpus byte for byte is reused (nothing written); one holding
    another corpus is refused (``SystemExit`` naming the files that differ) unless ``cfg.overwrite``."""
    from hydra.utils import instantiate, to_absolute_path

    t0 = time.perf_counter()
    corpus = instantiate(cfg.corpus)
    t_sim = time.perf_counter() - t0
    if cfg.validate:
        problems = validate_corpus(corpus)
        if problems:
            raise SystemExit("simulated corpus has issues:\n" + "\n".join(map(str, problems[:20])))
    dest = Path(to_absolute_path(cfg.out_dir))
    if dest.exists() and not cfg.overwrite:
        differences = _differences_from(dest, corpus, cfg.format)
        if differences:
            raise SystemExit(
                f"out_dir={dest}: holds a different corpus ({'; '.join(differences[:5])}); "
                f"overwrite=true replaces it, or choose another out_dir"
            )
        print(format_summary(corpus_summary(corpus)))
        print(f"\n{dest}: already holds this corpus, byte for byte: reused (simulated in {t_sim:.1f} s)")
        return dest
    out = write_corpus(corpus, dest, fmt=cfg.format, overwrite=cfg.overwrite)
    print(format_summary(corpus_summary(corpus)))
    print(f"\nwrote {out} (simulated in {t_sim:.1f} s, total {time.perf_counter() - t0:.1f} s)")
    return Path(out)


def _files(folder: Path) -> set[str]:
    return {os.path.relpath(os.path.join(d, f), folder) for d, _, files in os.walk(folder) for f in files}


def _differences_from(dest: Path, corpus, fmt: str) -> list[str]:
    """How the corpus folder ``dest`` differs from ``corpus`` written as ``fmt`` (written into a
    temporary folder beside it and compared file by file); empty when identical."""
    stage = Path(tempfile.mkdtemp(prefix=".tmp-compare-", dir=dest.parent))
    try:
        fresh = write_corpus(corpus, stage / "corpus", fmt=fmt)
        old, new = _files(dest), _files(fresh)
        out = [f"{f}: missing there" for f in sorted(new - old)] + [
            f"{f}: not in this corpus" for f in sorted(old - new)
        ]
        out += [f"{f}: differs" for f in sorted(old & new) if not filecmp.cmp(dest / f, fresh / f, shallow=False)]
        return out
    finally:
        shutil.rmtree(stage, ignore_errors=True)
