#!/usr/bin/env python
"""Export a recogniser checkpoint to TorchScript + ONNX + metadata (Hydra).

    python scripts/export.py checkpoint=outputs/deploy/indoor/recogniser.pt out_dir=outputs/deploy/indoor/export
"""
from __future__ import annotations

import json
import os
import sys

import hydra
import torch
from hydra.utils import to_absolute_path
from omegaconf import DictConfig

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from hmm2torch.deploy import export, load_torchscript  # noqa: E402
from hmm2torch.deploy.bridge import load_any_checkpoint  # noqa: E402


@hydra.main(version_base="1.3", config_path="../conf", config_name="export")
def main(cfg: DictConfig) -> None:
    ckpt = to_absolute_path(cfg.checkpoint)
    rec = load_any_checkpoint(ckpt)
    out_dir = to_absolute_path(cfg.out_dir)
    window = cfg.onnx.window if cfg.onnx and cfg.onnx.window else None
    paths = export(rec, out_dir, cfg.name, max_lag=int(cfg.max_lag), onnx_window=window, source=ckpt)
    for kind, p in paths.items():
        print(f"wrote {kind:12s} {p}")
    if cfg.check.enabled:
        gen = torch.Generator().manual_seed(int(cfg.check.seed))
        x, _ = rec.network.sample(1, int(cfg.check.frames), generator=gen)
        # raw frames: random sensor values with the network's features where the pipeline allows it
        raw = torch.randn(int(cfg.check.frames), rec.n_inputs, generator=gen)
        mod, _ = load_torchscript(paths["torchscript"])
        labels, _, score, _ = mod(raw)
        ref_labels, _, ref_score = rec.decode(raw)
        ok = torch.equal(labels, ref_labels) and abs(float(score) - float(ref_score)) <= 1e-5 * max(1.0, abs(float(ref_score)))
        msg = {"frames": int(raw.shape[0]), "labels_identical": torch.equal(labels, ref_labels),
               "score_torchscript": float(score), "score_eager": float(ref_score)}
        if "onnx" in paths:
            from hmm2torch.deploy import load_detector
            det = load_detector(paths["metadata"], runtime="onnx")
            ev = det.run(raw.numpy())
            same = [(e.label, e.start, e.end) for e in ev] == [tuple(s) for s in rec.segments(raw)]
            msg["onnx_segments_identical"] = same
            ok = ok and same
        print("check:", json.dumps(msg))
        if not ok:
            raise SystemExit("export check failed: the exported artefact differs from the eager model")


if __name__ == "__main__":
    main()
