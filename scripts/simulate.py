#!/usr/bin/env python
"""Simulate a corpus and write it to disk (Hydra).

    python scripts/simulate.py corpus=indoor out_dir=/tmp/indoor
    python scripts/simulate.py corpus=rover corpus.noise_scale=0 out_dir=/tmp/rover0 format=parquet
"""
from __future__ import annotations

import time

import hydra
from hydra.utils import instantiate, to_absolute_path
from omegaconf import DictConfig

from hmm2torch.corpora import corpus_summary, format_summary, validate_corpus, write_corpus


@hydra.main(version_base="1.3", config_path="../conf", config_name="simulate")
def main(cfg: DictConfig) -> None:
    t0 = time.perf_counter()
    corpus = instantiate(cfg.corpus)
    t_sim = time.perf_counter() - t0
    if cfg.validate:
        issues = validate_corpus(corpus)
        if issues:
            raise SystemExit("simulated corpus has issues:\n" + "\n".join(map(str, issues[:20])))
    out = write_corpus(corpus, to_absolute_path(cfg.out_dir), fmt=cfg.format, overwrite=cfg.overwrite)
    t_all = time.perf_counter() - t0
    print(format_summary(corpus_summary(corpus)))
    print(f"\nwrote {out} (simulated in {t_sim:.1f} s, total {t_all:.1f} s)")


if __name__ == "__main__":
    main()
