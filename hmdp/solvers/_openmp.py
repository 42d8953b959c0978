"""Start numba's threading layer without changing the process's OpenMP thread count.

When numba's OpenMP threading layer starts (on the first ``numba.get_num_threads``,
``numba.set_num_threads`` or parallel launch of a process) it calls
``omp_set_num_threads(NUMBA_NUM_THREADS)`` on the calling thread. Other OpenMP users in the
process that share the runtime read that count: torch's CPU operations do (torch's
``libgomp`` is the one numba's layer links when torch is imported first). A
``torch.set_num_threads(1)`` made before an hmdp solve was then lost: measured, ``torch``
went from 1 thread to 2 at the solve's start, and training ran on both cores. Later launches
and ``numba.set_num_threads`` calls leave the count alone (numba passes its own thread
count to each parallel region).

:func:`start_numba_threads` starts the layer, the first time only, between a read and a
restore of the OpenMP count in the runtime numba's layer links; the solvers call it before
their first use of numba's threads. Other layers (tbb, workqueue) do not touch OpenMP; the
restore is then a no-op. The layer still starts only where a solve needs it (a process
that has started GNU OpenMP threads cannot safely fork, so nothing here runs at import).
"""

from __future__ import annotations

import ctypes
import importlib
import threading
from typing import Any

import numba

__all__ = ["start_numba_threads"]

_started = False
_lock = threading.Lock()


def _runtime() -> Any | None:
    """Return the OpenMP runtime that numba's omp layer calls (a ctypes library), or None.

    The layer's calls bind as any shared library's do: to the process's global symbols first
    (torch loads its ``libgomp`` there), else to the ``libgomp`` the layer itself links. The
    lookup here follows the same order.
    """
    try:
        mod = importlib.import_module("numba.np.ufunc.omppool")  # loads the library, starts nothing
    except ImportError:
        return None
    get = put = None
    lib: Any = None
    for name in (None, mod.__file__):  # None: the global scope (dlsym RTLD_DEFAULT)
        try:
            lib = ctypes.CDLL(name)
            get, put = lib.omp_get_max_threads, lib.omp_set_num_threads
            break
        except (OSError, AttributeError):
            continue
    if get is None or put is None:
        return None
    get.restype = ctypes.c_int
    get.argtypes = []
    put.restype = None
    put.argtypes = [ctypes.c_int]
    return lib


def start_numba_threads() -> None:
    """Start numba's threading layer once, keeping the OpenMP thread count other libraries see."""
    global _started
    if _started:
        return
    with _lock:
        if _started:
            return
        lib = _runtime()
        before = int(lib.omp_get_max_threads()) if lib is not None else None
        numba.get_num_threads()  # starts the layer
        if lib is not None and before is not None and int(lib.omp_get_max_threads()) != before:
            lib.omp_set_num_threads(before)
        _started = True
