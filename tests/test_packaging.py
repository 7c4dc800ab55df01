"""The wheel is what a user installs: it carries the Hydra config root and the console scripts,
and a command run from the wheel alone (no repository on sys.path) finds its configs and writes
below ``outputs/`` of the current directory."""

from __future__ import annotations

import importlib
import os
import stat
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
COMMANDS = {
    "hmm2-train": "train",
    "hmm2-recognize": "recognize",
    "hmm2-simulate": "simulate",
    "hmm2-export": "export",
    "hmm2-detect": "detect",
}

TOOLS = {
    "hmm2-demo": "demo:main",
    "hmm2-inspect": "inspect:console",
    "hmm2-plot": "inspect:plot_console",
    "hmm2-tb-tags": "tb_tags:console",
}


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    build = tmp_path_factory.mktemp("build")  # keep build/ out of the repository
    r = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", str(out), str(ROOT)],
        capture_output=True,
        text=True,
        timeout=300,
        env=dict(os.environ, TMPDIR=str(build)),
    )
    assert r.returncode == 0, r.stderr[-3000:]
    (whl,) = out.glob("hmm2torch-*.whl")
    return whl


def test_wheel_ships_every_config_the_console_scripts_and_the_licence(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    repo_configs = {f"hmm2torch/conf/{p.relative_to(ROOT / 'conf')}" for p in (ROOT / "conf").rglob("*.yaml")}
    assert repo_configs and repo_configs <= names, sorted(repo_configs - names)[:5]
    info = next(n for n in names if n.endswith(".dist-info/entry_points.txt"))
    entry_points = zipfile.ZipFile(wheel).read(info).decode()
    for command, function in {**COMMANDS, "hmm2-report": "report"}.items():
        assert f"{command} = hmm2torch.experiments.cli:{function}" in entry_points
    for command, target in TOOLS.items():  # the tools are commands too, not only scripts/
        assert f"{command} = hmm2torch.experiments.{target}" in entry_points
        module = importlib.import_module(f"hmm2torch.experiments.{target.split(':')[0]}")
        assert callable(getattr(module, target.split(":")[1]))
    meta = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
    assert "License-Expression: MIT" in meta
    assert not any(n.startswith(("scripts/", "tests/", "conf/")) for n in names)


def test_a_command_from_the_wheel_alone_writes_below_outputs_of_the_cwd(wheel, tmp_path):
    site = tmp_path / "site"
    r = subprocess.run(
        [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(site), str(wheel)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    work = tmp_path / "work"
    work.mkdir()
    code = (
        "import sys, hmm2torch; assert hmm2torch.__file__.startswith(sys.argv[1]), hmm2torch.__file__; "
        "sys.argv = ['hmm2-simulate', 'corpus.n_train=2', 'corpus.n_test=1']; "
        "from hmm2torch.experiments.cli import simulate; simulate()"
    )
    r = subprocess.run(
        [sys.executable, "-c", code, str(site)],
        cwd=work,
        capture_output=True,
        text=True,
        timeout=300,
        env=dict(os.environ, PYTHONPATH=str(site)),
    )
    assert r.returncode == 0, r.stderr[-3000:]
    corpus = work / "outputs" / "corpora" / "indoor"
    written = [p for p in corpus.rglob("*") if p.is_file()]
    assert written, r.stdout[-2000:]
    assert {oct(stat.S_IMODE(p.stat().st_mode)) for p in written} == {"0o644"}
    assert sorted(p.name for p in work.iterdir()) == ["outputs"]


def _tree_state(root: Path) -> dict[str, tuple[int, int, int]]:
    """(size, mtime_ns, mode) of every file and folder below ``root``."""
    return {
        str(p.relative_to(root)): (p.stat().st_size if p.is_file() else 0, p.stat().st_mtime_ns, p.stat().st_mode)
        for p in [root, *root.rglob("*")]
    }


def _git_status() -> str:
    r = subprocess.run(["git", "status", "--porcelain", "--ignored"], cwd=ROOT, capture_output=True, text=True)
    return r.stdout if r.returncode == 0 else ""


@pytest.mark.slow  # the install's numba kernels compile from cold (minutes on a loaded machine)
def test_a_job_from_a_read_only_install_writes_only_its_run_folder(wheel, tmp_path):
    """The recognition job run from a wheel installed read-only (pip --target, chmod -R a-w):
    it writes below outputs/ of the current directory only, the install and the source tree
    (docs/ included) are unchanged; hmm2-report then writes the docs section from the run folder."""
    site = tmp_path / "site"
    r = subprocess.run(
        [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(site), str(wheel)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    work = tmp_path / "work"
    work.mkdir()
    subprocess.run(["chmod", "-R", "a-w", str(site)], check=True)
    before_site, before_src = _tree_state(site), _git_status()
    docs = (ROOT / "docs" / "recognition.md").read_bytes()
    env = dict(os.environ, PYTHONPATH=str(site), PYTHONDONTWRITEBYTECODE="1", NUMBA_CACHE_DIR=str(tmp_path / "numba"))
    code = (
        "import sys, hmm2torch; assert hmm2torch.__file__.startswith(sys.argv[1]), hmm2torch.__file__; "
        "sys.argv = ['hmm2-recognize', 'experiment=indoor', 'corpus.n_train=4', 'corpus.n_test=1', "
        "'validation.n_runs=1', 'em.n_iter=1', 'em.embedded_iter=0', 'hmm.n_states=3', "
        "'recognition.operating_point.entry_penalty=[0.0]', 'recognition.operating_point.grammar_scale=[1.0]', "
        "'hydra.run.dir=outputs/run']; "
        "from hmm2torch.experiments.cli import recognize; recognize()"
    )
    try:
        r = subprocess.run(
            [sys.executable, "-c", code, str(site)], cwd=work, capture_output=True, text=True, timeout=2400, env=env
        )
        assert r.returncode == 0, r.stderr[-3000:]
        assert _tree_state(site) == before_site  # the install is unchanged
        assert _git_status() == before_src and (ROOT / "docs" / "recognition.md").read_bytes() == docs
        assert sorted(p.name for p in work.iterdir()) == ["outputs"]
        run_dir = work / "outputs" / "run"
        assert (run_dir / "summary.json").is_file() and (run_dir / "report.json").is_file()
        code = "import sys; from hmm2torch.experiments.report import main; sys.exit(main(sys.argv[1:]))"
        r = subprocess.run(
            [sys.executable, "-c", code, str(run_dir), "--root", str(work)],
            cwd=work,
            capture_output=True,
            text=True,
            timeout=300,
            env=env,
        )
        assert r.returncode == 0, r.stderr[-3000:]
        written = (work / "docs" / "recognition.md").read_text()
        assert "<!-- generated:indoor -->" in written and "ours indoor" in written
    finally:
        subprocess.run(["chmod", "-R", "u+w", str(site)], check=True)


def test_every_console_script_is_installed():
    missing = [c for c in sorted(COMMANDS) if not (Path(sys.executable).parent / c).exists()]
    assert not missing, f"{missing} missing: reinstall the project (make venv) after changing [project.scripts]"


# One command's executable answers --help in the default suite; the other four run the same
# generated wrapper (slow), and every command's help text is checked in-process by
# tests/test_job_help.py.
@pytest.mark.parametrize(
    "command", [c if c == "hmm2-simulate" else pytest.param(c, marks=pytest.mark.slow) for c in sorted(COMMANDS)]
)
def test_console_scripts_are_installed_and_answer_help(command, tmp_path):
    exe = Path(sys.executable).parent / command
    if not exe.exists():
        pytest.fail(f"{exe} missing: reinstall the project (make venv) after changing [project.scripts]")
    r = subprocess.run([str(exe), "--help"], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "== Config ==" in r.stdout
    assert not (tmp_path / "outputs").exists()
