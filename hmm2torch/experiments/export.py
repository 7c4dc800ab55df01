"""``run(cfg)``: export a recogniser checkpoint to TorchScript + ONNX + metadata (config root
``export``; the ``hmm2-export`` command, ``scripts/export.py``).

    python scripts/export.py checkpoint=outputs/recognize/indoor/<run>/checkpoint.pt out_dir=outputs/deploy/indoor
    python scripts/export.py checkpoint=outputs/deploy/indoor/recogniser.pt out_dir=outputs/deploy/indoor/export

A checkpoint of ``scripts/recognize.py`` holds one network per track (indoor: left, right): every
track is exported as ``<name>_<track>.{pt,onnx,json}`` (``track=left`` exports only that one, as
``<name>.*``); a single-track checkpoint gives ``<name>.*``.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile

import torch
from hydra.utils import to_absolute_path
from omegaconf import DictConfig

from ..checkpoint import load_checkpoint
from ..deploy import export, load_detector, load_torchscript
from ..deploy.bridge import load_any_checkpoint, load_tracks
from ..deploy.export import ONNX_PACKAGES, missing_packages


def check_packages(cfg: DictConfig) -> None:
    """``SystemExit`` naming the optional packages the config needs and this install lacks (the
    ONNX step needs ``onnx``, its check ``onnxruntime``), before any work."""
    window = cfg.onnx.window if cfg.get("onnx") else None
    if not window:
        return
    need = list(ONNX_PACKAGES) + (["onnxruntime"] if cfg.check.enabled else [])
    missing = missing_packages(need)
    if missing:
        raise SystemExit(
            f"onnx.window={window}: the ONNX artefact needs {', '.join(missing)}, not installed here "
            f"(pip install 'hmm2torch[deploy]'); onnx.window=null exports TorchScript only"
        )


def _corpus(cfg: DictConfig, ckpt: str):
    """Sensor units / frame period for the metadata: ``corpus_dir=<dir>``, or ``corpus_dir=config`` to
    rebuild the corpus from the recognition checkpoint's config (simulates it)."""
    c = cfg.get("corpus_dir")
    if not c:
        return None
    if str(c) == "config":
        from omegaconf import OmegaConf
        from .recognition import load_corpus

        st = load_checkpoint(ckpt, "recognition checkpoint")  # weights_only=True
        if not isinstance(st, dict) or not isinstance(st.get("config"), dict):
            raise SystemExit(f"{ckpt}: corpus_dir=config needs a recognition checkpoint with its config")
        return load_corpus(OmegaConf.create(st["config"]))
    return to_absolute_path(str(c))


def run(cfg: DictConfig) -> None:
    """Export every track of ``cfg.checkpoint`` (or ``cfg.track``) into ``cfg.out_dir``, then check it.

    The optional packages are checked first; every track is written and checked in a temporary
    folder beside ``cfg.out_dir`` and moved in only when all passed (a failure leaves the folder as
    it was)."""
    check_packages(cfg)
    ckpt = to_absolute_path(cfg.checkpoint)
    corpus = _corpus(cfg, ckpt)
    if cfg.get("track"):
        recs = {str(cfg.track): load_any_checkpoint(ckpt, track=str(cfg.track), corpus=corpus)}
    else:
        recs = load_tracks(ckpt, corpus=corpus)
    out_dir = os.path.abspath(to_absolute_path(cfg.out_dir))
    window = cfg.onnx.window if cfg.onnx and cfg.onnx.window else None
    os.makedirs(os.path.dirname(out_dir), exist_ok=True)
    stage = tempfile.mkdtemp(prefix=f".tmp-{os.path.basename(out_dir)}-", dir=os.path.dirname(out_dir))
    try:
        written: list[tuple[str, dict]] = []
        for track, rec in recs.items():
            name = cfg.name if len(recs) == 1 else f"{cfg.name}_{track}"
            paths = export(rec, stage, name, max_lag=int(cfg.max_lag), onnx_window=window, source=ckpt)
            print(
                f"track {track}: {rec.network.n_states} states, {rec.network.structure.n_triples} triples, "
                f"labels {rec.label_names}"
            )
            if cfg.check.enabled:
                check(cfg, rec, paths)
            written.append((track, paths))
        if not os.path.exists(out_dir):
            os.chmod(stage, 0o755)
            os.rename(stage, out_dir)
        else:
            for _, paths in written:
                for p in paths.values():
                    os.replace(p, os.path.join(out_dir, os.path.basename(p)))
    finally:
        if os.path.exists(stage):
            shutil.rmtree(stage, ignore_errors=True)
    for track, paths in written:
        for kind, p in paths.items():
            print(f"wrote {kind:12s} {os.path.join(out_dir, os.path.basename(p))}")


def check(cfg: DictConfig, rec, paths: dict) -> None:
    """Decode random raw frames with the exported artefacts and the eager recogniser: labels
    identical, scores within 1e-5, ONNX streaming segments (no forced decision) = offline."""
    gen = torch.Generator().manual_seed(int(cfg.check.seed))
    raw = torch.randn(int(cfg.check.frames), rec.n_inputs, generator=gen)
    mod, _ = load_torchscript(paths["torchscript"])
    labels, _, score, _ = mod(raw)
    ref_labels, _, ref_score = rec.decode(raw)
    ok = torch.equal(labels, ref_labels) and abs(float(score) - float(ref_score)) <= 1e-5 * max(
        1.0, abs(float(ref_score))
    )
    msg = {
        "frames": int(raw.shape[0]),
        "labels_identical": torch.equal(labels, ref_labels),
        "score_torchscript": float(score),
        "score_eager": float(ref_score),
    }
    if "onnx" in paths:
        det = load_detector(paths["metadata"], runtime="onnx", max_lag=int(raw.shape[0]) + 1)
        ev = det.run(raw.numpy())
        same = [(e.label, e.start, e.end) for e in ev] == [tuple(s) for s in rec.segments(raw)]
        msg["onnx_segments_identical"] = same
        ok = ok and same
    print("check:", json.dumps(msg))
    if not ok:
        raise SystemExit("export check failed: the exported artefact differs from the eager model")
