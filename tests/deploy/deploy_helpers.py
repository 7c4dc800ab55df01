"""A hand-built recogniser: three small left-right models compiled into one sparse network by a
hand-made grammar (``hmm2torch.recognition.compile_network``); a fresh Python process to run an
exported detector's own host in, torch and hmm2torch blocked."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from typing import Any, Sequence

import numpy as np
import torch

from hmm2torch.deploy.bridge import Recogniser, from_network
from hmm2torch.emissions import GaussianMixture
from hmm2torch.features import Derivative, FeaturePipeline, Normalize, SelectSensors
from hmm2torch.recognition.grammar import Grammar
from hmm2torch.recognition.network import compile_network

RAW = ["s0", "s1", "s2", "s3"]
FINAL = 0.05  # P(the run ends) after each feature


def left_right(
    n: int, means: torch.Tensor, cov: str, gen: torch.Generator, m: int = 1, stay: float = 0.7, dtype=torch.float64
):
    D = means.shape[-1]
    w = torch.full((n, m), 1.0 / m, dtype=torch.float64)
    mu = means[None, None, :].expand(n, m, D).double() + 0.3 * torch.randn(n, m, D, generator=gen, dtype=torch.float64)
    if cov == "full":
        A = 0.3 * torch.randn(n, m, D, D, generator=gen, dtype=torch.float64)
        c = A @ A.transpose(-1, -2) + 0.5 * torch.eye(D, dtype=torch.float64)
    elif cov == "diag":
        c = 0.4 + torch.rand(n, m, D, generator=gen, dtype=torch.float64)
    else:
        c = 0.4 + torch.rand(n, m, generator=gen, dtype=torch.float64)
    em = GaussianMixture.from_params(w, mu, c, covariance_type=cov, dtype=dtype)
    # make states sticky: a[i, j, j] = stay inside, exits from the last state
    N = n
    t2 = torch.zeros(N, N, N, dtype=torch.float64)
    for i in range(N):
        for j in range(N):
            if j < N - 1:
                t2[i, j, j], t2[i, j, j + 1] = stay, 1 - stay
            else:
                t2[i, j, j] = stay
    t1 = torch.zeros(N, N, dtype=torch.float64)
    for j in range(N):
        if j < N - 1:
            t1[j, j], t1[j, j + 1] = stay, 1 - stay
        else:
            t1[j, j] = stay
    e1 = torch.zeros(N, dtype=torch.float64)
    e1[-1] = 1 - stay
    e2 = torch.zeros(N, N, dtype=torch.float64)
    e2[:, -1] = 1 - stay
    start = torch.zeros(N, dtype=torch.float64)
    start[0] = 1
    from hmm2torch.model import HMM2

    return HMM2.from_params(start, t1, t2, em, end="exit", exit1=e1, exit2=e2)


def make_recogniser(
    cov: str = "diag",
    m: int = 1,
    seed: int = 0,
    dtype=torch.float64,
    derivative: bool = True,
    derivative_window: int = 2,
) -> Recogniser:
    gen = torch.Generator().manual_seed(seed)
    D = 3 * (2 if derivative else 1)
    centres = [torch.zeros(D), torch.full((D,), 2.0), torch.tensor([-2.0, 2.0, 0.0] * (D // 3))]
    models = [left_right(n, centres[c], cov, gen, m, dtype=dtype) for c, n in enumerate((3, 2, 4))]
    names = ("corridor", "door", "cross")
    follow = np.array([[0.0, 0.6, 0.4], [0.5, 0.0, 0.5], [0.7, 0.3, 0.0]]) * (1 - FINAL)
    grammar = Grammar(names, np.array([0.5, 0.3, 0.2]), follow, np.full(3, FINAL), (0, 1, 2), "hand-made")
    net = compile_network(grammar, dict(zip(names, models)))
    steps = [SelectSensors(["s0", "s2", "s3"])]
    if derivative:
        steps.append(Derivative(keep=True, window=derivative_window))
    steps.append(Normalize())
    pipe = FeaturePipeline(steps)
    pipe.bind(RAW)
    pipe.fit([torch.randn(200, 4, generator=gen) * 2 + 1])
    sensors = [{"name": n, "unit": "m"} for n in RAW]
    return from_network(net, pipe, "test", sensors, frame_period=0.25, frame_spacing=0.1)


def sample_frames(rec: Recogniser, T: int, seed: int = 1) -> torch.Tensor:
    """Raw frames whose features follow the network (inverse of the fitted pipeline's normalisation,
    roughly): sample features, un-normalise, integrate the derivative part away (use the values)."""
    gen = torch.Generator().manual_seed(seed)
    x, _ = rec.network.sample(1, T, generator=gen)
    feats = x[0].float()
    norm = rec.pipeline.steps[-1]
    vals = feats * norm.std + norm.mean
    k = 3
    raw = torch.randn(T, 4, generator=gen)
    raw[:, [0, 2, 3]] = vals[:, :k]
    return raw


WITHOUT_TORCH = """
import importlib.abc, importlib.util, json, sys
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("torch", "hmm2torch"):
            raise ImportError(f"{name} is blocked in this process")
        return None
sys.meta_path.insert(0, Block())
import numpy as np
def load_host(folder):
    spec = importlib.util.spec_from_file_location("detector_host", folder + "/detector_host.py")
    host = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(host)
    return host
def print_json(out):
    assert not [m for m in sys.modules if m.split(".")[0] in ("torch", "hmm2torch")]
    print(json.dumps(out))
"""
"""The preamble of a host script: torch and hmm2torch blocked, numpy imported; ``load_host(folder)``
imports an export folder's ``detector_host.py``, ``print_json(out)`` checks that neither blocked
package was imported and prints ``out``."""


def run_python(script: str, args: Sequence[str] = (), cwd=None, timeout: float = 120) -> Any:
    """Run ``script`` with ``args`` in a fresh Python (``PYTHONPATH`` unset); its last printed
    line, as JSON."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    res = subprocess.run(
        [sys.executable, "-c", script, *map(str, args)],
        capture_output=True,
        text=True,
        env=env,
        cwd=None if cwd is None else str(cwd),
        timeout=timeout,
    )
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout.strip().splitlines()[-1])
