"""What the two simulators share: checking the corpus settings and laying runs out in splits."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Callable

from hmm2torch.corpora.core import Run


def corpus_config(config_cls: type, kind: str, n_train: int, n_test: int, noise_scale: float, settings: dict[str, Any]):
    """Validate the corpus arguments and build the simulator's config dataclass."""
    if n_train < 0 or n_test < 0:
        raise ValueError(f"n_train={n_train}, n_test={n_test}: must be >= 0")
    if not noise_scale >= 0:
        raise ValueError(f"noise_scale: must be >= 0, got {noise_scale}")
    unknown = set(settings) - set(config_cls.__dataclass_fields__)
    if unknown:
        raise ValueError(f"unknown {kind} settings {sorted(unknown)}")
    return config_cls(noise_scale=float(noise_scale), **{k: _plain(v) for k, v in settings.items()})


def _plain(value: Any) -> Any:
    """Lists from a YAML node (e.g. OmegaConf's ``ListConfig``) -> plain lists, so the settings
    can be written as JSON; other values unchanged."""
    if isinstance(value, Sequence) and not isinstance(value, (str, list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, list):
        return [_plain(v) for v in value]
    return value


def split_ids(n_train: int, n_test: int) -> dict[str, list[str]]:
    """The run ids :func:`simulate_splits` gives: ``train_000..`` and ``test_000..``."""
    return {"train": [f"train_{k:03d}" for k in range(n_train)], "test": [f"test_{k:03d}" for k in range(n_test)]}


def simulate_splits(
    n_train: int, n_test: int, simulate_one: Callable[[int, int, str], Run]
) -> tuple[list[Run], dict[str, list[str]]]:
    """Runs ``train_000..`` then ``test_000..``; ``simulate_one(index, index_in_split, run_id)``
    makes one (its RNG derives from the overall index, so runs don't depend on ordering)."""
    runs, splits = [], {"train": [], "test": []}
    for i in range(n_train + n_test):
        split = "train" if i < n_train else "test"
        k = i if i < n_train else i - n_train
        run_id = f"{split}_{k:03d}"  # as split_ids
        runs.append(simulate_one(i, k, run_id))
        splits[split].append(run_id)
    return runs, splits
