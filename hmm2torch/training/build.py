"""Factories the Hydra configs point at (``_target_: hmm2torch.training.build.*``)."""

from __future__ import annotations

from typing import Callable

import torch

from ..model import HMM2


def build_emission(
    n_states: int,
    dim: int,
    n_components: int = 1,
    covariance_type: str = "diag",
    dtype: str | torch.dtype = "float64",
    seed: int = 0,
):
    """A Gaussian-mixture emission (parameters are set by the initialisation later)."""
    from ..emissions import GaussianMixture

    dt = getattr(torch, dtype) if isinstance(dtype, str) else dtype
    return GaussianMixture(
        n_states, n_components, dim, covariance_type, dtype=dt, generator=torch.Generator().manual_seed(seed)
    )


def build_model(emission, n_states: int, topology: str = "left_right", skip: bool = False, end: str = "free"):
    """An HMM2 with uniform allowed transitions on ``topology`` and ``emission``."""
    from ..topology import Topology

    topo = Topology.resolve(topology, n_states, skip=skip)
    d = torch.float64
    start = topo.start_mask.to(d)
    t1 = topo.trans1_mask.to(d)
    t2 = topo.trans2_mask.to(d)
    start = start / start.sum()
    t1 = t1 / t1.sum(-1, keepdim=True).clamp_min(1)
    t2 = t2 / t2.sum(-1, keepdim=True).clamp_min(1)
    kw = {}
    if end == "exit":
        # half of the final states' mass goes to the exit
        fin = topo.final_mask.to(d)
        kw["exit1"] = 0.5 * fin
        kw["exit2"] = 0.5 * fin[None, :].expand(n_states, n_states).clone()
        t1 = t1 * (1 - kw["exit1"])[:, None]
        t2 = t2 * (1 - kw["exit2"])[..., None]
    return HMM2.from_params(start, t1, t2, emission, end=end, **kw)


def build_class_models(
    model_fn: Callable, emission_fn: Callable, n_classes: int, dim: int, n_states: int | None = None
) -> list:
    """One model per class from the partial ``model``/``emission`` config nodes."""
    models = []
    for c in range(n_classes):
        ns = n_states if n_states is not None else model_fn.keywords["n_states"]
        em = emission_fn(n_states=ns, dim=dim, seed=c)
        models.append(model_fn(emission=em))
    return models
