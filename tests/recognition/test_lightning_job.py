"""The recognition job (conf/recognize.yaml) trains its place models through Lightning: TensorBoard
read back with EventAccumulator (step = EM iteration, train/ val/ test/ tags, the figures, the
validation grid as curves against the grid index, one HParams session), a checkpoint after every EM iteration per track, and a run
killed in the middle of a track's EM resumed from its checkpoint folder."""

import os
import shutil

import lightning as L
import pytest
import torch

from recognition_helpers import recognize_cfg

N_ITER = 3
PENALTIES = [0.0, -20.0]
TINY = [
    "experiment=indoor",
    "corpus.n_train=5",
    "corpus.n_test=2",
    "validation.n_runs=1",
    f"em.n_iter={N_ITER}",
    "em.embedded_iter=0",
    "recognition.penalty_sweep=[]",
    f"recognition.operating_point.entry_penalty=[{','.join(map(str, PENALTIES))}]",
    "recognition.operating_point.grammar_scale=[1.0]",
]


def _cfg(out, extra=()):
    return recognize_cfg(out, TINY + list(extra))


def _run(out, extra=()):
    from hmm2torch.experiments.recognize import run

    return run(_cfg(out, extra))


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    out = tmp_path_factory.mktemp("full")
    return out, _run(out)


def _ckpts(out, track):
    return sorted(os.listdir(out / "checkpoints" / track))


def _accumulator(path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(path), size_guidance={"scalars": 0, "images": 0, "tensors": 0})
    acc.Reload()
    return acc


def test_tensorboard_tags_steps_figures(full):
    out, res = full
    acc = _accumulator(out / "tensorboard")
    steps = {t: [e.step for e in acc.Scalars(t)] for t in acc.Tags()["scalars"]}
    assert all(t.split("/")[0] in ("train", "val", "test", "validation_grid", "hp_metric") for t in steps), sorted(
        steps
    )
    every_iter = list(range(1, N_ITER + 1))
    for track, models in res.models.items():
        for metric in (
            "train/loglik",
            "train/loglik_per_frame",
            "val/loglik_per_frame",
            "train/safeguards/floored_variances",
        ):
            if metric != "train/safeguards/floored_variances":
                assert steps[f"{metric}/{track}"] == every_iter, metric  # the track's total
            per_model = {t for t in steps if t.startswith(f"{metric}/{track}/")}
            want = {f"{metric}/{track}/{lab}" for lab in models}
            if metric.startswith("val/"):  # labels with validation segments
                assert per_model and per_model <= want, per_model ^ want
            else:
                assert per_model == want, per_model ^ want
            assert all(steps[t] == every_iter for t in per_model), metric
    assert steps["test/recognized"] == [N_ITER]
    images = set(acc.Tags()["images"])
    first_test = res.corpus.split_runs("test")[0].run_id
    assert images == {"test/confusion", f"test/decoded/{first_test}"}
    assert "test/tables/text_summary" in acc.Tags()["tensors"]


def test_validation_grid_as_curves_and_one_session(full):
    from tensorboard.plugins.hparams import plugin_data_pb2

    out, res = full
    assert sorted(p.name for p in (out / "tensorboard").iterdir() if p.is_dir()) == []  # no run per grid point
    acc = _accumulator(out / "tensorboard")
    rows = res.summary["validation"]["rows"]
    grid = {
        t: [(e.step, e.value) for e in acc.Scalars(t)]
        for t in acc.Tags()["scalars"]
        if t.startswith("validation_grid/")
    }
    assert [v for _, v in grid["validation_grid/entry_penalty"]] == [r["entry_penalty"] for r in rows]
    for rate in ("recognized", "inserted", "score"):
        assert [s for s, _ in grid[f"validation_grid/{rate}"]] == list(range(len(rows)))  # step = grid index
        assert [v for _, v in grid[f"validation_grid/{rate}"]] == pytest.approx([r[rate] for r in rows], abs=1e-4)
    chosen = [i for i, v in grid["validation_grid/chosen"] if v == 1.0]
    assert [rows[i]["entry_penalty"] for i in chosen] == [res.summary["entry_penalty"]]
    assert "validation_grid/points/text_summary" in acc.Tags()["tensors"]
    assert [e.step for e in acc.Scalars("test/recognized")] == [N_ITER]  # test/* once
    content = acc.PluginTagToContent("hparams")
    assert set(content) == {"_hparams_/session_start_info", "_hparams_/session_end_info"}  # one session
    hp = plugin_data_pb2.HParamsPluginData.FromString(
        content["_hparams_/session_start_info"]
    ).session_start_info.hparams
    assert hp["recognition.entry_penalty"].number_value == res.summary["entry_penalty"]
    assert hp["em.n_iter"].number_value == N_ITER and hp["hmm.n_states"].number_value == 5
    assert acc.Scalars("hp_metric")[-1].value == pytest.approx(res.table.rates()["recognized"], abs=1e-4)


def test_a_checkpoint_after_every_em_iteration(full):
    out, res = full
    for track in res.models:
        assert _ckpts(out, track) == [f"iter{k:03d}.ckpt" for k in range(1, N_ITER + 1)] + ["last.ckpt"]
        for k in range(1, N_ITER + 1):
            ck = torch.load(out / "checkpoints" / track / f"iter{k:03d}.ckpt", weights_only=False)
            assert ck["global_step"] == k and len(ck["em_history"][0]) == k


class KillAtEpoch(L.Callback):
    """Raises at the start of epoch ``epoch`` (0-based): after ``epoch`` EM iterations."""

    def __init__(self, epoch: int):
        self.epoch = epoch

    def on_train_epoch_start(self, trainer, pl_module):
        if trainer.current_epoch == self.epoch:
            raise RuntimeError(f"killed before EM iteration {self.epoch + 1}")


def test_killed_run_keeps_its_checkpoints_and_resumes(full, tmp_path, monkeypatch):
    import hmm2torch.experiments.recognize.train as E

    ref_out, ref = full
    tracks = list(ref.models)
    killed = tmp_path / "killed"
    original = E.track_callbacks

    def dying(node, out_dir, track):  # the second track dies after 2 of its EM iterations
        extra = [KillAtEpoch(2)] if track == tracks[1] else []
        return original(node, out_dir, track) + extra

    monkeypatch.setattr(E, "track_callbacks", dying)
    with pytest.raises(RuntimeError, match="killed before EM iteration 3"):
        _run(killed)
    monkeypatch.setattr(E, "track_callbacks", original)
    assert _ckpts(killed, tracks[0]) == ["iter001.ckpt", "iter002.ckpt", "iter003.ckpt", "last.ckpt"]
    assert _ckpts(killed, tracks[1]) == ["iter001.ckpt", "iter002.ckpt", "last.ckpt"]
    assert not (killed / "checkpoint.pt").exists()  # the job never got there
    # a kill between writing iter002.ckpt and last.ckpt leaves an older last.ckpt: the later wins
    right = killed / "checkpoints" / tracks[1]
    shutil.copy(right / "iter001.ckpt", right / "last.ckpt")
    assert E.resume_checkpoint(_cfg(tmp_path, [f"ckpt_path={killed}"]).ckpt_path, tracks[1]) == str(
        right / "iter002.ckpt"
    )

    resumed_out = tmp_path / "resumed"
    res = _run(resumed_out, [f"ckpt_path={killed}"])
    # the first track restored complete (its last.ckpt written again), the second ran iteration 3
    assert _ckpts(resumed_out, tracks[0]) == ["last.ckpt"]
    assert _ckpts(resumed_out, tracks[1]) == ["iter003.ckpt", "last.ckpt"]
    last = torch.load(resumed_out / "checkpoints" / tracks[1] / "last.ckpt", weights_only=False)
    assert [h["iteration"] for h in last["em_history"][0]] == [1, 2, 3]
    for track in tracks:
        for lab, model in res.models[track].items():
            ref_state = ref.models[track][lab].state_dict()
            for k, v in model.state_dict().items():
                torch.testing.assert_close(v, ref_state[k], rtol=1e-9, atol=1e-9, msg=f"{track}/{lab}/{k}")
    assert res.table.totals == ref.table.totals
    steps = {
        t: [e.step for e in _accumulator(resumed_out / "tensorboard").Scalars(t)]
        for t in ("train/loglik/" + tracks[1],)
    }
    assert steps == {"train/loglik/" + tracks[1]: [3]}  # the resumed iteration only


def test_resume_refuses_a_missing_checkpoint_before_any_work(tmp_path):
    with pytest.raises(ValueError, match="ckpt_path: .* is neither a folder"):
        _run(tmp_path / "a", [f"ckpt_path={tmp_path / 'nowhere'}"])
    with pytest.raises(ValueError, match="ckpt_path.left: no checkpoint file"):
        _run(tmp_path / "b", [f"ckpt_path={{left: {tmp_path / 'x.ckpt'}}}"])
    assert not (tmp_path / "a" / "checkpoints").exists()


def test_csv_logger_and_early_stopping_from_the_groups(tmp_path):
    # the callbacks / logger groups of scripts/train.py select the recognition job's too
    res = _run(
        tmp_path,
        [
            "logger=csv",
            "callbacks=early_stopping",
            "callbacks.durations=null",
            "callbacks.early_stopping.min_delta=100.0",
            "callbacks.early_stopping.patience=1",
        ],
    )
    for track in res.models:  # a gain of 100 nats per frame never comes: 2 iterations
        assert _ckpts(tmp_path, track) == ["iter001.ckpt", "iter002.ckpt", "last.ckpt"]
    assert not (tmp_path / "tensorboard").exists()
    import csv

    with open(next((tmp_path / "csv").rglob("metrics.csv"))) as f:
        rows = list(csv.DictReader(f))
    steps = sorted({int(r["step"]) for r in rows if r.get("train/loglik/left")})
    assert steps == [1, 2]


def test_embedded_passes_train_under_lightning_with_their_own_checkpoints(tmp_path):
    res = _run(tmp_path, ["em.embedded_iter=2", "callbacks=early_stopping", "callbacks.durations=null"])
    acc = _accumulator(tmp_path / "tensorboard")
    for track in res.models:
        assert _ckpts(tmp_path, f"{track}/embedded") == ["iter001.ckpt", "iter002.ckpt", "last.ckpt"]
        # the passes come after the track's EM iterations on the same step axis
        assert [e.step for e in acc.Scalars(f"train/embedded/loglik/{track}")] == [N_ITER + 1, N_ITER + 2]
        ck = torch.load(tmp_path / "checkpoints" / track / "embedded" / "last.ckpt", weights_only=False)
        assert len(ck["embedded_log_likelihoods"]) == 2
