"""The paper's published result tables (Aycard, Mari & Washington), as data.

``confusion[recognised][true]`` exactly as printed (rows recognised, columns true), with the
``ins`` column, ``del`` row, and the global tables. Known inconsistencies of the printed
indoor tables (see ../shared/notes/paper-and-simulators.md): the matrix sums to 13
substitutions and 1 deletion while the global table says 11 and 2; the text says 92 %
recognised, the table 90 %. They are kept as printed.
"""

from __future__ import annotations

from .scoring import ScoreTable, format_confusion, format_global

__all__ = ["PAPER", "paper_table", "format_paper"]

INDOOR_LABELS = [
    "start_right",
    "end_right",
    "t_right",
    "open_door_right",
    "start_left",
    "end_left",
    "t_left",
    "open_door_left",
    "door_door",
]
INDOOR_SHORT = {
    "start_right": "R.start",
    "end_right": "R.end",
    "t_right": "R.inter",
    "open_door_right": "R.door",
    "start_left": "L.start",
    "end_left": "L.end",
    "t_left": "L.inter",
    "open_door_left": "L.door",
    "door_door": "doordoor",
}
ROVER_LABELS = ["big_rock_left", "small_rock_left", "small_rock_right", "big_hill", "small_hill"]
ROVER_SHORT = {
    "big_rock_left": "BL",
    "small_rock_left": "SL",
    "small_rock_right": "SR",
    "big_hill": "BH",
    "small_hill": "SH",
}

PAPER = {
    "indoor": {
        "labels": INDOOR_LABELS,
        "short": INDOOR_SHORT,
        # rows recognised (same order as labels); last entry = Ins.
        "rows": [
            [7, 0, 0, 0, 0, 0, 0, 0, 0, 0],
            [0, 7, 0, 0, 0, 1, 0, 1, 0, 0],
            [0, 0, 7, 0, 0, 0, 0, 0, 0, 0],
            [0, 0, 0, 42, 0, 0, 0, 1, 1, 25],
            [0, 0, 0, 0, 8, 0, 0, 0, 0, 0],
            [0, 0, 0, 0, 0, 6, 0, 0, 0, 0],
            [0, 0, 0, 0, 0, 0, 8, 0, 0, 0],
            [1, 0, 0, 4, 0, 0, 1, 43, 1, 34],
            [0, 0, 1, 0, 0, 0, 0, 1, 2, 1],
        ],
        "deleted": [0, 1, 0, 0, 0, 0, 0, 0, 0],
        "global": {"seen": 144, "recognized": 130, "substituted": 11, "deleted": 2, "inserted": 60},
    },
    "rover_8": {
        "labels": ROVER_LABELS,
        "short": ROVER_SHORT,
        "rows": [
            [19, 3, 1, 0, 0, 9],
            [3, 25, 0, 0, 0, 12],
            [1, 2, 31, 0, 1, 26],
            [1, 0, 0, 20, 2, 15],
            [0, 0, 0, 1, 23, 28],
        ],
        "deleted": [1, 1, 0, 0, 0],
        "global": {"seen": 135, "recognized": 118, "substituted": 15, "deleted": 2, "inserted": 90},
    },
    "rover_6": {
        "labels": ROVER_LABELS,
        "short": ROVER_SHORT,
        "rows": [
            [17, 5, 1, 0, 0, 10],
            [4, 24, 2, 0, 1, 19],
            [3, 0, 29, 0, 1, 44],
            [0, 1, 0, 20, 1, 19],
            [1, 0, 0, 1, 23, 32],
        ],
        "deleted": [0, 1, 0, 0, 0],
        "global": {"seen": 135, "recognized": 113, "substituted": 21, "deleted": 1, "inserted": 124},
    },
    "rover_2": {
        "labels": ROVER_LABELS,
        "short": ROVER_SHORT,
        "rows": [
            [15, 4, 0, 6, 1, 1],
            [2, 17, 1, 0, 9, 15],
            [2, 1, 27, 1, 5, 8],
            [5, 0, 0, 14, 2, 6],
            [0, 7, 4, 0, 9, 12],
        ],
        "deleted": [1, 2, 0, 0, 0],
        "global": {"seen": 135, "recognized": 82, "substituted": 50, "deleted": 3, "inserted": 42},
    },
}


def paper_table(name: str) -> ScoreTable:
    """The printed confusion matrix of experiment ``name`` as a ScoreTable."""
    if name not in PAPER:
        raise ValueError(f"name: unknown paper table {name!r} (known {sorted(PAPER)})")
    d = PAPER[name]
    labels = d["labels"]
    t = ScoreTable(list(labels))
    for i, rec in enumerate(labels):
        for j, true in enumerate(labels):
            t.confusion[true][rec] = d["rows"][i][j]
        t.inserted[rec] = d["rows"][i][-1]
    for j, true in enumerate(labels):
        t.deleted[true] = d["deleted"][j]
    return t


def format_paper(name: str) -> tuple[str, str]:
    """(confusion matrix text, global table text as printed in the paper)."""
    d = PAPER[name]
    return (
        format_confusion(paper_table(name), d["short"], title=f"paper {name}"),
        format_global(d["global"], title=f"paper {name} (global table as printed)"),
    )
