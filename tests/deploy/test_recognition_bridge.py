"""The checkpoint of ``scripts/recognize.py`` (hmm2torch.experiments.recognize) -> recognisers ->
exported artefacts that decode exactly like ``hmm2torch.recognition.decode`` (identical labels,
states and segments, scores within 1e-5), offline and streaming, TorchScript and ONNX."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf, open_dict

from hmm2torch.deploy import Detector, export, load_detector, load_torchscript
from hmm2torch.deploy.bridge import Recogniser, load_any_checkpoint, load_tracks, recognition_tracks
from hmm2torch.experiments import CONFIG_DIR
from hmm2torch.recognition import compile_network, parse_grammar, recognize
from hmm2torch.recognition.checkpoint import load_recognition_checkpoint

CONF = CONFIG_DIR
ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))


def close(a: float, b: float) -> bool:
    return abs(a - b) <= 1e-5 * max(1.0, abs(b))


@pytest.fixture(scope="module")
def indoor(tmp_path_factory):
    """A tiny indoor experiment (as tests/recognition/test_experiment.py runs it): checkpoint + corpus."""
    from hmm2torch.experiments.recognize import load_corpus, run

    out = tmp_path_factory.mktemp("recognize")
    with initialize_config_dir(config_dir=os.path.abspath(CONF), version_base="1.3"):
        cfg = compose(
            "recognize",
            overrides=[
                "experiment=indoor",
                "corpus.n_train=6",
                "corpus.n_test=2",
                "em.n_iter=2",
                "em.embedded_iter=1",
                "recognition.penalty_sweep=[]",
                "recognition.entry_penalty=-2.0",
                "validation.fraction=0.0",
            ],
        )
    with open_dict(cfg):
        cfg.output_dir = str(out)
    OmegaConf.resolve(cfg)
    res = run(cfg)
    ckpt = str(out / "checkpoint.pt")
    return ckpt, load_corpus(cfg), res.networks


def test_tracks_and_errors(indoor):
    ckpt, corpus, networks = indoor
    recs = load_tracks(ckpt, corpus=corpus)
    assert list(recs) == ["left", "right"]
    rec = recs["left"]
    assert rec.label_names[0] == "corridor" and rec.network.n_states == networks["left"].n_states
    assert [s["name"] for s in rec.sensors] == corpus.sensor_names and rec.sensors[0]["unit"] == "inch"
    assert rec.frame_period == corpus.frame_period and rec.meta["entry_penalty"] == -2.0
    assert load_any_checkpoint(ckpt, track="right").track == "right"
    with pytest.raises(ValueError, match="pick one with track="):
        load_any_checkpoint(ckpt)
    with pytest.raises(ValueError, match="no track 'middle'"):
        load_any_checkpoint(ckpt, track="middle")


def test_export_equals_recognition_decode(indoor, tmp_path):
    ckpt, corpus, networks = indoor
    recs = load_tracks(ckpt, corpus=corpus)
    for track, rec in recs.items():
        net = networks[track]  # the experiment's own network (penalty -2 applied)
        paths = export(rec, str(tmp_path / track), "det", max_lag=100, onnx_window=10, source=ckpt)
        mod, meta = load_torchscript(paths["torchscript"], sensors=corpus.sensor_names)
        assert meta["track"] == track and meta["label_names"] == list(net.labels)
        onnx_det = load_detector(paths["metadata"], runtime="onnx")
        for run in corpus.split_runs("test"):
            x, _ = rec.pipeline.transform_run(run)
            ref = recognize(net, x.double())
            ref_states = ref.states[0]
            ref_segs = [(s.label, s.start, s.end) for s in ref.segments[0]]
            frames = torch.as_tensor(run.frames, dtype=torch.float32)
            labels, states, score, segs = mod(frames)
            assert torch.equal(states, ref_states)
            assert torch.equal(labels, net.model_of_state[ref_states])
            assert close(float(score), float(ref.log_prob[0]))
            assert [(rec.label_names[l], s, e) for l, s, e in segs.tolist()] == ref_segs
            det = Detector(mod)
            assert [(e.label, e.start, e.end) for e in det.run(frames, chunk=7)] == ref_segs
            assert close(det.score(), float(ref.log_prob[0]))
            assert [(e.label, e.start, e.end) for e in onnx_det.run(run.frames)] == ref_segs
            assert rec.segments(frames) == ref_segs


def test_same_label_twice_is_two_segments(indoor):
    """A network entering a second node of the same model: recognition cuts a segment there
    (node entry, same label); so must the artefact (offline and streaming)."""
    ckpt, corpus, _ = indoor
    ck = load_recognition_checkpoint(ckpt)
    models = ck["models"]["left"]
    net = compile_network(parse_grammar("corridor corridor", models=list(models)), models)
    ref_rec = recognition_tracks(ck, ckpt, "left")["left"]
    from hmm2torch.deploy.bridge import from_network

    rec = from_network(net, ref_rec.pipeline, "left")
    run = corpus.split_runs("test")[0]
    x, _ = rec.pipeline.transform_run(run)
    ref = [(s.label, s.start, s.end) for s in recognize(net, x.double()).segments[0]]
    assert len(ref) == 2 and ref[0][0] == ref[1][0] == "corridor"
    mod = torch.jit.script(rec.decoder(max_lag=100000))  # no forced decision: online = offline
    segs = mod(torch.as_tensor(run.frames, dtype=torch.float32))[3]
    assert [(rec.label_names[l], s, e) for l, s, e in segs.tolist()] == ref
    ev = Detector(mod).run(run.frames)
    assert [(e.label, e.start, e.end) for e in ev] == ref
    # the checkpoint of this package keeps the decoding parameters and the segment cuts
    rec2 = Recogniser.from_state(rec.state())
    assert rec2.segments(run.frames) == ref


def test_artefact_in_fresh_process(indoor, tmp_path):
    ckpt, corpus, networks = indoor
    rec = load_any_checkpoint(ckpt, track="left", corpus=corpus)
    paths = export(rec, str(tmp_path), "det", onnx_window=None)
    run = corpus.split_runs("test")[0]
    torch.save(torch.as_tensor(run.frames, dtype=torch.float32), tmp_path / "x.pt")
    ref = rec.segments(run.frames)
    code = (
        "import sys, torch\n"
        f"sys.path.insert(0, {str(tmp_path)!r})\n"
        "from detector_host import load_detector\n"
        f"det = load_detector({paths['torchscript']!r})\n"
        "m = det.decoder\n"
        f"x = torch.load({str(tmp_path / 'x.pt')!r})\n"
        "segs = m(x)[3].tolist()\n"
        "ev = [det.push(x[t]) for t in range(x.shape[0])]\n"
        "ev = [e for v in ev for e in v] + det.flush()\n"
        "assert not [n for n in sys.modules if n.startswith('hmm2torch')]\n"
        "print([(m.label_names[l], s, e) for l, s, e in segs] == [(e[0], e[1], e[2]) for e in ev])\n"
        "print(repr([(m.label_names[l], s, e) for l, s, e in segs]))\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=str(tmp_path), env=env, timeout=120
    )
    assert out.returncode == 0, out.stderr
    first, second = out.stdout.strip().splitlines()
    assert first == "True" and eval(second) == ref


def _run_script(script: str, args: list[str], capsys) -> str:
    """``scripts/<script> ARGS`` in-process (runpy; the environment and Hydra's job logging
    restored after it): what it printed to stdout; a failed job fails the test."""
    import logging
    import runpy

    root_logger, env, argv = logging.getLogger(), dict(os.environ), list(sys.argv)
    handlers, level = list(root_logger.handlers), root_logger.level
    capsys.readouterr()
    sys.argv = [script, *args]
    try:
        runpy.run_path(os.path.join(ROOT, "scripts", script), run_name="__main__")
    except SystemExit as exc:
        assert exc.code in (None, 0), (exc.code, capsys.readouterr().err[-3000:])
    finally:
        for handler in set(root_logger.handlers) - set(handlers):
            handler.close()
        root_logger.handlers[:], root_logger.level = handlers, level
        os.environ.clear()
        os.environ.update(env)
        sys.argv = argv
    return capsys.readouterr().out


def test_export_and_detect_commands_end_to_end(indoor, tmp_path, capsys, monkeypatch):
    """scripts/export.py then scripts/detect.py (the hmm2-export / hmm2-detect jobs, in-process) on
    the tiny experiment's checkpoint: one artefact set per track, and the ONNX replay of a test run
    prints the features that the offline decode of the same frames finds."""
    import csv

    ckpt, corpus, _ = indoor
    out = tmp_path / "export"
    monkeypatch.chdir(tmp_path)
    stdout = _run_script(
        "export.py",
        [f"checkpoint={ckpt}", f"out_dir={out}", "check.frames=50", f"paths.output_root={tmp_path / 'outputs'}"],
        capsys,
    )
    assert '"onnx_segments_identical": true' in stdout
    for track in ("left", "right"):
        assert all((out / f"detector_{track}.{ext}").exists() for ext in ("pt", "onnx", "json"))
    run = corpus.split_runs("test")[0]
    frames = run.frames[:200]
    with open(tmp_path / "run.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(corpus.sensor_names)
        w.writerows(frames.tolist())
    stdout = _run_script(
        "detect.py",
        [
            f"artefact={out / 'detector_left.json'}",
            "runtime=onnx",
            f"csv={tmp_path / 'run.csv'}",
            "max_lag=1000",
            f"paths.output_root={tmp_path / 'outputs'}",
        ],
        capsys,
    )
    printed = [
        line.split(":")[1].split()[0]
        for line in stdout.splitlines()
        if line.startswith("frame") or line.startswith("t=")
    ]
    rec = load_any_checkpoint(ckpt, track="left")
    offline = [label for label, _, _ in rec.segments(torch.as_tensor(frames, dtype=torch.float32))]
    assert offline and printed == offline, (stdout[-2000:], offline)
