"""The recognition job with the Student-t emission (``+emission@hmm.emission=robust``) and with
semi-supervised training (``recognition.semi_supervised.labelled_fraction``; the slow job also
with pseudo-labels and a confidence share)."""

from __future__ import annotations

import pytest
from recognition_helpers import recognize_cfg

from hmm2torch.emissions import StudentTMixture
from hmm2torch.experiments.config import to_recognize_config
from hmm2torch.experiments.recognize import run
from hmm2torch.experiments.recognize.cache import Cache
from hmm2torch.experiments.recognize.data import prepare_data
from hmm2torch.experiments.recognize.semi import labelled_data, labelled_run_ids
from hmm2torch.experiments.recognize.train import model_key

BASE = [
    "experiment=indoor",
    "corpus.n_train=8",
    "corpus.n_test=1",
    "validation.n_runs=1",
    "em.n_iter=1",
    "recognition.penalty_sweep=[]",
]


@pytest.mark.slow
def test_robust_emission_and_few_labels_in_the_job(tmp_path):
    cfg = recognize_cfg(
        tmp_path,
        BASE
        + [
            "+emission@hmm.emission=robust",
            "recognition.semi_supervised.labelled_fraction=0.3",
            "recognition.semi_supervised.n_iter=1",
            "recognition.semi_supervised.pseudo_labels=sequence",
            "recognition.semi_supervised.entry_penalty=-40",
            "recognition.semi_supervised.confidence_keep=0.5",
        ],
    )
    res = run(cfg)
    assert res.table.totals["seen"] > 0
    s = res.summary
    assert s["hmm"]["emission"]["_target_"].endswith("build_student_t")
    assert all(isinstance(m.emission, StudentTMixture) for ms in res.models.values() for m in ms.values())
    from hmm2torch.checkpoint import load_checkpoint

    assert load_checkpoint(tmp_path / "checkpoint.pt") is not None  # the Student-t models are saved
    for track in ("left", "right"):
        # one embedded pass on the labelled runs, then one semi-supervised pass on all of them
        assert len(s["embedded_log_lik"][track]) == 2


def test_labelled_runs_cover_every_place_and_change_the_cache_key(tmp_path):
    typed = to_recognize_config(recognize_cfg(tmp_path, BASE + ["recognition.semi_supervised.labelled_fraction=0.1"]))
    data = prepare_data(typed, Cache(None))
    ids = labelled_run_ids(typed, data)
    assert 1 <= len(ids) < len(data.train_runs)
    sub = labelled_data(typed, data)
    assert [r.run_id for r in sub.train_runs] == ids and sub.corpus.splits["train"] == ids
    for t in data.tracks:
        every = {s.label for r in data.train_runs for s in data.features[t].prepared[r.run_id].tracks[t]}
        held = {s.label for r in sub.train_runs for s in data.features[t].prepared[r.run_id].tracks[t]}
        assert held == every
    full = to_recognize_config(recognize_cfg(tmp_path, BASE))
    cache = Cache(None)
    assert model_key(typed, data, "left", cache) != model_key(full, data, "left", cache)
    pseudo = to_recognize_config(
        recognize_cfg(
            tmp_path,
            BASE
            + [
                "recognition.semi_supervised.labelled_fraction=0.1",
                "recognition.semi_supervised.pseudo_labels=sequence",
                "recognition.semi_supervised.unlabelled_weight_end=1.0",
                "recognition.semi_supervised.variance_pool=model",
            ],
        )
    )
    ss = pseudo.recognition.semi_supervised
    assert ss.pseudo_labels == "sequence" and ss.unlabelled_weight_end == 1.0 and ss.variance_pool == "model"
    assert model_key(pseudo, data, "left", cache) != model_key(typed, data, "left", cache)


def test_tied_means_in_the_job_config_change_the_cache_key_and_bad_names_are_refused(tmp_path):
    from hmm2torch.experiments.recognize.semi import semi_supervised_passes
    from hmm2torch.training.semi_supervised import TiedMeans

    few = BASE + ["recognition.semi_supervised.labelled_fraction=0.1"]
    plain = to_recognize_config(recognize_cfg(tmp_path, few))
    data = prepare_data(plain, Cache(None))
    labels = sorted({s.label for r in data.train_runs for s in data.features["left"].prepared[r.run_id].tracks["left"]})
    names = data.features["left"].pipeline.output_names

    def with_tie(models, features):
        tie = f"recognition.semi_supervised.tie_means=[{{models:[{','.join(models)}],features:[{','.join(features)}]}}]"
        return to_recognize_config(recognize_cfg(tmp_path, few + [tie]))

    tied = with_tie(labels[:2], names[:1])
    (group,) = tied.recognition.semi_supervised.tie_means
    assert isinstance(group, TiedMeans) and group.models == labels[:2] and group.features == names[:1]
    cache = Cache(None)
    assert model_key(tied, data, "left", cache) != model_key(plain, data, "left", cache)
    models = {name: None for name in labels}  # the names are checked before any pass
    with pytest.raises(ValueError, match=r"tie_means\[0\].features"):
        semi_supervised_passes(with_tie(labels[:2], ["no_such_feature"]), data, "left", models, None)
    with pytest.raises(ValueError, match=r"tie_means\[0\].models"):
        semi_supervised_passes(with_tie([labels[0], "no_such_place"], names[:1]), data, "left", models, None)
