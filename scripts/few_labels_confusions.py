#!/usr/bin/env python
"""Where a few-labels recognition job loses: the confusions of its place models on the
validation runs and on the unlabelled training runs (scored against their hidden labels, which
the training never reads), decoded at entry penalty 0 and grammar scale 1.

python scripts/few_labels_confusions.py --seed 0 -- experiment=rover_8_few_labels compare=null seeds=null
python scripts/few_labels_confusions.py --seed 0 -- experiment=rover_8_few_labels compare=null seeds=null \
    recognition.semi_supervised.n_iter=0          # the models of the labelled runs alone

The overrides after ``--`` are the recognition job's (``python scripts/recognize.py``); the
trained models are read from and written to ``--cache-dir`` as the job's ``cache_dir``. A
diagnosis only: choices are made on the validation runs by the job itself.
"""

import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

REPO = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seed", type=int, default=0, help="the job's seed and corpus seed")
    p.add_argument("--cache-dir", default="outputs/cache", help="the job's cache_dir (corpus and models)")
    p.add_argument("overrides", nargs="*", help="the recognition job's overrides")
    args = p.parse_args(argv)

    from hydra import compose, initialize_config_dir

    from hmm2torch.experiments.config import to_recognize_config
    from hmm2torch.experiments.recognize.cache import Cache
    from hmm2torch.experiments.recognize.compile import compile_networks
    from hmm2torch.experiments.recognize.data import prepare_data, with_seed
    from hmm2torch.experiments.recognize.decode import decode_runs
    from hmm2torch.experiments.recognize.evaluate import score_runs
    from hmm2torch.experiments.recognize.semi import labelled_run_ids
    from hmm2torch.experiments.recognize.train import TrainContext, train_place_models
    from hmm2torch.experiments.train import register_configs

    register_configs()
    out_dir = os.path.join(args.cache_dir, "few_labels_confusions")
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        node = compose(
            "recognize", overrides=["logger=none", "callbacks=none", f"output_dir={out_dir}"] + list(args.overrides)
        )
    cfg = with_seed(to_recognize_config(node), args.seed)
    if not cfg.recognition.semi_supervised.active:
        raise ValueError("overrides: recognition.semi_supervised.labelled_fraction must be below 1")
    cache = Cache(Path(args.cache_dir))
    data = prepare_data(cfg, cache)
    keep = set(labelled_run_ids(cfg, data))
    unlabelled = [r for r in data.train_runs if r.run_id not in keep]
    models = train_place_models(cfg, data, cache, TrainContext(out_dir, progress_bar=False))
    nets = compile_networks(models, 0.0, 1.0)
    for name, runs in (("validation runs", data.val_runs), ("unlabelled training runs", unlabelled)):
        table = score_runs(cfg.recognition, data.features, runs, decode_runs(nets, data, runs, cfg.decode, cfg.missing))
        seen = sum(sum(v.values()) for v in table.confusion.values()) + sum(table.deleted.values())
        right = sum(table.confusion[k][k] for k in table.labels)
        print(
            f"seed {args.seed}, {name} ({len(runs)}): {right} / {seen} recognised, "
            f"{sum(table.deleted.values())} deleted, {sum(table.inserted.values())} inserted"
        )
        for k in table.labels:
            row = ", ".join(f"{r} {n}" for r, n in table.confusion[k].items() if n)
            print(f"  {k:18s} -> {row or '-'}; deleted {table.deleted[k]}")


if __name__ == "__main__":
    main()
