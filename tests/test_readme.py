"""The README's snippets run as written: the Python ones in a fresh interpreter from an empty
folder; the shell ones line by line in one empty folder, with the ``hmm2-*`` commands of
``[project.scripts]`` on PATH (thin wrappers of their entry points, as an install has them); the
``make`` lines as dry runs (``make -n``: the target exists; running them builds .venv and takes
minutes). The training block is slow."""

from __future__ import annotations

import os
import re
import shlex
import stat
import subprocess
import sys
from pathlib import Path

import pytest
from test_quiet_jobs import NOISE

tomllib = pytest.importorskip("tomllib")  # Python >= 3.11

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
SNIPPETS = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
SHELL = re.findall(r"```bash\n(.*?)```", README.read_text(), flags=re.S)


def test_the_readme_has_python_and_shell_snippets():
    assert SNIPPETS and len(SHELL) >= 3


@pytest.mark.parametrize("index", range(len(SNIPPETS)))
def test_readme_python_snippet_runs(index, tmp_path):
    r = subprocess.run(
        [sys.executable, "-c", SNIPPETS[index]], cwd=tmp_path, capture_output=True, text=True, timeout=600
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # the snippet writes nothing


def _commands(bin_dir: Path) -> None:
    """``bin_dir/<command>`` for every console script: the entry point run by this interpreter."""
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    bin_dir.mkdir()
    for name, target in scripts.items():
        module, func = target.split(":")
        exe = bin_dir / name
        exe.write_text(f"#!{sys.executable}\nimport sys\nfrom {module} import {func}\nsys.exit({func}())\n")
        exe.chmod(exe.stat().st_mode | stat.S_IXUSR)


def _lines(block: str) -> list[str]:
    return [line.split("  #")[0].strip() for line in block.splitlines() if line.strip() and not line.startswith("#")]


def _run_block(block: str, tmp_path: Path) -> dict[str, list[str]]:
    """Run the block's lines; each line's output lines that look like third-party noise
    (:data:`test_quiet_jobs.NOISE`: warnings, Lightning's tips), by line."""
    _commands(tmp_path / "bin")
    work = tmp_path / "work"
    work.mkdir()
    env = dict(os.environ, PYTHONPATH=str(ROOT), PATH=f"{tmp_path / 'bin'}{os.pathsep}{os.environ['PATH']}")
    env.pop("HMM2_OUTPUT_ROOT", None)
    noise = {}
    for line in _lines(block):
        argv = shlex.split(line)
        if argv[0] == "make":
            argv = ["make", "-n", "-C", str(ROOT), *argv[1:]]
        else:
            assert argv[0].startswith("hmm2-"), line  # the README's shell lines use the installed commands
        r = subprocess.run(argv, cwd=work, capture_output=True, text=True, timeout=900, env=env)
        assert r.returncode == 0, (line, r.stdout[-2000:], r.stderr[-3000:])
        noise[line] = [out for out in (r.stdout + r.stderr).splitlines() if NOISE.search(out)]
    return noise


def _block(marker: str) -> str:
    (block,) = [b for b in SHELL if marker in b]
    return block


def test_readme_make_lines_name_real_targets(tmp_path):
    _run_block(_block("make run"), tmp_path)


def test_readme_first_session_runs(tmp_path):
    """The first session's commands, and they are quiet: simulating a corpus and the demo print no
    warning line (the quietness of the training run: tests/test_quiet_jobs.py)."""
    noise = _run_block(_block("hmm2-simulate"), tmp_path)
    quiet = [line for line in noise if line.startswith(("hmm2-simulate", "hmm2-demo"))]
    assert len(quiet) >= 2 and {line: noise[line] for line in quiet} == {line: [] for line in quiet}
    assert (tmp_path / "work" / "corpus" / "manifest.json").exists() or any((tmp_path / "work" / "corpus").iterdir())
    assert (tmp_path / "work" / "run.png").stat().st_size > 0


@pytest.mark.slow
def test_readme_training_block_runs(tmp_path):
    _run_block(_block("hmm2-tb-tags"), tmp_path)
    assert list((tmp_path / "work" / "outputs" / "train" / "multirun").glob("*/*/tensorboard"))


def test_the_readme_sweep_launcher_is_a_main_dependency():
    """``hydra/launcher=local`` (the joblib launcher) works with what ``pip install .`` installs."""
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    assert any(d.startswith("hydra-joblib-launcher") for d in deps)
    assert "hydra-joblib-launcher==" in (ROOT / "constraints.txt").read_text()
    import hydra_plugins.hydra_joblib_launcher.joblib_launcher  # noqa: F401  (the launcher's module imports)
