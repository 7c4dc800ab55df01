"""The select stage: the operating point (entry penalty, grammar scale), chosen on the validation
grid's rows by the protocol's rule (pure functions of the rows), or the configured point when
there is no grid. The rows come from ``evaluate.validation_grid`` (decode + score)."""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Any

from ...recognition.protocol import pick_operating_point, pool_fold_rows
from ..config import OperatingPointConfig, RecognitionConfig, plain

__all__ = ["OperatingPoint", "configured_point", "select_point", "select_pooled"]


@dataclass
class OperatingPoint:
    """The decode-time settings the test runs are decoded at, and the validation rows that chose
    them (the chosen row marked ``chosen``; empty for a configured point)."""

    entry_penalty: Any
    grammar_scale: float
    rows: list[dict] = field(default_factory=list)


def configured_point(rec: RecognitionConfig) -> OperatingPoint:
    return OperatingPoint(plain(rec.entry_penalty), float(rec.grammar_scale))


def select_point(rows: list[dict], grid: OperatingPointConfig) -> OperatingPoint:
    """The grid's best row (``protocol.pick_operating_point``); ``rows`` are not modified."""
    rows = copy.deepcopy(rows)
    point = pick_operating_point(rows, plain(grid))
    return OperatingPoint(point["entry_penalty"], point["grammar_scale"], rows)


def select_pooled(rows_by_fold: list[list[dict]], grid: OperatingPointConfig) -> OperatingPoint:
    """Cross-validation: the folds' grids pooled (counts summed), then the best row."""
    point, rows = pool_fold_rows(rows_by_fold, plain(grid))
    return OperatingPoint(point["entry_penalty"], point["grammar_scale"], rows)
