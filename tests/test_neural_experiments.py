"""One tiny-config smoke run of each hybrid experiment (writing into tmp_path)."""

import json
import os

import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from hmm2torch.experiments import CONFIG_DIR

CONF = CONFIG_DIR
TINY = [
    "hybrid.n_rounds=1",
    "hybrid.train.max_epochs=2",
    "hybrid.train.patience=1",
    "hybrid.forest_trees=5",
    "hybrid.penalty_grid=[0.0]",
    "hybrid.alpha_grid=[1.0]",
    "hybrid.transition_iter=1",
    "hybrid.emission.hidden=8",
    "em.n_iter=1",
]


def _write_wall_following(path, T=240, seed=0):
    rng = np.random.default_rng(seed)
    labels = ["Move-Forward", "Sharp-Right-Turn", "Slight-Right-Turn", "Slight-Left-Turn"]
    rows, t, k = [], 0, 0
    while t < T:
        L = int(rng.integers(3, 12))
        for _ in range(min(L, T - t)):
            rows.append([f"{v:.3f}" for v in rng.uniform(0.4, 5.0, 24) + k] + [labels[k % 4]])
        t, k = t + L, k + 1
    with open(path, "w") as f:
        f.write(",".join([f"S{i}" for i in range(1, 25)] + ["OUTPUT"]) + "\n")
        for r in rows:
            f.write(",".join(r) + "\n")


@pytest.mark.parametrize(
    "exp, extra",
    [
        (
            "wall_following_hybrid",
            [
                "hybrid.emission.n_bins=2",
                "hybrid.decoder_grid=[viterbi,posterior]",
                "hybrid.point_criterion=frames",
                "hybrid.scale_grid=[1.0,4.0]",
                "hybrid.expert_weight_grid=[0.0,1.0]",
                "hybrid.sequence={objective: mmi, n_epochs: 2, lr: 1.0e-4, chunk_frames: 60, boost: 0.5, frame_weight: 1.0,"
                " patience: 1}",
            ],
        ),
        ("indoor_hybrid", ["corpus.n_train=5", "corpus.n_test=2"]),
        ("rover_8_hybrid", ["corpus.n_train=8", "corpus.n_test=3"]),
    ],
)
def test_hybrid_experiment_smoke(tmp_path, capsys, exp, extra):
    from omegaconf import OmegaConf, open_dict
    from hmm2torch.experiments.hybrid import run_hybrid as run

    over = [f"experiment={exp}"] + TINY + extra
    if exp == "wall_following_hybrid":
        csv = tmp_path / "wf.csv"
        _write_wall_following(csv)
        over.append(f"corpus.path={csv}")
    with initialize_config_dir(config_dir=os.path.abspath(CONF), version_base="1.3"):
        cfg = compose("recognize", overrides=over)
    with open_dict(cfg):
        cfg.output_dir = str(tmp_path)
    OmegaConf.resolve(cfg)
    res = run(cfg)
    out = capsys.readouterr().out
    systems = [r["system"] for r in res.rows]
    assert systems == ["gaussian", "random_forest", "forest_hmm2", "hybrid"]
    for s in systems:
        assert s in out
    for r in res.rows:
        assert 0.0 <= r["frame_accuracy"] <= 100.0 and r["n_seen"] > 0
    summ = json.loads((tmp_path / "summary.json").read_text())
    assert summ["rows"][3]["system"] == "hybrid" and summ["checkpoints"]
    if exp == "wall_following_hybrid":  # sequence training validated on the validation split
        for hist in summ["training"].values():
            seq = hist["sequence"]
            assert seq and all("val_objective_per_frame" in h and h["best_epoch"] < len(seq) for h in seq)
        for sweep in summ["validation_sweeps"].values():  # both decoders swept, the best frame row chosen
            assert 0.0 <= sweep["random_forest_features"]["frame_accuracy"] <= 1.0
            for system in ("hybrid", "forest_hmm2"):
                rows = sweep[system]
                assert {r["decoder"] for r in rows} == {"viterbi", "posterior"}
                best = max(r["frame_accuracy"] for r in rows)
                chosen = sweep["chosen"][system]
                assert {r["scale"] for r in rows} == {1.0, 4.0}
                assert any(
                    r["frame_accuracy"] == best and r["decoder"] == chosen["decoder"] and r["scale"] == chosen["scale"]
                    for r in rows
                    if r["entry_penalty"] == chosen["entry_penalty"]
                    and r["alpha"] == chosen["alpha"]
                    and r.get("expert_weight", 0.0) == chosen.get("expert_weight", 0.0)
                )
            assert {r["expert_weight"] for r in sweep["hybrid"]} == {0.0, 1.0}
            weight = sweep["chosen"]["hybrid"]["expert_weight"]
            from hmm2torch.recognition.hybrid import load_hybrid

            for p in summ["checkpoints"].values():  # the network alone: refused when the forest was in the product
                if weight > 0:
                    with pytest.raises(ValueError, match="expert_weight"):
                        load_hybrid(p)
                hm, _ = load_hybrid(p, network_only=True)
                assert hm.shared.scale == sweep["chosen"]["hybrid"]["scale"]
    for p in summ["checkpoints"].values():
        assert os.path.exists(p)
    assert (tmp_path / "tb").exists()


def test_validation_corpus_holds_out_the_end_of_the_training_part(tmp_path):
    from hmm2torch.experiments.recognize import wall_following_corpus
    from hmm2torch.experiments.hybrid import validation_corpus

    csv = tmp_path / "wf.csv"
    _write_wall_following(csv, T=400)
    full = wall_following_corpus(str(csv), train_fraction=0.6)
    train = full.split_runs("train")[0]
    val = validation_corpus(path=str(csv), train_fraction=0.6, validation_fraction=0.25)
    fit, held = val.split_runs("train")[0], val.split_runs("test")[0]
    # the two parts tile the source's training part; its test part is not in the corpus
    assert fit.n_frames + held.n_frames == train.n_frames
    assert abs(held.n_frames - 0.25 * train.n_frames) <= 12  # snapped to a command boundary
    assert np.array_equal(np.concatenate([fit.frames, held.frames]), train.frames)
    assert held.tracks["command"][0].start == 0 and held.tracks["command"][-1].end == held.n_frames
    test_frames = {tuple(r) for r in full.split_runs("test")[0].frames}
    assert not any(tuple(r) in test_frames for r in np.concatenate([fit.frames, held.frames]))
    with pytest.raises(ValueError, match="validation_fraction"):
        validation_corpus(path=str(csv), validation_fraction=1.0)
    with pytest.raises(ValueError, match="source"):
        validation_corpus(source="hmm2torch.nowhere.corpus", path=str(csv))


def test_select_experiment_composes_on_the_validation_corpus():
    with initialize_config_dir(config_dir=os.path.abspath(CONF), version_base="1.3"):
        cfg = compose("recognize", overrides=["experiment=wall_following_hybrid_select"])
        final = compose("recognize", overrides=["experiment=wall_following_hybrid"])
    assert cfg.corpus._target_ == "hmm2torch.experiments.hybrid.validation_corpus"
    assert cfg.corpus.source == final.corpus._target_
    assert cfg.corpus.train_fraction == final.corpus.train_fraction == 0.6
    assert cfg.hybrid == final.hybrid and cfg.features == final.features  # the same system, selected


def test_selection_table_ranks_jobs_by_frame_accuracy_then_rec_minus_ins(tmp_path, capsys):
    import importlib.util
    import sys

    spec = importlib.util.spec_from_file_location(
        "hybrid_selection_table", os.path.join(os.path.dirname(__file__), "..", "scripts", "hybrid_selection_table.py")
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    jobs = {"0_a": (95.0, 90.0, 1.0), "1_b": (96.0, 80.0, 9.0), "2_c": (96.0, 85.0, 2.0)}
    for name, (fa, rec, ins) in jobs.items():
        d = tmp_path / name
        (d / ".hydra").mkdir(parents=True)
        (d / ".hydra" / "overrides.yaml").write_text(f"- experiment=x\n- hybrid.tag={name}\n")
        rows = [
            {
                "system": "gaussian",
                "frame_accuracy": 60.0,
                "recognized": 30.0,
                "substituted": 0.0,
                "deleted": 70.0,
                "inserted": 3.0,
            },
            {
                "system": "hybrid",
                "frame_accuracy": fa,
                "recognized": rec,
                "substituted": 0.0,
                "deleted": 100.0 - rec,
                "inserted": ins,
            },
        ]
        (d / "summary.json").write_text(json.dumps({"rows": rows}))
    ranked = mod.ranked(mod.job_rows(tmp_path))
    assert [r["job"] for r in ranked] == ["2_c", "1_b", "0_a"]
    assert ranked[0]["overrides"] == "hybrid.tag=2_c" and ranked[0]["references"] == {"gaussian": 60.0}
    sys.argv = ["hybrid_selection_table.py", str(tmp_path)]
    mod.main()
    out = capsys.readouterr().out
    assert out.index("hybrid.tag=2_c") < out.index("hybrid.tag=0_a") and "gaussian 60.00" in out
    with pytest.raises(ValueError, match="no 'forest' row"):
        mod.job_rows(tmp_path, "forest")


def test_wall_following_encoding_decoder_and_seed_round_trip_through_composition():
    from hmm2torch.experiments.config import to_recognize_config
    from hmm2torch.experiments.hybrid import _build_network_emission

    with initialize_config_dir(config_dir=os.path.abspath(CONF), version_base="1.3"):
        cfg = compose("recognize", overrides=["experiment=wall_following_hybrid", "seed=3", "output_dir=."])
        plain = compose("recognize", overrides=["experiment=indoor_hybrid", "output_dir=."])
        other = compose(
            "recognize",
            overrides=[
                "experiment=wall_following_hybrid",
                "hybrid.emission.bins=quantile",
                "hybrid.emission.encoding=ple",
                "hybrid.decoder_grid=[posterior]",
                "output_dir=.",
            ],
        )
    em = _build_network_emission(to_recognize_config(other).hybrid, 4, 24)
    assert em.bins == "quantile" and em.to_config()["encoding"] == "ple"
    assert cfg.hybrid.emission.seed == 3  # the network's draw follows the run's seed
    typed = to_recognize_config(cfg).hybrid
    em = _build_network_emission(typed, 4, 24)
    assert (em.bins, em.encoding) == ("tree", "steps") and em.to_config()["encoding"] == "steps"
    assert list(typed.decoder_grid) == ["viterbi", "posterior"] and typed.point_criterion == "frames"
    assert typed.sequence.objective == "mmi" and typed.sequence.boost == 0.5
    assert list(to_recognize_config(other).hybrid.decoder_grid) == ["posterior"]
    typed_plain = to_recognize_config(plain).hybrid  # the dataclass defaults: today's decoding
    assert list(typed_plain.decoder_grid) == ["viterbi"] and typed_plain.point_criterion == "segments"
    assert plain.hybrid.emission.bins == "quantile"  # the emission group's default


def test_best_point_row_criteria_and_bad_grids():
    from hmm2torch.experiments.hybrid import best_point_row

    rows = [
        {"decoder": "viterbi", "frame_accuracy": 0.90, "recognized": 80.0, "inserted": 2.0},
        {"decoder": "posterior", "frame_accuracy": 0.95, "recognized": 82.0, "inserted": 10.0},
        {"decoder": "posterior", "frame_accuracy": 0.95, "recognized": 85.0, "inserted": 10.0},
        {"decoder": "viterbi", "frame_accuracy": 0.92, "recognized": 78.0, "inserted": 0.0},
    ]
    assert best_point_row(rows, "segments") == rows[3]  # recognised - inserted, then frame accuracy
    assert best_point_row(rows, "frames") == rows[2]  # frame accuracy, then recognised - inserted
    with pytest.raises(ValueError, match="point_criterion"):
        best_point_row(rows, "words")


def test_choose_hybrid_point_refuses_unknown_decoders_and_rules():
    from types import SimpleNamespace

    from hmm2torch.experiments.hybrid import choose_expert_point, choose_hybrid_point

    def cfg(**hybrid):
        base = {
            "point_criterion": "segments",
            "decoder_grid": ["viterbi"],
            "alpha_grid": [1.0],
            "penalty_grid": [0.0],
            "scale_grid": [1.0],
        }
        return SimpleNamespace(
            hybrid=SimpleNamespace(**{**base, **hybrid}), recognition=SimpleNamespace(grammar_scale=1.0)
        )

    with pytest.raises(ValueError, match="decoder_grid"):
        choose_hybrid_point(cfg(decoder_grid=["viterbi", "mpm"]), None, None, [], "t")
    with pytest.raises(ValueError, match="decoder_grid"):
        choose_hybrid_point(cfg(decoder_grid=[]), None, None, [], "t")
    with pytest.raises(ValueError, match="point_criterion"):
        choose_hybrid_point(cfg(point_criterion="words"), None, None, [], "t")
    for bad in ([], [0.0], [float("inf")]):
        with pytest.raises(ValueError, match="scale_grid"):
            choose_hybrid_point(cfg(scale_grid=bad), None, None, [], "t")
    bad_weights = cfg(expert_weight_grid=[-1.0])
    with pytest.raises(ValueError, match="expert_weight_grid"):
        choose_expert_point(bad_weights, None, None, [], "t", None)


@pytest.mark.parametrize(
    "refit, refit_from, scale", [(True, "trained", 1.0), (True, "scratch", 2.0), (False, "trained", 1.0)]
)
def test_wall_following_refit_trains_every_system_on_the_same_part(tmp_path, refit, refit_from, scale):
    """With hybrid.refit every system's test model trains on the whole training part (the
    per-frame forest too), without it on the fit part. A scratch refit builds a new network
    there: its input statistics are those of all training frames (the job's Normalize makes the
    raw features' mean 0 there) and it trains the chosen number of epochs (times
    hybrid.refit_epochs_scale); the default refit keeps the fit part's statistics."""
    import torch
    from omegaconf import OmegaConf, open_dict
    from hmm2torch.experiments.hybrid import run_hybrid as run
    from hmm2torch.experiments.recognize import wall_following_corpus

    csv = tmp_path / "wf.csv"
    _write_wall_following(csv)
    over = ["experiment=wall_following_hybrid", *TINY, "hybrid.emission.n_bins=2", f"corpus.path={csv}"]
    over += ["hybrid.sequence=null", f"hybrid.refit={refit}", f"hybrid.refit_from={refit_from}"]
    over.append(f"hybrid.refit_epochs_scale={scale}")
    with initialize_config_dir(config_dir=os.path.abspath(CONF), version_base="1.3"):
        cfg = compose("recognize", overrides=over)
    with open_dict(cfg):
        cfg.output_dir = str(tmp_path)
    OmegaConf.resolve(cfg)
    run(cfg)
    summ = json.loads((tmp_path / "summary.json").read_text())
    hist, ckpt = next(iter(summ["training"].values())), next(iter(summ["checkpoints"].values()))
    sweep = next(iter(summ["validation_sweeps"].values()))
    whole = wall_following_corpus(str(csv), train_fraction=0.6).split_runs("train")[0].n_frames
    assert sweep["random_forest_train_frames"] == (whole if refit else round(0.8 * whole))
    chosen = max(r["best_epoch"] for r in hist["frame_rounds"]) + 1
    assert [r["epochs_run"] for r in hist["refit_rounds"]] == ([round(scale * chosen)] if refit else [])
    mean = torch.load(ckpt, weights_only=True)["emission"]["state_dict"]["input_mean"][:24]
    whole_part = bool(mean.abs().max() < 1e-5)
    assert whole_part == (refit and refit_from == "scratch")


def test_hybrid_refit_and_schedule_refuse_bad_values(tmp_path):
    import torch
    from omegaconf import OmegaConf, open_dict
    from hmm2torch.experiments.hybrid import run_hybrid as run
    from hmm2torch.neural import build_neural_emission
    from hmm2torch.training.hybrid import train_frames

    em = build_neural_emission(2, 3, hidden=4)
    with pytest.raises(ValueError, match="schedule_epochs"):
        train_frames(em, [torch.randn(20, 3)], [torch.zeros(20, dtype=torch.long)], max_epochs=3, schedule_epochs=2)
    with pytest.raises(ValueError, match="label_smoothing"):
        train_frames(em, [torch.randn(20, 3)], [torch.zeros(20, dtype=torch.long)], max_epochs=1, label_smoothing=1.0)
    csv = tmp_path / "wf.csv"
    _write_wall_following(csv)
    for bad, key in (("hybrid.refit_from=fresh", "hybrid.refit_from"), ("hybrid.refit_epochs_scale=0", "scale")):
        over = ["experiment=wall_following_hybrid", *TINY, f"corpus.path={csv}", bad]
        with initialize_config_dir(config_dir=os.path.abspath(CONF), version_base="1.3"):
            cfg = compose("recognize", overrides=over)
        with open_dict(cfg):
            cfg.output_dir = str(tmp_path)
        OmegaConf.resolve(cfg)
        with pytest.raises(ValueError, match=key):
            run(cfg)


def test_label_smoothing_caps_the_frame_posteriors_at_its_optimum():
    """Two separable classes: plain cross-entropy drives the posteriors towards 1, smoothing eps
    towards its optimum 1 - eps / 2 (never far above it)."""
    import torch
    from hmm2torch.neural import build_neural_emission
    from hmm2torch.training.hybrid import train_frames

    g = torch.Generator().manual_seed(0)
    y = torch.arange(64) % 2
    x = torch.randn(64, 2, generator=g) * 0.1 + 3.0 * y[:, None].double()
    top = {}
    for eps in (0.0, 0.3):
        em = build_neural_emission(2, 2, hidden=16, seed=0)
        em.fit_normalization(x)
        train_frames(em, [x], [y], max_epochs=60, batch_size=4, chunk=16, lr=0.02, label_smoothing=eps)
        with torch.no_grad():
            post = em.log_posteriors(x).exp()
        assert bool((post.argmax(-1) == y).all())
        top[eps] = float(post.max(-1).values.mean())
    assert top[0.0] > 0.97 and abs(top[0.3] - 0.85) < 0.04
