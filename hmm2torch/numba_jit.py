"""numba compilation helpers shared by the CPU kernel modules.

``jit`` compiles a parallel kernel and its serial twin (``kernel.serial``), ``jit_serial`` a
plain single-threaded function, ``prange`` is numba's parallel range, and ``launch`` picks the
serial twin for small calls. Without numba every decorator returns the Python function, so the
kernels still run (slowly) and callers can test ``HAVE_NUMBA`` to take their torch path.
"""

from __future__ import annotations

import types

try:  # numba is a runtime dependency, but keep the torch paths usable without it
    import numba as nb

    HAVE_NUMBA = True
except Exception:  # pragma: no cover
    HAVE_NUMBA = False

# Below this many inner-loop updates a kernel runs on the calling thread only (``launch``): a
# parallel region wakes the other threads and waits for all of them at its end, and on a
# machine whose cores are shared that wait costs a scheduler time slice (milliseconds).
SERIAL_WORK = 2_000_000

if HAVE_NUMBA:
    prange = nb.prange

    def jit_serial(f=None, **options):
        """A single-threaded function (``@jit_serial`` or ``@jit_serial(fastmath=...)``)."""
        if f is None:
            return lambda g: jit_serial(g, **options)
        return nb.njit(cache=True, nogil=True, **options)(f)

    def jit(f=None, **options):
        """The parallel kernel, with ``.serial``: the same code compiled without threads
        (``prange`` then runs as ``range``; its own name, so its own cache entry).
        ``options`` go to both (``@jit(fastmath=...)``)."""
        if f is None:
            return lambda g: jit(g, **options)
        kernel = nb.njit(parallel=True, cache=True, nogil=True, **options)(f)
        twin = types.FunctionType(f.__code__, f.__globals__, f.__name__ + "_serial", f.__defaults__, f.__closure__)
        twin.__qualname__ = f.__qualname__ + "_serial"
        twin.__doc__ = f.__doc__
        kernel.serial = nb.njit(cache=True, nogil=True, **options)(twin)
        return kernel

    def num_threads() -> int:
        """Threads numba's parallel regions use."""
        return nb.get_num_threads()

else:  # pragma: no cover

    def jit(f=None, **options):
        if f is None:
            return lambda g: jit(g, **options)
        f.serial = f
        return f

    def jit_serial(f=None, **options):
        if f is None:
            return lambda g: g
        return f

    prange = range

    def num_threads() -> int:
        return 1


def launch(kernel, work: float, parts: int = 2):
    """``kernel`` or its serial twin: serial when the call's ``work`` (inner-loop updates) is
    below ``SERIAL_WORK``, when it splits into fewer than two ``parts`` (blocks or sequences
    for the threads to share), or when numba runs one thread anyway."""
    if not HAVE_NUMBA or parts < 2 or work < SERIAL_WORK or num_threads() < 2:
        return kernel.serial
    return kernel
