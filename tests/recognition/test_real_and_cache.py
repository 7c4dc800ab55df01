"""Real wall-following data (skipped when ../shared is not beside the clone), the time split, data
path resolution, frame accuracy and the trained-model cache of decode-time-only sweeps."""

import json

import numpy as np
import pytest

from recognition_helpers import recognize_cfg
from hmm2torch.corpora.core import Run, Segment, SensorSpec
from hmm2torch.experiments import recognize as E
from hmm2torch.recognition.decode import RecognizedSegment

WF = E.resolve_data_path("../shared/data/wall-following/sensor_readings_24.csv")


def _run_with_segments(rng, T=200):
    cuts = np.sort(rng.choice(np.arange(1, T), size=15, replace=False))
    bounds = [0, *cuts.tolist(), T]
    segs = [Segment(a, b, "ab"[k % 2]) for k, (a, b) in enumerate(zip(bounds[:-1], bounds[1:]))]
    return Run(
        "r",
        rng.normal(size=(T, 2)),
        np.arange(T) * 0.1,
        [SensorSpec("a", ""), SensorSpec("b", "")],
        tracks={"t": segs},
        aux={"d": np.arange(T, dtype=float)},
    )


@pytest.mark.parametrize("fraction", [0.3, 0.6, 0.9])
def test_split_in_time_partitions_the_run(fraction):
    run = _run_with_segments(np.random.default_rng(int(fraction * 10)))
    a, b = E.split_in_time(run, fraction)
    assert np.array_equal(np.concatenate([a.frames, b.frames]), run.frames)
    assert np.array_equal(np.concatenate([a.aux["d"], b.aux["d"]]), run.aux["d"])
    assert list(a.frame_labels("t")) + list(b.frame_labels("t")) == list(run.frame_labels("t"))
    starts = [s.start for s in run.tracks["t"]]
    assert a.n_frames in starts  # snapped to a boundary: no segment cut
    assert len(a.tracks["t"]) + len(b.tracks["t"]) == len(run.tracks["t"])
    nearest = min(abs(s - fraction * run.n_frames) for s in starts[1:])
    assert abs(a.n_frames - fraction * run.n_frames) == pytest.approx(nearest, abs=0.5)
    c, d = E.split_in_time(run, fraction, snap=False)
    assert c.n_frames == round(fraction * run.n_frames) and c.n_frames + d.n_frames == run.n_frames


def test_resolve_data_path(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert E.resolve_data_path(str(tmp_path / "x.csv")) == tmp_path / "x.csv"  # absolute: as given
    assert E.resolve_data_path("conf/recognize.yaml") == E.REPO_ROOT / "conf" / "recognize.yaml"  # repo root
    (tmp_path / "conf").mkdir()
    (tmp_path / "conf" / "recognize.yaml").write_text("")
    assert E.resolve_data_path("conf/recognize.yaml") == tmp_path / "conf" / "recognize.yaml"  # cwd first
    monkeypatch.setenv("H2T_TEST_DIR", str(tmp_path))
    assert E.resolve_data_path("$H2T_TEST_DIR/y") == tmp_path / "y"
    with pytest.raises(FileNotFoundError, match="corpus.path"):
        E.wall_following_corpus(path="no/such/file.csv")


def test_frame_accuracy_matches_per_frame_count():
    rng = np.random.default_rng(3)
    refs, hyps, good, total = [], [], 0, 0
    for _ in range(4):
        run = _run_with_segments(rng, T=int(rng.integers(30, 80)))
        ref = run.tracks["t"]
        labels = rng.choice(["a", "b"], size=run.n_frames)
        hyp = [RecognizedSegment(str(lab), i, i + 1, 0.0, 0) for i, lab in enumerate(labels)]
        refs.append(ref)
        hyps.append(hyp)
        good += int((run.frame_labels("t") == labels).sum())
        total += run.n_frames
    assert E.frame_accuracy(refs, hyps) == pytest.approx(good / total)


@pytest.mark.skipif(not WF.exists(), reason="shared wall-following data not beside the repository")
def test_wall_following_experiment(tmp_path, capsys):
    cfg = recognize_cfg(tmp_path, ["experiment=wall_following", "em.n_iter=1", "recognition.penalty_sweep=[]"])
    corpus = E.wall_following_corpus(cfg.corpus.path, cfg.corpus.train_fraction)
    train, test = corpus.split_runs("train")[0], corpus.split_runs("test")[0]
    assert train.n_frames + test.n_frames == 5456
    assert abs(train.n_frames / 5456 - cfg.corpus.train_fraction) < 0.01
    res = E.run(cfg)
    out = capsys.readouterr().out
    assert "rows: recognised, columns: true" in out and "Inserted" in out
    t = res.table.totals
    assert t["seen"] == len(test.tracks["command"])  # every test command segment is scored
    assert t["recognized"] + t["substituted"] + t["deleted"] == t["seen"]
    assert t["recognized"] > 0.15 * t["seen"]  # well above nothing, on real data
    s = json.loads((tmp_path / "summary.json").read_text())
    assert 0.4 < s["frame_accuracy"]["command"] <= 1.0
    assert (tmp_path / "checkpoint.pt").exists()


def test_cache_reuses_training_for_decode_time_settings(tmp_path, capsys):
    base = [
        "experiment=indoor",
        "corpus.n_train=4",
        "corpus.n_test=2",
        "em.n_iter=2",
        "em.embedded_iter=1",
        "recognition.penalty_sweep=[]",
    ]
    cache = f"cache_dir={tmp_path / 'cache'}"
    first = E.run(recognize_cfg(tmp_path / "a", base + [cache, "recognition.entry_penalty=0.0"]))
    second = E.run(recognize_cfg(tmp_path / "b", base + [cache, "recognition.entry_penalty=-10.0"]))
    fresh = E.run(recognize_cfg(tmp_path / "c", base + ["recognition.entry_penalty=-10.0"]))
    capsys.readouterr()
    assert not first.summary["cache"]["corpus"] and not first.summary["cache"]["models/left"]
    assert second.summary["cache"]["corpus"] and second.summary["cache"]["models/left"]
    assert second.summary["cache"]["models/right"]
    assert second.table.confusion == fresh.table.confusion and second.table.totals == fresh.table.totals
    assert second.summary["timings"]["train_s"] == 0.0
    files = sorted(p.name for p in (tmp_path / "cache").iterdir())
    assert len(files) == 3 and sum(f.startswith("models_") for f in files) == 2  # one corpus, one per track
