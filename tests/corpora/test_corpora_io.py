"""Format round-trip, atomic writing, HTK export and clear errors on bad files."""

from __future__ import annotations

import json
import os

import pytest

from hmm2torch.corpora import (
    CorpusError,
    CorpusFormatError,
    export_htk_labels,
    read_corpus,
    read_htk_labels,
    write_corpus,
)
from hmm2torch.corpora import io as cio

from corpora_helpers import assert_same, small_corpus


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_round_trip_is_exact(tmp_path, fmt):
    if fmt == "parquet":
        pytest.importorskip("pyarrow")
    c = small_corpus()
    write_corpus(c, tmp_path / "c", fmt=fmt)
    assert_same(c, read_corpus(tmp_path / "c"))
    manifest = json.loads((tmp_path / "c" / "manifest.json").read_text())
    assert manifest["seed"] == 0 and manifest["label_sets"] == c.label_sets
    assert (tmp_path / "c" / "segments.csv").exists()


def test_existing_destination_needs_overwrite(tmp_path):
    c = small_corpus()
    write_corpus(c, tmp_path / "c")
    with pytest.raises(CorpusError, match="already exists"):
        write_corpus(c, tmp_path / "c")
    c2 = small_corpus(seed=5)
    write_corpus(c2, tmp_path / "c", overwrite=True)
    assert_same(c2, read_corpus(tmp_path / "c"))
    assert sorted(os.listdir(tmp_path)) == ["c"]


def test_crash_while_writing_leaves_nothing_half_written(tmp_path, monkeypatch):
    old = small_corpus(seed=1)
    write_corpus(old, tmp_path / "c")
    calls = {"n": 0}
    real = cio.write_csv_table

    def failing(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise OSError("disk full")
        return real(*args, **kwargs)

    monkeypatch.setattr(cio, "write_csv_table", failing)
    with pytest.raises(OSError):
        write_corpus(small_corpus(seed=2), tmp_path / "new")
    calls["n"] = 0
    with pytest.raises(OSError):
        write_corpus(small_corpus(seed=2), tmp_path / "c", overwrite=True)
    assert sorted(os.listdir(tmp_path)) == ["c"]  # no temp dirs, no partial 'new'
    assert_same(old, read_corpus(tmp_path / "c"))  # the old corpus is untouched


def test_htk_labels_round_trip(tmp_path):
    c = small_corpus()
    files = export_htk_labels(c, tmp_path / "lab", "side")
    assert len(files) == len(c.runs)
    for r, f in zip(c.runs, files):
        first = f.read_text().splitlines()[0].split()
        assert first[0] == "0" and int(first[1]) == round(r.tracks["side"][0].end * 0.25 * 1e7)
        assert read_htk_labels(f, 0.25) == r.tracks["side"]


def test_bad_run_id_rejected_before_writing(tmp_path):
    c = small_corpus()
    c.runs[0].run_id = "../evil"
    with pytest.raises(CorpusError, match="file name"):
        write_corpus(c, tmp_path / "c")
    assert not os.listdir(tmp_path)


def _written(tmp_path):
    write_corpus(small_corpus(), tmp_path / "c")
    return tmp_path / "c", tmp_path / "c" / "runs" / "r1.csv"


def test_missing_column_names_file_and_line(tmp_path):
    root, run_file = _written(tmp_path)
    lines = run_file.read_text().splitlines()
    header = lines[0].split(",")
    keep = [i for i, h in enumerate(header) if h != "b"]
    run_file.write_text("\n".join(",".join(l.split(",")[i] for i in keep) for l in lines) + "\n")
    with pytest.raises(CorpusFormatError, match=r"r1\.csv:1: missing columns \['b'\]"):
        read_corpus(root)


def test_wrong_type_names_file_line_and_column(tmp_path):
    root, run_file = _written(tmp_path)
    lines = run_file.read_text().splitlines()
    cells = lines[4].split(",")
    cells[1] = "abc"
    lines[4] = ",".join(cells)
    run_file.write_text("\n".join(lines) + "\n")
    with pytest.raises(CorpusFormatError, match=r"r1\.csv:5: column 'a': 'abc' is not a number"):
        read_corpus(root)


def test_truncated_row_and_truncated_file(tmp_path):
    root, run_file = _written(tmp_path)
    text = run_file.read_text()
    run_file.write_text(text[: len(text) // 2])  # cut mid-row
    with pytest.raises(CorpusFormatError, match=r"r1\.csv:\d+: expected 4 fields"):
        read_corpus(root)
    lines = text.splitlines()
    run_file.write_text("\n".join(lines[:-3]) + "\n")  # whole rows missing
    with pytest.raises(CorpusFormatError, match=r"r1\.csv: 22 frames but manifest says 25"):
        read_corpus(root)


def test_bad_manifest_and_segments(tmp_path):
    root, _ = _written(tmp_path)
    seg = root / "segments.csv"
    lines = seg.read_text().splitlines()
    lines[2] = (
        lines[2].replace(",0,", ",zero,", 1) if ",0," in lines[2] else lines[2].split(",", 3)[0] + ",side,zero,1,x,0,0"
    )
    seg.write_text("\n".join(lines) + "\n")
    with pytest.raises(CorpusFormatError, match=r"segments\.csv:3: start/end must be integers"):
        read_corpus(root)
    (root / "manifest.json").write_text('{"format_version": 1,\n "name": ')
    with pytest.raises(CorpusFormatError, match=r"manifest\.json:2: invalid JSON"):
        read_corpus(root)


def test_parquet_wrong_type_names_column(tmp_path):
    pa = pytest.importorskip("pyarrow")
    import pyarrow.parquet as pq

    write_corpus(small_corpus(), tmp_path / "c", fmt="parquet")
    f = tmp_path / "c" / "runs" / "r0.parquet"
    t = pq.read_table(f)
    t = t.set_column(t.column_names.index("a"), "a", pa.array(["x"] * t.num_rows))
    pq.write_table(t, f)
    with pytest.raises(CorpusFormatError, match=r"r0\.parquet: column 'a' has type string"):
        read_corpus(tmp_path / "c")
    f.write_bytes(b"PAR1 garbage")
    with pytest.raises(CorpusFormatError, match=r"r0\.parquet: not a readable Parquet file"):
        read_corpus(tmp_path / "c")
