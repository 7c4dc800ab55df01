"""``hmm2-report RUN...``: the generated sections of ``docs/`` from run folders. A recognition
run with ``docs.section`` (or a selection job with ``docs.select_section``) leaves its fragment
in ``<run>/report.json``; this command writes each fragment into its markdown file, between
``<!-- generated:KEY -->`` and ``<!-- end generated:KEY -->`` (a section), or as the row of its
job in that section's table. Paths in the fragments are relative to ``--root`` (the current
directory). ``--latest OUTPUTS`` takes, for each section (and each row), the newest fragment below
``OUTPUTS`` (``make docs``).

    hmm2-report outputs/recognize/indoor/2026-01-01_12-00-00
    hmm2-report outputs/recognize/multirun/2026-01-01_12-00-00     # every job of a multirun
    hmm2-report --latest outputs
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from ..io_utils import atomic_write_text
from .recognize.report import REPORT_FILE

__all__ = ["write_docs_section", "upsert_docs_row", "find_reports", "apply_fragment", "apply_reports", "main"]


def write_docs_section(path: str | Path, key: str, body: str) -> Path:
    """Replace (or append) the generated section ``key`` of a markdown file: the text between
    ``<!-- generated:key -->`` and ``<!-- end generated:key -->``. Returns the path."""
    if not re.fullmatch(r"[A-Za-z0-9_.\-]+", key):
        raise ValueError(f"docs section key: letters, digits, '_-.' only, got {key!r}")
    p = Path(path)
    text = p.read_text() if p.exists() else ""
    begin, end = f"<!-- generated:{key} -->", f"<!-- end generated:{key} -->"
    block = f"{begin}\n{body.rstrip()}\n{end}"
    if begin in text and end in text:
        a, b = text.index(begin), text.index(end) + len(end)
        text = text[:a] + block + text[b:]
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    atomic_write_text(p, text)
    return p


def upsert_docs_row(
    path: str | Path, key: str, header: Sequence[str], row_key: str, cells: Sequence[str], preamble: str = ""
) -> Path:
    """Insert or replace the row ``row_key`` of the markdown table in generated section ``key``
    (one job of a multirun adds its own row; rows sorted by key)."""
    p = Path(path)
    text = p.read_text() if p.exists() else ""
    begin, end = f"<!-- generated:{key} -->", f"<!-- end generated:{key} -->"
    rows: dict[str, str] = {}
    if begin in text and end in text:
        block = text[text.index(begin) + len(begin) : text.index(end)]
        for line in block.splitlines():
            if line.startswith("| `"):
                rows[line.split("`")[1]] = line
    rows[row_key] = "| `" + row_key + "` | " + " | ".join(cells) + " |"
    head = "| " + " | ".join(header) + " |\n|" + "---|" * len(header)
    body = (preamble.rstrip() + "\n\n" if preamble else "") + head + "\n" + "\n".join(rows[k] for k in sorted(rows))
    return write_docs_section(p, key, body)


def find_reports(runs: Iterable[str | Path]) -> list[Path]:
    """Every ``report.json`` at or below the given run folders (sorted; a missing folder or one
    without any is a ``ValueError`` naming it)."""
    out: list[Path] = []
    for run in runs:
        folder = Path(run)
        if not folder.is_dir():
            raise ValueError(f"RUN: {folder} is not a run folder")
        found = sorted(folder.rglob(REPORT_FILE))
        if not found:
            raise ValueError(
                f"RUN: no {REPORT_FILE} below {folder} (a run without docs.section or docs.select_section)"
            )
        out += found
    return out


def _fragments(report: Path) -> list[dict[str, Any]]:
    st = json.loads(report.read_text())
    if not isinstance(st, dict) or st.get("format") != "hmm2torch.report/1":
        raise ValueError(f"{report}: not a run's report.json")
    return list(st["fragments"])


def apply_fragment(fragment: Mapping[str, Any], run_dir: Path, root: Path) -> Path:
    """Write one fragment (from the run folder ``run_dir``) into its docs file below ``root``."""
    doc = Path(fragment["path"])
    doc = doc if doc.is_absolute() else root / doc
    section = str(fragment["section"])
    if fragment["kind"] == "row":
        return upsert_docs_row(
            doc, section, fragment["header"], fragment["row_key"], fragment["cells"], fragment.get("preamble", "")
        )
    if fragment["kind"] != "section":
        raise ValueError(f"{run_dir / REPORT_FILE}: unknown fragment kind {fragment['kind']!r}")
    body = fragment["body"]
    image = fragment.get("image")
    if image:
        img = doc.parent / "img" / f"{section}_duration.png"
        img.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(run_dir / image, img)
        body += f"\n\n![duration pmfs, {section}](img/{img.name})"
    return write_docs_section(doc, section, body)


def apply_reports(reports: Sequence[Path], root: Path) -> list[tuple[str, Path]]:
    """Every fragment of ``reports``, in order (a later one replaces an earlier one of the same
    section or row). Returns (section, file written) pairs."""
    done = []
    for report in reports:
        for fragment in _fragments(report):
            done.append((str(fragment["section"]), apply_fragment(fragment, report.parent, root)))
    return done


def latest_reports(outputs: Path) -> list[Path]:
    """The newest ``report.json`` below ``outputs`` for each section (and each row of a table)."""
    newest: dict[tuple, tuple[float, Path]] = {}
    for report in outputs.rglob(REPORT_FILE):
        t = report.stat().st_mtime
        for fragment in _fragments(report):
            key = (fragment["path"], fragment["section"], fragment.get("row_key"))
            if key not in newest or t > newest[key][0]:
                newest[key] = (t, report)
    return sorted({p for _, p in newest.values()}, key=lambda p: p.stat().st_mtime)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="hmm2-report", description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("runs", nargs="*", help="run folders (or multirun folders) holding report.json")
    ap.add_argument("--latest", metavar="OUTPUTS", help="the newest fragment of each section below OUTPUTS")
    ap.add_argument("--root", default=".", help="the directory the fragments' docs paths are relative to")
    a = ap.parse_args(argv)
    if not a.runs and not a.latest:
        ap.error("give run folders or --latest OUTPUTS")
    reports = find_reports(a.runs) if a.runs else []
    if a.latest:
        reports += latest_reports(Path(a.latest))
    for section, path in apply_reports(reports, Path(a.root)):
        print(f"docs section {section!r} written to {path}")
    return 0
