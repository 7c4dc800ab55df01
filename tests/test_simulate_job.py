"""``hmm2-simulate`` on an existing folder: the same corpus is reused (nothing rewritten), another
one is refused by name unless ``overwrite=true``."""

from __future__ import annotations

import os

import pytest
from hydra import compose, initialize_config_dir

from hmm2torch.experiments import CONFIG_DIR
from hmm2torch.experiments.simulate import run


def _cfg(out_dir, *overrides):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        return compose("simulate", overrides=["corpus.n_train=2", "corpus.n_test=1", f"out_dir={out_dir}", *overrides])


def _stat(folder):
    return {
        os.path.relpath(os.path.join(d, f), folder): (
            os.stat(os.path.join(d, f)).st_mtime_ns,
            open(os.path.join(d, f), "rb").read(),
        )
        for d, _, files in os.walk(folder)
        for f in files
    }


def test_rerun_reuses_an_identical_corpus_and_refuses_a_different_one(tmp_path, capsys):
    out = tmp_path / "indoor"
    run(_cfg(out))
    before = _stat(out)
    assert before
    run(_cfg(out))  # the same command again: reused, not rewritten
    assert "reused" in capsys.readouterr().out
    assert _stat(out) == before
    with pytest.raises(SystemExit, match=r"out_dir=.*holds a different corpus .*differs.*overwrite=true"):
        run(_cfg(out, "corpus.seed=7"))
    assert _stat(out) == before
    assert sorted(os.listdir(tmp_path)) == ["indoor"]  # no temporary left beside it
    run(_cfg(out, "corpus.seed=7", "overwrite=true"))
    assert {k: v[1] for k, v in _stat(out).items()} != {k: v[1] for k, v in before.items()}
