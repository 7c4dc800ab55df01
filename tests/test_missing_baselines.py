"""The two experiment baselines for missing readings (``missing: drop_frames | impute_mean`` of
the recognition job, ``hmm2torch.corpora.baselines``): frames and segments kept, the training
means imputed, hypotheses of the kept frames mapped back onto every frame, and the default
(``error``) unchanged."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import open_dict

from hmm2torch.corpora import CorpusError, Run, Segment, SensorSpec
from hmm2torch.corpora.baselines import complete_frames, impute_means, keep_frames, training_means
from hmm2torch.experiments import CONFIG_DIR
from hmm2torch.experiments.config import override, to_recognize_config
from hmm2torch.experiments.recognize.cache import Cache
from hmm2torch.experiments.recognize.data import model_policy, prepare_data, reading_policy
from hmm2torch.experiments.recognize.decode import on_all_frames
from hmm2torch.recognition.decode import RecognizedSegment


def _run(frames, segments, run_id="r"):
    frames = np.asarray(frames, dtype=np.float64)
    sensors = [SensorSpec(f"s{j}", "m") for j in range(frames.shape[1])]
    T = frames.shape[0]
    return Run(
        run_id,
        frames,
        0.1 * np.arange(T),
        sensors,
        tracks={"place": [Segment(a, b, lab) for a, b, lab in segments]},
        aux={"distance": np.arange(T, dtype=np.float64)},
    )


NAN = float("nan")


def test_keep_frames_cuts_frames_time_aux_and_reencodes_segments():
    frames = [[0, 1], [NAN, 1], [2, 2], [3, NAN], [4, 4], [5, 5], [6, 6]]
    # corridor [0, 2), door [2, 4), corridor [4, 7); frames 1 and 3 lack a reading
    run = _run(frames, [(0, 2, "corridor"), (2, 4, "door"), (4, 7, "corridor")])
    keep = complete_frames(run)
    assert keep.tolist() == [True, False, True, False, True, True, True]
    assert complete_frames(run, [0]).tolist() == [True, False, True, True, True, True, True]
    out = keep_frames(run, keep)
    assert out.n_frames == 5
    np.testing.assert_array_equal(out.frames[:, 0], [0, 2, 4, 5, 6])
    np.testing.assert_array_equal(out.time, 0.1 * np.array([0, 2, 4, 5, 6]))
    np.testing.assert_array_equal(out.aux["distance"], [0, 2, 4, 5, 6])
    assert out.tracks["place"] == [Segment(0, 1, "corridor"), Segment(1, 2, "door"), Segment(2, 5, "corridor")]
    # the door's last frame dropped too: the two corridors merge into one segment
    keep[2] = False
    assert keep_frames(run, keep).tracks["place"] == [Segment(0, 4, "corridor")]
    assert run.n_frames == 7 and np.isnan(run.frames).sum() == 2  # the input is left alone
    with pytest.raises(CorpusError, match="keep must be"):
        keep_frames(run, keep[:3])


def test_training_means_over_present_readings_and_imputation_of_missing_ones_only():
    a = _run([[1.0, NAN], [3.0, 4.0]], [(0, 2, "x")], "a")
    b = _run([[NAN, 8.0], [5.0, NAN]], [(0, 2, "x")], "b")
    means = training_means([a, b])
    np.testing.assert_allclose(means, [np.mean([1.0, 3.0, 5.0]), np.mean([4.0, 8.0])])
    c = impute_means(b, means)
    np.testing.assert_array_equal(c.frames, [[means[0], 8.0], [5.0, means[1]]])
    assert np.isnan(b.frames).sum() == 2 and c.tracks == b.tracks
    with pytest.raises(CorpusError, match="sensor 's1' has no reading present"):
        training_means([_run([[1.0, NAN]], [(0, 1, "x")])])


def test_hypotheses_on_kept_frames_map_back_onto_every_frame():
    kept = np.array([0, 2, 3, 6, 7])
    segs = [
        RecognizedSegment("a", 0, 2, -1.0, 0),
        RecognizedSegment("b", 2, 4, -2.0, 1),
        RecognizedSegment("a", 4, 5, -3.0, 0),
    ]
    out = on_all_frames(segs, kept, 9)
    assert [(s.label, s.start, s.end) for s in out] == [("a", 0, 3), ("b", 3, 7), ("a", 7, 9)]
    assert [s.score for s in out] == [-1.0, -2.0, -3.0]
    assert on_all_frames([], kept, 9) == []


TABLE = [
    "corpus=table",
    "features=table",
    "recognition=table",
    "corpus.path=log.csv",
    "corpus.sensor_prefix=sonar_",
    "corpus.label_column=lab",
    "corpus.time_column=t",
    "corpus.labels=[a,b]",
    'recognition.grammar="(a | b)+"',
    "hmm.n_states=2",
    "em.embedded_iter=0",
]


def _compose(overrides):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        cfg = compose("recognize", overrides=list(overrides))
    with open_dict(cfg):
        cfg.output_dir = "unused"
    return to_recognize_config(cfg)


def _write_log(path, T=200, blanks=()):
    rng = np.random.default_rng(0)
    lab = ["a" if (i // 20) % 2 == 0 else "b" for i in range(T)]
    x = np.where(np.array(lab) == "a", 0.0, 3.0)[:, None] + rng.normal(scale=0.5, size=(T, 2))
    rows = []
    for i in range(T):
        cells = [f"{0.5 * i:g}", f"{x[i, 0]:.6f}", f"{x[i, 1]:.6f}", lab[i]]
        for frame, col in blanks:
            if frame == i:
                cells[col] = ""
        rows.append(",".join(cells))
    path.write_text("t,sonar_1,sonar_2,lab\n" + "\n".join(rows) + "\n")


BLANKS = [(5, 1), (6, 2), (6, 1), (150, 2), (190, 1)]  # frames 5, 6, 150, 190 lack a reading


def test_the_job_takes_the_baselines_only_by_name_and_error_stays_the_default(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    _write_log(tmp_path / "log.csv", blanks=BLANKS)
    cfg = _compose(TABLE)
    assert cfg.missing == "error"
    with pytest.raises(Exception, match=r"log\.csv:\d+: column 'sonar_\d': NaN \(a missing reading\)"):
        prepare_data(cfg, Cache(None))
    for policy in ("drop_frames", "impute_mean"):
        cfg = _compose(TABLE + [f"missing={policy}"])
        assert cfg.em.missing == policy and cfg.em.options()["missing"] == "error"
        assert reading_policy(policy) == "marginalise" and model_policy(policy) == "error"
    assert model_policy("marginalise") == "marginalise" and reading_policy("error") == "error"
    with pytest.raises(ValueError, match=r"^missing: expected one of \['error', 'marginalise'\], got 'skip'"):
        model_policy("skip")
    # a compare variant's missing carries em.missing with it
    varied = override(_compose(TABLE + ["missing=marginalise"]), {"missing": "impute_mean"})
    assert varied.missing == varied.em.missing == "impute_mean"


def _complete(cfg):
    return {t: {r: x.clone() for r, x in f.frames.items()} for t, f in prepare_data(cfg, Cache(None)).features.items()}


def test_drop_frames_keeps_the_complete_frames_and_the_full_reference(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    _write_log(tmp_path / "log.csv", blanks=BLANKS)
    data = prepare_data(_compose(TABLE + ["missing=drop_frames"]), Cache(None))
    assert sum(data.missing_readings.values()) == 5
    raw = {r.run_id: r for r in data.corpus.runs}
    for feats in data.features.values():
        for r in data.train_runs + data.val_runs + data.test_runs:
            n_complete = int(complete_frames(raw[r.run_id]).sum())
            x = feats.frames[r.run_id]
            assert x.shape[0] == n_complete and not torch.isnan(x).any()
            if r in data.train_runs:  # training runs: segments on the kept frames
                assert r.run_id not in feats.kept
                assert feats.prepared[r.run_id].n_frames == n_complete
                assert feats.prepared[r.run_id].tracks["label"][-1].end == n_complete
            else:  # held-out runs: the full reference, the indices of the kept frames
                assert feats.prepared[r.run_id].n_frames == raw[r.run_id].n_frames
                np.testing.assert_array_equal(feats.kept[r.run_id], np.flatnonzero(complete_frames(raw[r.run_id])))
    assert sum(r.n_frames - int(complete_frames(r).sum()) for r in data.corpus.runs) == 4


def test_impute_mean_fills_the_training_means_and_complete_data_is_unchanged(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    _write_log(tmp_path / "log.csv", blanks=BLANKS)
    cfg = _compose(TABLE + ["missing=impute_mean"])
    data = prepare_data(cfg, Cache(None))
    assert sum(data.missing_readings.values()) == 5
    gappy = prepare_data(_compose(TABLE + ["missing=marginalise"]), Cache(None))
    means = training_means(gappy.train_runs)
    for before, after in zip(gappy.corpus.runs, data.corpus.runs):
        gap = np.isnan(before.frames)
        np.testing.assert_array_equal(after.frames[~gap], before.frames[~gap])
        np.testing.assert_array_equal(after.frames[gap], np.broadcast_to(means, before.frames.shape)[gap])
    assert not any(torch.isnan(x).any() for f in data.features.values() for x in f.frames.values())
    # no missing reading: either baseline gives the features of the default policy, bit for bit
    _write_log(tmp_path / "log.csv")
    ref = _complete(_compose(TABLE))
    for policy in ("drop_frames", "impute_mean"):
        got = _complete(_compose(TABLE + [f"missing={policy}"]))
        assert got.keys() == ref.keys()
        for t in ref:
            assert got[t].keys() == ref[t].keys() and all(torch.equal(got[t][r], ref[t][r]) for r in ref[t])


def test_a_corpus_error_under_the_baselines_still_names_inf(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    _write_log(tmp_path / "log.csv")
    text = (tmp_path / "log.csv").read_text().splitlines()
    cells = text[10].split(",")
    cells[1] = "inf"
    text[10] = ",".join(cells)
    (tmp_path / "log.csv").write_text("\n".join(text) + "\n")
    with pytest.raises(Exception, match=r"inf"):
        prepare_data(_compose(TABLE + ["missing=impute_mean"]), Cache(None))


@pytest.mark.parametrize("policy", ["drop_frames", "impute_mean"])
def test_the_job_with_a_baseline_decodes_and_scores_every_frame_of_the_test_runs(policy, tmp_path, monkeypatch):
    from hmm2torch.experiments.recognize import run

    monkeypatch.chdir(tmp_path)
    _write_log(tmp_path / "log.csv", blanks=BLANKS)
    cfg = _compose(TABLE + [f"missing={policy}", f"output_dir={tmp_path}", "logger=none", "callbacks=none"])
    res = run(cfg)
    data = prepare_data(cfg, Cache(None))
    assert res.summary["missing"]["policy"] == policy and res.summary["missing"]["readings"] == 5
    for k, r in enumerate(data.test_runs):
        hyp = res.hyps["label"][k]
        assert hyp[0].start == 0 and hyp[-1].end == r.n_frames  # on the full reference, kept frames or not
        assert all(a.end == b.start for a, b in zip(hyp, hyp[1:]))
    assert res.table.totals["recognized"] == res.table.totals["seen"] > 0  # two well-separated places
