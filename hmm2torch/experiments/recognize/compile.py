"""The compile stage: each track's recognition network (its place models joined by its grammar)
at one operating point. ``compile_networks(models, entry_penalty, grammar_scale) -> {track: network}``."""

from __future__ import annotations

from typing import Any

from ...recognition.network import Network, compile_network
from .train import PlaceModels

__all__ = ["compile_networks"]


def compile_networks(
    models: PlaceModels, entry_penalty: Any, grammar_scale: float, device: str = "cpu"
) -> dict[str, Network]:
    """One network per track (``entry_penalty``: a log-weight per model entry or
    ``{model: value, default: v}``), moved to ``device``."""
    nets = {}
    for track, tm in models.tracks.items():
        net = compile_network(tm.grammar, tm.models, entry_penalty=entry_penalty, grammar_scale=grammar_scale)
        if device != "cpu":
            net.to(device)
        nets[track] = net
    return nets
