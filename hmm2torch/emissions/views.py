"""Views of a shared emission: some of its states, reordered or repeated, as an emission of its
own (per-label models and composite networks over one network that scores every state once)."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from .base import Emission, EmissionScores, FixedEmission


class IndexedEmission(FixedEmission):
    """States ``index (N,)`` of a shared emission: ``log_prob(x) = shared.log_prob(x)[..., index]``
    (the shared emission runs once for all of them). Not re-estimated by EM: the shared
    emission is trained by its own training. ``persistent``: whether the index is part of the
    state dict."""

    def __init__(self, shared: Emission, index: Tensor, *, persistent: bool = True) -> None:
        super().__init__()
        if not isinstance(shared, Emission):
            raise ValueError(f"shared: expected an Emission, got {type(shared).__name__}")
        index = torch.as_tensor(index, dtype=torch.long).reshape(-1)
        if index.numel() == 0 or bool(((index < 0) | (index >= shared.n_states)).any()):
            raise ValueError(f"index: expected state numbers in [0, {shared.n_states})")
        self.shared = shared
        self.n_states, self.n_features = int(index.numel()), shared.n_features
        self.register_buffer("index", index.clone(), persistent=persistent)

    @property
    def dtype(self) -> torch.dtype:
        return self.shared.dtype

    def log_prob(self, x: Tensor) -> Tensor:
        lp = self.shared.log_prob(x)
        return lp.index_select(-1, self.index.to(lp.device))

    def score_missing(self, x: Tensor) -> EmissionScores:
        """The shared emission's densities with missing readings (NaN) marginalised, these states."""
        lp = self.shared.score_missing(x).log_prob
        return EmissionScores(lp.index_select(-1, self.index.to(lp.device)))


class EmissionView(IndexedEmission):
    """The consecutive states ``offset .. offset + n_states - 1`` of a shared emission (one
    label's model in a hybrid recogniser whose network scores every state of every label); its
    state dict is the shared emission's (the range is in :meth:`to_config`)."""

    def __init__(self, shared: Emission, offset: int, n_states: int) -> None:
        if not isinstance(shared, Emission):
            raise ValueError(f"shared: expected an Emission, got {type(shared).__name__}")
        if isinstance(n_states, bool) or not isinstance(n_states, (int, np.integer)) or int(n_states) < 1:
            raise ValueError(f"n_states: expected a positive integer, got {n_states!r}")
        n_states = int(n_states)
        if isinstance(offset, bool) or not isinstance(offset, int) or offset < 0 or offset + n_states > shared.n_states:
            raise ValueError(
                f"offset: states {offset}..{offset + n_states - 1} do not lie in the shared "
                f"emission's {shared.n_states} states"
            )
        super().__init__(shared, torch.arange(offset, offset + n_states), persistent=False)
        self.offset = int(offset)

    def to_config(self) -> dict:
        return {"kind": "view", "offset": self.offset, "n_states": self.n_states}
