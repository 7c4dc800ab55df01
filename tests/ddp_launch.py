"""What the DDP tests share to start worker processes: a free local port and a clean environment.

A test process may itself run under SLURM or a launcher; the workers it starts must not inherit
that (``SLURM_*``, ``LOCAL_RANK``, ``WORLD_SIZE``, ``NODE_RANK``), must import this checkout's
package and run one thread each (the tests compare processes, not cores).
"""

from __future__ import annotations

import os
import socket

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
LAUNCHER_VARIABLES = ("SLURM_", "LOCAL_RANK", "WORLD_SIZE", "NODE_RANK")


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def worker_env(master: bool = True, **extra: str) -> dict[str, str]:
    """This environment without launcher variables, with ``PYTHONPATH`` = the checkout and one
    thread; with ``master`` a rendezvous address on a free local port; then ``extra``."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(LAUNCHER_VARIABLES)}
    env.update(PYTHONPATH=ROOT, OMP_NUM_THREADS="1")
    if master:
        env.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(free_port()))
    env.update(extra)
    return env
