"""The detect command's CSV frames: every bad cell refused with file, line and column (fields
over the CSV limit, text, inf, short rows, missing readings under ``missing="error"``); missing
readings passed on as NaN under ``"marginalise"``; a missing time stamp refused under both."""

from __future__ import annotations

import csv
import io

import numpy as np
import pytest

from hmm2torch.experiments.detect import _rows_from_csv

NAMES = ["s0", "s1"]


def rows(text: str, missing: str = "error"):
    return list(_rows_from_csv(io.StringIO(text), NAMES, "run.csv", missing))


def test_good_rows_pick_the_artefacts_columns():
    got = rows("time,s1,x,s0\n0.5,2,abc,1\n1.0,4,,3\n")
    assert [t for t, _ in got] == [0.5, 1.0]
    np.testing.assert_array_equal(np.stack([f for _, f in got]), [[1, 2], [3, 4]])
    assert rows("") == []


@pytest.mark.parametrize(
    "cell, message",
    [
        ("", r"run\.csv:3: column 's1': a missing reading \(empty"),
        ("?", r"run\.csv:3: column 's1': a missing reading \(\?"),
        ("nan", r"run\.csv:3: column 's1': a missing reading \(nan"),
        ("inf", r"run\.csv:3: column 's1': 'inf' is not a finite float32 number"),
        ("-1e39", r"run\.csv:3: column 's1': '-1e39' is not a finite float32 number"),
        ("door", r"run\.csv:3: column 's1': 'door' is not a number"),
        ("x" * 200, r"run\.csv:3: column 's1': 'x{30}'\.\.\. \(200 characters\) is not a number"),
    ],
)
def test_bad_cells_name_file_line_and_column(cell, message):
    text = f"time,s0,s1\n0,1,2\n1,3,{cell}\n"
    with pytest.raises(ValueError, match=message):
        rows(text)


def test_marginalise_passes_missing_readings_on_and_refuses_the_rest():
    got = rows("time,s0,s1\n0,1,\n1,?,4\n2,NaN,NA\n", "marginalise")
    frames = np.stack([f for _, f in got])
    assert np.isnan(frames).sum() == 4 and frames[1, 1] == 4
    with pytest.raises(ValueError, match=r"run\.csv:3: column 's0': 'inf' is not a finite"):
        rows("time,s0,s1\n0,1,2\n1,inf,4\n", "marginalise")
    with pytest.raises(
        ValueError, match=r"run\.csv:3: column 'time': a missing reading .*time stamp cannot be missing"
    ):
        rows("time,s0,s1\n0,1,2\n,3,4\n", "marginalise")
    with pytest.raises(ValueError, match=r"^missing: expected one of"):
        rows("time,s0,s1\n", "skip")


def test_field_over_the_csv_limit_and_short_rows():
    big = "1" * (csv.field_size_limit() + 10)
    with pytest.raises(ValueError, match=r"^run\.csv:3: malformed CSV \(field larger than field limit"):
        rows(f"time,s0,s1\n0,1,2\n1,{big},3\n")
    with pytest.raises(ValueError, match=r"^run\.csv:3: expected 3 fields, got 2"):
        rows("time,s0,s1\n0,1,2\n1,3\n")
    with pytest.raises(ValueError, match=r"^run\.csv:1: no columns \['s1'\]"):
        rows("time,s0\n0,1\n")
