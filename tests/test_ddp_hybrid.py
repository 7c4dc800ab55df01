"""The hybrid job's network trainings under Lightning DDP (2 CPU processes, gloo) equal one
process: frame training (full batch: one global batch of 7 chunks, shares of 4 and 3; and
minibatches of 3 whose last global batch leaves the second process an empty share) with its
validation split (3 chunks: shares of 2 and 1), and sequence training (boosted MMI with the
frame term, full batch and minibatches whose last leaves an empty share). Compared: the network
parameters, the best epoch and validation loss the early-stopping callbacks saw, the sequence
training history (sums over the processes), and what each process computed (its shares only).
The whole hybrid job (``scripts/recognize.py experiment=indoor_hybrid trainer=ddp``, slow)
writes the summary rates of one process.

:func:`run_all` trains every case and saves the results from rank 0, and what each process saw
to ``OUT.rank<k>``; the two-process run is the second part of the DDP worker that
``test_ddp_training.py`` runs (``--hybrid OUT``, the ``ddp_worker_run`` fixture of conftest.py),
one launch for both."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch
from ddp_launch import ROOT, worker_env

if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

CHUNK = 40
RUN_LENGTHS = (100, 100, 30)  # 3 + 3 + 1 = 7 training chunks of CHUNK frames
FRAME_RUNS = {  # name: (global batch size, epochs)
    "frames_full_batch": (16, 3),
    "frames_minibatch": (3, 2),
}
SEQUENCE_RUNS = ("sequence_full_batch", "sequence_minibatch", "sequence_validated")


def _runs(lengths, seed: int, D: int = 2):
    """Runs of alternating labels a / b, segments of 3..11 frames, the labels' means apart."""
    from hmm2torch.training.hybrid import Seg

    g = torch.Generator().manual_seed(seed)
    runs = []
    for T in lengths:
        segs, xs, t, lab = [], [], 0, 0
        while t < T:
            L = min(int(torch.randint(3, 12, (1,), generator=g)), T - t)
            segs.append(Seg(t, t + L, "ab"[lab]))
            xs.append(torch.randn(L, D, generator=g, dtype=torch.float64) * 0.6 + (1.5 if lab else -1.5))
            t, lab = t + L, 1 - lab
        runs.append((torch.cat(xs), segs))
    return runs


def _emission(runs, seed: int):
    from hmm2torch.neural import build_neural_emission

    em = build_neural_emission(4, 2, hidden=8, layers=1, context=(1, 1), dropout=0.0, net_dtype="float64", seed=seed)
    em.fit_normalization(torch.cat([x for x, _ in runs]))
    return em


def _sequence_targets(hm, runs):
    from hmm2torch.recognition.embedded import label_sequence
    from hmm2torch.recognition.grammar import parse_grammar, sequence_grammar
    from hmm2torch.recognition.network import compile_network
    from hmm2torch.training.hybrid import SequenceTarget, chunk_runs

    out = []
    for x, segs in chunk_runs(runs, CHUNK):
        net = compile_network(sequence_grammar(label_sequence(segs)), hm.models)
        lab = torch.full((x.shape[0],), -1, dtype=torch.long)
        for s in segs:
            lab[s.start : s.end] = hm.labels.index(s.label)
        out.append(SequenceTarget(x, net.model.log_params(), hm.composite_index(net), lab))
    den = compile_network(parse_grammar("(a b)+ a?|(b a)+ b?", models=["a", "b"]), hm.models)
    return out, den


def _rank() -> int:
    return int(os.environ.get("LOCAL_RANK", "0"))


def run_all(out: str, devices: int) -> None:
    """Every case of :data:`FRAME_RUNS` and :data:`SEQUENCE_RUNS` on ``devices`` processes;
    rank 0 saves ``{name: {...}}`` to ``out``, every rank the sizes of its batch shares (the
    items each frame batch held, the chunks of each sequence-training step) to ``OUT.rank<k>``."""
    import torch.distributed as dist

    from hmm2torch.training import hybrid

    seen: list[tuple[str, int]] = []
    current = {"name": ""}
    collate, step = hybrid.FrameChunks.collate, hybrid.SequenceModule.training_step

    def counting_collate(self, items):
        seen.append((current["name"], len(items)))
        return collate(self, items)

    def counting_step(self, batch, batch_idx):
        seen.append((current["name"], len(batch)))
        return step(self, batch, batch_idx)

    hybrid.FrameChunks.collate = counting_collate
    hybrid.SequenceModule.training_step = counting_step
    try:
        results = _train_all(devices, current)
    finally:
        hybrid.FrameChunks.collate, hybrid.SequenceModule.training_step = collate, step
    results["world_size"] = dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1
    torch.save(seen, f"{out}.rank{_rank()}")
    if _rank() == 0:
        torch.save(results, out)


def _train_all(devices: int, current: dict) -> dict:
    from hmm2torch.training import hybrid
    from hmm2torch.training.lightning import trainer_defaults

    placement = {"strategy": "ddp", "devices": devices, "accelerator": "cpu"} if devices > 1 else {}
    results: dict = {}
    with trainer_defaults(**placement):
        for name, (batch, epochs) in FRAME_RUNS.items():
            current["name"] = name
            train, val = _runs(RUN_LENGTHS, seed=0), _runs((100,), seed=1)
            em = _emission(train, seed=0)
            hm = hybrid.build_hybrid_models(em, ["a", "b"], 2)
            report = hybrid.train_frames(
                em,
                [x for x, _ in train],
                hybrid.uniform_alignment(hm, train),
                [x for x, _ in val],
                hybrid.uniform_alignment(hm, val),
                max_epochs=epochs,
                patience=10,
                batch_size=batch,
                chunk=CHUNK,
                lr=1e-2,
                seed=3,
            )
            results[name] = {"params": {k: v.clone() for k, v in em.state_dict().items()}, "report": report}
        for name in SEQUENCE_RUNS:
            current["name"] = name
            train = _runs(RUN_LENGTHS, seed=0)
            em = _emission(train, seed=1)
            hm = hybrid.build_hybrid_models(em, ["a", "b"], 2)
            targets, den = _sequence_targets(hm, train)
            n = len(targets)
            batch = n if name.endswith("full_batch") else (2 if n % 2 else n - 1)  # minibatches: the last holds 1
            validated = name == "sequence_validated"  # validation chunks (shares of every batch), early stopping
            val = _sequence_targets(hm, _runs((100,), seed=1))[0] if validated else None
            history = hybrid.sequence_train(
                em,
                targets,
                den.model.log_params(),
                hm.composite_index(den),
                objective="mmi",
                n_epochs=3 if validated else 2,
                lr=0.5 if validated else 1e-2,
                batch_size=batch,
                seed=5,
                boost=0.5,
                frame_weight=0.5,
                state_labels=torch.tensor([0, 0, 1, 1]),
                val_targets=val,
                patience=1 if validated else None,
            )
            results[name] = {
                "params": {k: v.clone() for k, v in em.state_dict().items()},
                "history": history,
                "n_targets": n,
                "batch": batch,
            }
    return results


@pytest.fixture(scope="module")
def one_process(tmp_path_factory):
    out = tmp_path_factory.mktemp("one") / "one.pt"
    run_all(str(out), devices=1)
    return torch.load(out, weights_only=False), torch.load(f"{out}.rank0", weights_only=False)


def _shares(seen, name):
    return [n for case, n in seen if case == name]


def test_hybrid_trainings_under_ddp_equal_one_process(ddp_worker_run, one_process):
    one, one_seen = one_process
    _modules, out, returncode, stderr = ddp_worker_run  # the worker's second part: run_all(out, 2)
    assert returncode == 0 and out.exists(), f"exit status {returncode}: {stderr}"
    many = torch.load(out, weights_only=False)
    seen = [torch.load(f"{out}.rank{k}", weights_only=False) for k in range(2)]
    assert one["world_size"] == 1 and many["world_size"] == 2
    for name in (*FRAME_RUNS, *SEQUENCE_RUNS):
        for k, a in one[name]["params"].items():
            if a.is_floating_point():
                torch.testing.assert_close(many[name]["params"][k], a, rtol=1e-6, atol=1e-8, msg=f"{name}: {k}")
        # each process computed its share of every global batch: rank::2 of it
        whole = _shares(one_seen, name)
        assert _shares(seen[0], name) == [(n + 1) // 2 for n in whole], name
        assert _shares(seen[1], name) == [n // 2 for n in whole], name
        assert 0 in _shares(seen[1], name) or name.endswith("full_batch"), name  # an empty share ran
    for name in FRAME_RUNS:  # the validation loss every process's callbacks saw: that of all frames
        a, b = one[name]["report"], many[name]["report"]
        assert (a["best_epoch"], a["epochs_run"]) == (b["best_epoch"], b["epochs_run"]), name
        assert abs(a["best_val_loss"] - b["best_val_loss"]) <= 1e-6 * abs(a["best_val_loss"]), name
    assert _shares(one_seen, "frames_full_batch")[:2] == [7, 3]  # one train batch of 7, one val batch of 3
    for name in SEQUENCE_RUNS:
        assert len(one[name]["history"]) == len(many[name]["history"]) >= 2
        for h1, h2 in zip(one[name]["history"], many[name]["history"]):
            assert h1.keys() == h2.keys()
            for key, v in h1.items():  # the logged validation values pass through float32
                tol = 1e-6 if key.startswith("val_") else 1e-9
                assert abs(h2[key] - v) <= tol * max(1.0, abs(v)), (name, key, h1, h2)
    assert "val_objective_per_frame" in one["sequence_validated"]["history"][0]


# ---------------------------------------------------------------------------- the whole job
JOB = [
    "experiment=indoor_hybrid",
    "corpus.n_train=5",
    "corpus.n_test=2",
    "hybrid.n_rounds=1",
    "hybrid.train.max_epochs=3",
    "hybrid.train.patience=2",
    "hybrid.forest_trees=5",
    "hybrid.penalty_grid=[0.0]",
    "hybrid.alpha_grid=[1.0]",
    "hybrid.transition_iter=1",
    "hybrid.emission.hidden=8",
    "hybrid.emission.dropout=0.0",
    "hybrid.sequence={objective: mmi, n_epochs: 2, lr: 1.0e-3, batch_size: 3, chunk_frames: 60, boost: 0.5}",
    "em.n_iter=1",
    "logger=none",
    "callbacks=none",
]


def _job(tmp_path, name, extra=()):
    run_dir = tmp_path / name
    env = worker_env(master=False, HMM2_OUTPUT_ROOT=str(tmp_path / "outputs"))
    r = subprocess.run(
        [sys.executable, os.path.join(ROOT, "scripts", "recognize.py"), *JOB, *extra, f"hydra.run.dir={run_dir}"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert r.returncode == 0, r.stderr[-4000:]
    return run_dir


@pytest.mark.slow
def test_hybrid_job_under_ddp_gives_the_rates_of_one_process(tmp_path):
    one = json.loads((_job(tmp_path, "one") / "summary.json").read_text())
    ddp_dir = _job(tmp_path, "ddp", ["trainer=ddp"])
    ddp = json.loads((ddp_dir / "summary.json").read_text())
    assert (ddp_dir / ".rank1" / "summary.json").exists()
    assert [r["system"] for r in ddp["rows"]] == [r["system"] for r in one["rows"]]
    for a, b in zip(one["rows"], ddp["rows"]):
        for key in ("recognized", "substituted", "deleted", "inserted", "frame_accuracy"):
            assert a[key] == b[key], (a["system"], key)
    for track, hist in one["training"].items():
        other = ddp["training"][track]
        for a, b in zip(hist["frame_rounds"], other["frame_rounds"], strict=True):
            assert a["best_epoch"] == b["best_epoch"]
            assert abs(a["best_val_loss"] - b["best_val_loss"]) <= 1e-6 * abs(a["best_val_loss"])
        assert len(hist["sequence"]) == len(other["sequence"]) == 2
        for a, b in zip(hist["sequence"], other["sequence"]):
            assert abs(a["mmi_per_frame"] - b["mmi_per_frame"]) <= 1e-6 * max(1.0, abs(a["mmi_per_frame"]))
