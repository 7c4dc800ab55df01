"""Paired / opposite-side places, the validation split, the operating point chosen on validation
data, seed statistics, generated docs sections, duration pmfs, and a tiny multi-seed run."""

import csv
import math

import numpy as np
import pytest
import torch

from hmm2torch.corpora.core import Corpus, Run, Segment, SensorSpec
from hmm2torch.recognition import places as P
from hmm2torch.experiments.report import write_docs_section
from hmm2torch.recognition import protocol as R
from hmm2torch.recognition.scoring import Event, ScoreTable

from recognition_helpers import recognize_cfg


def _run(left, right, T=60, run_id="r"):
    def track(items):
        segs, pos = [], 0
        for a, b, lab in items:
            if a > pos:
                segs.append(Segment(pos, a, "corridor"))
            segs.append(Segment(a, b, lab))
            pos = b
        if pos < T:
            segs.append(Segment(pos, T, "corridor"))
        return segs

    return Run(
        run_id,
        np.zeros((T, 1)),
        np.arange(T) * 0.1,
        [SensorSpec("s", "")],
        tracks={"left": track(left), "right": track(right)},
    )


def _corpus(runs):
    return Corpus(
        "c",
        [SensorSpec("s", "")],
        {"left": ["corridor", "open_door_left", "t_left"], "right": ["corridor", "open_door_right", "t_right"]},
        runs,
        splits={"train": [r.run_id for r in runs]},
    )


def test_pair_places_relabels_overlapping_doors_on_both_sides():
    run = _run([(10, 20, "open_door_left"), (40, 50, "open_door_left")], [(15, 25, "open_door_right")])
    c = P.pair_places(_corpus([run]), ["left", "right"], ["open_door_left", "open_door_right"], "door_door")
    r = c.runs[0]
    assert [(s.start, s.end, s.label) for s in r.tracks["left"] if s.label != "corridor"] == [
        (10, 20, "door_door"),
        (40, 50, "open_door_left"),
    ]
    assert [(s.start, s.end, s.label) for s in r.tracks["right"] if s.label != "corridor"] == [(15, 25, "door_door")]
    assert "door_door" in c.label_sets["left"] and "door_door" in c.label_sets["right"]
    # staggered doors (2 of 10 frames overlap) are two single doors with min_overlap 0.5
    stag = _run([(10, 20, "open_door_left")], [(18, 28, "open_door_right")])
    c2 = P.pair_places(_corpus([stag]), ["left", "right"], ["open_door_left", "open_door_right"], "door_door", 0.5)
    assert "door_door" not in set(c2.runs[0].frame_labels("left")) | set(c2.runs[0].frame_labels("right"))
    c3 = P.pair_places(_corpus([stag]), ["left", "right"], ["open_door_left", "open_door_right"], "door_door", 0.0)
    assert (c3.runs[0].frame_labels("left")[10:20] == "door_door").all()
    with pytest.raises(ValueError, match="track"):
        P.pair_places(_corpus([run]), ["left", "nope"], ["open_door_left", "open_door_right"], "door_door")


def test_opposite_places_background_of_its_own_and_short_pieces():
    # a left door over plain right wall -> right 'opposite_door'; a 3-frame overlap edge stays corridor
    run = _run([(10, 22, "open_door_left"), (40, 52, "open_door_left")], [(49, 58, "open_door_right")])
    c = P.opposite_places(
        _corpus([run]),
        ["left", "right"],
        "corridor",
        {"left": {"open_door_right": "opposite_door"}, "right": {"open_door_left": "opposite_door"}},
        min_length=5,
    )
    right = c.runs[0].frame_labels("right")
    assert (right[10:22] == "opposite_door").all() and right[9] == "corridor" and right[22] == "corridor"
    assert (right[40:49] == "opposite_door").all()  # 9 frames before the right door starts
    left = c.runs[0].frame_labels("left")
    assert (left[52:58] == "opposite_door").all()  # the right door's 6 frames past the left one
    assert "opposite_door" in c.label_sets["right"]
    # every frame keeps exactly one label and the places themselves are untouched
    assert (c.runs[0].frame_labels("left")[10:22] == "open_door_left").all()
    short = _run([(10, 13, "open_door_left")], [])
    c2 = P.opposite_places(
        _corpus([short]), ["left", "right"], "corridor", {"right": {"open_door_left": "opposite_door"}}, min_length=5
    )
    assert (c2.runs[0].frame_labels("right") == "corridor").all()


def test_channel_events_rules():
    E = Event
    # reference: overlapping single doors pair on the left, the right one is ignored
    lref, rref = [E("open_door_left", 10, 20)], [E("open_door_right", 12, 22), E("open_door_right", 40, 50)]
    # hypotheses: the left network says door_door, the right one a door there and a lone door_door later;
    # a lone left door_door is a left door
    lhyp, rhyp = (
        [E("door_door", 11, 20), E("door_door", 60, 70)],
        [E("open_door_right", 12, 21), E("door_door", 40, 50)],
    )
    (_, lr, lh), (_, rr, rh) = P.channel_events(lref, rref, lhyp, rhyp)
    assert lr == [E("door_door", 10, 20)] and lh == [E("door_door", 11, 20), E("open_door_left", 60, 70)]
    assert rr == [E(P.PAIR_IGNORE, 12, 22), E("open_door_right", 40, 50)]
    assert rh == [E("open_door_right", 40, 50)]  # paired right hyp dropped; lone pair -> right door
    # a single left door overlapping a right door_door hypothesis is the pair
    (_, _, lh2), _ = P.channel_events([], [], [E("open_door_left", 5, 9)], [E("door_door", 6, 10)])
    assert lh2 == [E("door_door", 5, 9)]
    (_, lr3, _), (_, rr3, _) = P.channel_events(
        [E("open_door_left", 10, 20)], [E("open_door_right", 18, 28)], [], [], min_overlap=0.5
    )
    assert lr3 == [E("open_door_left", 10, 20)] and rr3 == [E("open_door_right", 18, 28)]


def test_validation_split_takes_every_kth_run():
    runs = [_run([], [], run_id=f"train_{i:03d}") for i in range(10)]
    c = P.validation_split(_corpus(runs), 2)
    assert c.splits["validation"] == ["train_004", "train_009"]
    assert len(c.splits["train"]) == 8 and not set(c.splits["train"]) & set(c.splits["validation"])
    assert P.validation_split(_corpus(runs), 0).splits == {"train": [r.run_id for r in runs]}
    with pytest.raises(ValueError, match="n_runs"):
        P.validation_split(_corpus(runs), 10)


def _table(rec, ins, seen=10):
    t = ScoreTable(["a"])
    t.confusion["a"]["a"] = rec
    t.deleted["a"] = seen - rec
    t.inserted["a"] = ins
    return t


def test_choose_operating_point_maximises_accuracy_on_validation():
    # accuracy (recognised - inserted): pen -10 / scale 1 -> 80 - 10 = 70 is the best
    results = {
        (0.0, 1.0): (9, 4),
        (-10.0, 1.0): (8, 1),
        (-20.0, 1.0): (6, 0),
        (0.0, 2.0): (9, 3),
        (-10.0, 2.0): (7, 1),
        (-20.0, 2.0): (6, 1),
    }
    calls = []

    def evaluate(pen, sc):
        calls.append((pen, sc))
        return _table(*results[(pen, sc)])

    point, rows = R.choose_operating_point(evaluate, {"entry_penalty": [0, -10, -20], "grammar_scale": [1, 2]})
    assert point == {"entry_penalty": -10.0, "grammar_scale": 1.0}
    assert sorted(calls) == sorted(results) and sum(r["chosen"] for r in rows) == 1
    assert "<- chosen" in R.format_validation(rows)
    point, _ = R.choose_operating_point(
        evaluate, {"entry_penalty": [0, -10, -20], "grammar_scale": [1, 2], "criterion": "recognized"}
    )
    assert point["entry_penalty"] == 0.0 and point["grammar_scale"] == 2.0  # tie 90 %: fewer insertions
    point, _ = R.choose_operating_point(
        evaluate,
        {"entry_penalty": [0, -10, -20], "grammar_scale": [1, 2], "criterion": "recognized", "max_inserted": 30},
    )
    assert point == {"entry_penalty": 0.0, "grammar_scale": 2.0}  # 90 % at 30 % inserted
    point, _ = R.choose_operating_point(
        evaluate,
        {"entry_penalty": [0, -10, -20], "grammar_scale": [1, 2], "criterion": "recognized", "max_inserted": 10},
    )
    assert point == {"entry_penalty": -10.0, "grammar_scale": 1.0}  # 80 % within 10 %
    with pytest.raises(ValueError, match="criterion"):
        R.choose_operating_point(evaluate, {"criterion": "nope"})


def test_mean_std_and_t_interval():
    m, s = R.mean_std([1.0, 2.0, 3.0, float("nan")])
    assert (m, s) == (2.0, 1.0)
    m, lo, hi = R.t_interval([1.0, 2.0, 3.0, 4.0, 5.0])
    half = 2.7764451 * np.std([1, 2, 3, 4, 5], ddof=1) / math.sqrt(5)
    assert m == 3.0 and lo == pytest.approx(3 - half, rel=1e-6) and hi == pytest.approx(3 + half, rel=1e-6)
    assert math.isnan(R.t_interval([2.0])[1])


def test_write_docs_section_replaces_only_its_block(tmp_path):
    p = tmp_path / "doc.md"
    p.write_text("# Title\n\ntext\n")
    write_docs_section(p, "a", "first")
    write_docs_section(p, "b", "other")
    write_docs_section(p, "a", "second\nline")
    t = p.read_text()
    assert t.startswith("# Title\n\ntext\n") and "first" not in t and t.count("<!-- generated:a -->") == 1
    assert t.index("second\nline") < t.index("other")
    with pytest.raises(ValueError, match="key"):
        write_docs_section(p, "bad key", "x")


def test_model_duration_pmf_is_the_convolution_of_state_durations():
    from hmm2torch.training.build import build_emission, build_model

    m = build_model(build_emission(3, 2, 1, "diag", seed=0), 3, topology="left_right", end="exit")
    pmf = R.model_duration_pmf(m, 400)
    assert pmf[:3].sum() == pytest.approx(0.0, abs=1e-12)  # three states: at least three frames
    assert pmf.sum() == pytest.approx(1.0, abs=1e-6)
    means = []
    for j in range(3):
        d = m.duration_pmf(j, 400, prev_state="start" if j == 0 else j - 1).double().numpy()
        means.append((np.arange(401) * d).sum())
    assert (np.arange(401) * pmf).sum() == pytest.approx(sum(means), rel=1e-6)


def test_rolling_min_matches_a_loop():
    from hmm2torch.features import FeaturePipeline, RollingMin

    x = torch.randn(2, 9, 3)
    y = RollingMin(3)(x)
    for t in range(9):
        ref = x[:, max(0, t - 2) : t + 1].min(dim=1).values
        assert torch.equal(y[:, t], ref)
    pipe = FeaturePipeline([{"type": "RollingMin", "window": 2}])
    assert pipe.config()["steps"] == [{"type": "RollingMin", "window": 2}]
    with pytest.raises(ValueError, match="window"):
        RollingMin(0)


def test_seeds_run_writes_rows_tables_and_docs(tmp_path, capsys):
    from hmm2torch.experiments.recognize import run

    cfg = recognize_cfg(
        tmp_path / "out",
        [
            "experiment=rover_8_seeds",
            "corpus.n_train=24",
            "corpus.n_test=4",
            "validation.n_runs=4",
            "validation.folds=null",  # 24 runs are too few for five folds; folds have their own tests
            "em.n_iter=2",
            "em.embedded_iter=0",
            "hmm.n_states=3",
            "seeds=[0,1]",
            "recognition.operating_point.entry_penalty=[0.0,-20.0]",
            "recognition.operating_point.grammar_scale=[1.0]",
            "compare={em.normalization:[second_order,first_order]}",
            "++study.groups.hill=[[big_hill],[small_hill]]",  # new keys of the study's mappings
            "++study.duration_labels.global=[small_hill]",
            f"docs.path={tmp_path / 'doc.md'}",
        ],
    )
    res = run(cfg)
    assert not (tmp_path / "doc.md").exists()  # the job writes only its run folder
    from hmm2torch.experiments.report import apply_reports, find_reports

    apply_reports(find_reports([tmp_path / "out"]), tmp_path)
    out = capsys.readouterr().out
    assert "mean +- std over 2 seeds" in out and "paper" in out and "confusion counts per seed" in out
    with open(tmp_path / "out" / "seeds.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["seed"], r["variant"]) for r in rows] == [
        ("0", "em.normalization=second_order"),
        ("0", "em.normalization=first_order"),
        ("1", "em.normalization=second_order"),
        ("1", "em.normalization=first_order"),
    ]
    for r in rows:  # the per-seed test results are the runs' own summaries
        assert float(r["recognized"]) + float(r["substituted"]) + float(r["deleted"]) == pytest.approx(100.0)
    assert (tmp_path / "out" / "duration_pmf.png").exists()
    doc = (tmp_path / "doc.md").read_text()
    assert "<!-- generated:rover_8_seeds -->" in doc and "mean +- std" in doc
    assert (tmp_path / "img" / "rover_8_seeds_duration.png").exists()
    assert len(res.rows) == 4


def test_duration_variant_settings_and_defaults_unchanged():
    from hmm2torch.sim.indoor import simulate_corpus

    base = simulate_corpus(1, 0, seed=5)
    same = simulate_corpus(1, 0, seed=5, door_width_spread=0.0, t_width_spread=0.0, t_depth=6.0)
    assert np.array_equal(base.runs[0].frames, same.runs[0].frames)  # the default stream is untouched
    assert "door_widths" not in base.runs[0].meta
    var = simulate_corpus(2, 0, seed=5, t_north=[14.0, 15.4], t_depth=3.6, door_width_spread=0.2, t_width_spread=0.3)
    for r in var.runs:
        w = np.array(r.meta["door_widths"])
        assert ((w >= 0.7) & (w <= 1.1)).all() and len(set(w.round(4))) > 1
        assert 1.1 <= r.meta["t_width"] <= 1.7
    fwd = var.runs[0]  # forward pass: the T is on the left
    t_len = [s.end - s.start for s in fwd.tracks["left"] if s.label == "t_left"]
    assert len(t_len) == 1 and 19 <= t_len[0] <= 27  # 1.1-1.7 m opening + the sensors' spread


def _rec(pairing, opposite):
    from hmm2torch.experiments.config import OppositePlacesConfig, PairPlacesConfig, RecognitionConfig

    return RecognitionConfig(
        tracks=["left", "right"],
        grammar="x",
        scored_labels=[],
        pair_places=PairPlacesConfig(**pairing),
        opposite_places=OppositePlacesConfig(**opposite),
    )


def test_place_models_relabel_false_keeps_single_doors_and_pairs_only_in_scoring():
    from hmm2torch.experiments.recognize import place_models

    run = _run([(10, 22, "open_door_left")], [(11, 21, "open_door_right"), (40, 50, "open_door_right")])
    pairing = {
        "tracks": ["left", "right"],
        "labels": ["open_door_left", "open_door_right"],
        "paired": "door_door",
        "min_overlap": 0.5,
    }
    opposite = {
        "tracks": ["left", "right"],
        "background": "corridor",
        "labels": {"left": {"open_door_right": "opposite_door"}, "right": {"open_door_left": "opposite_door"}},
    }
    paired, _, _ = place_models(_corpus([run]), _rec(pairing, opposite))
    assert (
        "door_door" in paired.label_sets["left"] and (paired.runs[0].frame_labels("left")[10:22] == "door_door").all()
    )
    kept, pr, _ = place_models(_corpus([run]), _rec({**pairing, "relabel": False}, opposite))
    assert "door_door" not in kept.label_sets["left"] and pr.min_overlap == 0.5
    assert (kept.runs[0].frame_labels("left")[10:22] == "open_door_left").all()
    assert (kept.runs[0].frame_labels("left")[40:50] == "opposite_door").all()  # opposite places still apply
    # the scoring rule still pairs the facing single doors
    (_, lref, _), (_, rref, _) = P.channel_events(
        [Event("open_door_left", 10, 22)],
        [Event("open_door_right", 11, 21), Event("open_door_right", 40, 50)],
        [],
        [],
        min_overlap=0.5,
    )
    assert lref == [Event("door_door", 10, 22)] and rref[1] == Event("open_door_right", 40, 50)


def test_indoor_per_side_config_sees_only_its_side():
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate

    from hmm2torch.recognition.grammar import parse_grammar
    from hmm2torch.sim.indoor import sonar_sensors
    from hmm2torch.experiments import CONFIG_DIR as conf

    with initialize_config_dir(config_dir=conf, version_base="1.3"):
        cfg = compose("recognize", overrides=["experiment=indoor", "recognition=indoor_per_side"])
    rec = cfg.recognition
    assert rec.opposite_places is None and not rec.pair_places.relabel and list(rec.background) == ["corridor"]
    sensors = sonar_sensors()
    names = [s.name for s in sensors]
    for side, want in (("left", [2, 3, 4, 5, 6]), ("right", [10, 11, 12, 13, 14])):
        pipe = instantiate(rec.track_features[side], _convert_="all")
        out = pipe.steps[0].bind(names, sensors)
        assert sorted(names.index(n) for n in out) == want
        models = [f"{p}_{side}" for p in ("start", "end", "open_door", "t")] + ["corridor"]
        g = parse_grammar(rec.grammar[side], models=models)  # no door_door, no opposite_* model
        assert "door_door" not in rec.grammar[side] and g is not None


def test_validation_fold_partitions_the_training_runs_interleaved():
    runs = [_run([], [], run_id=f"train_{i:03d}") for i in range(10)]
    corpus = _corpus(runs)
    held = []
    for f in range(3):
        c = P.validation_fold(corpus, f, 3)
        assert c.splits["validation"] == [f"train_{i:03d}" for i in range(f, 10, 3)]
        assert sorted(c.splits["train"] + c.splits["validation"]) == corpus.splits["train"]
        held += c.splits["validation"]
    assert sorted(held) == corpus.splits["train"]  # every run held out exactly once
    for fold, folds in ((3, 3), (-1, 3), (0, 1), (0, 11), (0, True)):
        with pytest.raises(ValueError, match="validation.fold"):
            P.validation_fold(corpus, fold, folds)


def test_pool_fold_rows_sums_the_folds_counts_then_chooses():
    grid = {"entry_penalty": [0, -10], "grammar_scale": [1], "criterion": "accuracy"}
    fold_results = [{0.0: (9, 4), -10.0: (8, 1)}, {0.0: (10, 0), -10.0: (7, 0)}]  # (recognised, inserted) of 10
    rows_by_fold = []
    for res in fold_results:
        point, rows = R.choose_operating_point(lambda pen, sc, res=res: _table(*res[pen]), grid)
        rows_by_fold.append(rows)
    assert [next(r["entry_penalty"] for r in rows if r["chosen"]) for rows in rows_by_fold] == [-10.0, 0.0]
    point, pooled = R.pool_fold_rows(rows_by_fold, grid)
    by_pen = {r["entry_penalty"]: r for r in pooled}
    assert by_pen[0.0]["n_seen"] == 20 and by_pen[0.0]["n_recognized"] == 19 and by_pen[0.0]["n_inserted"] == 4
    assert by_pen[0.0]["recognized"] == pytest.approx(95.0) and by_pen[0.0]["score"] == pytest.approx(75.0)
    assert by_pen[-10.0]["score"] == pytest.approx(100.0 * (15 - 1) / 20)
    assert point == {"entry_penalty": 0.0, "grammar_scale": 1.0} and sum(r["chosen"] for r in pooled) == 1
    with pytest.raises(ValueError, match="fold 1"):
        R.pool_fold_rows([rows_by_fold[0], rows_by_fold[1][:1]], grid)
    with pytest.raises(ValueError, match="no folds"):
        R.pool_fold_rows([], grid)


def _tiny_rover_cfg(tmp_path, *extra):
    return recognize_cfg(
        tmp_path / "out",
        [
            "experiment=rover_8",
            "corpus.n_train=30",
            "corpus.n_test=3",
            "validation.folds=5",
            "em.n_iter=2",
            "em.embedded_iter=0",
            "hmm.n_states=3",
            "hmm.n_components=1",
            "logger=none",
            "recognition.operating_point.entry_penalty=[0.0,-20.0]",
            "recognition.operating_point.grammar_scale=[1.0]",
            *extra,
        ],
    )


def test_folds_validate_every_training_run_once_then_train_on_all(tmp_path, capsys):
    import json

    from hmm2torch.experiments.recognize import run

    res = run(_tiny_rover_cfg(tmp_path))
    out = capsys.readouterr().out
    assert "5-fold cross-validation over 30 training runs" in out and "fold 5 of 5" in out
    folds = [json.loads((tmp_path / "out" / "folds" / f"fold_{f}" / "summary.json").read_text()) for f in range(5)]
    held = [r for s in folds for r in s["validation_runs"]]
    assert sorted(held) == sorted(f"train_{i:03d}" for i in range(30))  # each training run held out once
    summary = res.summary
    pooled = summary["validation"]["rows"]
    for k, row in enumerate(pooled):  # the pooled grid is the sum of the folds' grids
        assert row["n_seen"] == sum(s["validation_rows"][k]["n_seen"] for s in folds)
        assert row["n_inserted"] == sum(s["validation_rows"][k]["n_inserted"] for s in folds)
    chosen = next(r for r in pooled if r["chosen"])
    assert summary["entry_penalty"] == chosen["entry_penalty"]  # the test run decodes at the chosen point
    assert summary["n_train_runs"] == 30 and summary["n_test_runs"] == 3  # the final models saw every run
    on_disk = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert on_disk["validation"]["folds"] == 5 and on_disk["rates_percent"] == summary["rates_percent"]


@pytest.fixture(scope="module")
def selection_job(tmp_path_factory):
    """The five-fold selection job of one seed (``validation.only``) and its run folder's parent,
    shared by the tests that read it."""
    from hmm2torch.experiments.recognize import run

    root = tmp_path_factory.mktemp("selection")
    return run(_tiny_rover_cfg(root, "validation.only=true")), root


def test_folds_selection_job_stops_before_the_test_runs(selection_job, tmp_path):
    import json

    from hmm2torch.experiments.recognize import run

    res, root = selection_job
    summary = json.loads((root / "out" / "summary.json").read_text())
    assert "rates_percent" not in summary and len(summary["validation_runs"]) == 30
    assert res.validation_rows == summary["validation_rows"]
    with pytest.raises(ValueError, match="validation.folds"):
        run(_tiny_rover_cfg(tmp_path, "validation.folds=1"))
    with pytest.raises(ValueError, match="operating_point"):
        run(_tiny_rover_cfg(tmp_path, "recognition.operating_point=null"))
    # seed 0's five big left rocks (runs 1, 4, 13, 19, 28) all fall in fold 1 of 3: named, not a grammar error
    with pytest.raises(ValueError, match=r"fold 1 have no \['big_rock_left'\]"):
        run(_tiny_rover_cfg(tmp_path, "validation.folds=3"))


def test_selection_pools_the_folds_of_several_seeds(selection_job, tmp_path):
    import json

    from hmm2torch.experiments.recognize import run

    res = run(_tiny_rover_cfg(tmp_path, "validation.only=true", "validation.seeds=[0,1]"))
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    held = summary["validation_runs"]
    assert len(held) == 60 and sorted(held) == sorted(f"seed_{s}/train_{i:03d}" for s in (0, 1) for i in range(30))
    folds = [
        json.loads((tmp_path / "out" / "folds" / f"seed_{s}" / f"fold_{f}" / "summary.json").read_text())
        for s in (0, 1)
        for f in range(5)
    ]
    for k, row in enumerate(res.validation_rows):  # ten fold jobs, summed
        assert row["n_seen"] == sum(s["validation_rows"][k]["n_seen"] for s in folds)
    one, _ = selection_job  # the same selection job on seed 0 alone
    assert all(a["n_seen"] < b["n_seen"] for a, b in zip(one.validation_rows, res.validation_rows))
    with pytest.raises(ValueError, match="selection jobs only"):
        run(_tiny_rover_cfg(tmp_path, "validation.seeds=[0,1]"))
    with pytest.raises(ValueError, match="distinct integer"):
        run(_tiny_rover_cfg(tmp_path, "validation.only=true", "validation.seeds=[0,0]"))


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["experiment=indoor_dropouts", "seeds=null"], r"^compare: its variants .* run on every seed of `seeds`"),
        (["experiment=rover_8_seeds", "validation.only=true"], r"^seeds: a validation.only selection job runs one"),
        (["experiment=indoor_hybrid", "seeds=[0,1]"], r"^seeds: the hybrid job is one run of one seed"),
        (["experiment=indoor_hybrid", "compare={seed:[0,1]}"], r"^compare: the hybrid job is one run"),
    ],
)
def test_study_keys_the_job_would_not_use_are_refused_before_any_work(tmp_path, overrides, message):
    from hmm2torch.experiments.recognize import run

    cfg = recognize_cfg(tmp_path / "out", overrides)
    with pytest.raises(ValueError, match=message):
        run(cfg)
    assert not (tmp_path / "out").exists()
