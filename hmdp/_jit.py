"""How long numba has spent compiling, for progress lines that say a first run is compiling.

hmdp's kernels are ``@njit(cache=True)``: a first run (an empty numba cache: a fresh install,
a new ``NUMBA_CACHE_DIR``, or changed kernel sources) compiles each kernel it calls, later runs
load them from the cache. :class:`CompileClock` listens to numba's ``numba:compile`` events
and adds up the wall time of the outermost compiles (a kernel's callees and numba's own
overloads are compiled inside their caller's event and are not counted twice).
"""

from __future__ import annotations

import threading
import time
from typing import Any

from numba.core import event

__all__ = ["COMPILE_NOTE", "CompileClock"]

#: what a progress line adds while a phase has compiled for more than its threshold
COMPILE_NOTE = "compiling numba kernels (first run, cached afterwards)"


class CompileClock(event.Listener):  # type: ignore[misc]  # numba ships no type information
    """Wall seconds of numba compilation while installed (``with CompileClock() as clock``).

    :meth:`seconds` includes a compile still in progress, so another thread (a progress
    line) can read it while the main thread compiles.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._depth = 0
        self._start = 0.0
        self._done = 0.0

    def on_start(self, event: Any) -> None:
        """Start the clock at an outermost compile (numba's ``Listener`` interface)."""
        with self._lock:
            if self._depth == 0:
                self._start = time.perf_counter()
            self._depth += 1

    def on_end(self, event: Any) -> None:
        """Stop the clock at the end of an outermost compile."""
        with self._lock:
            self._depth -= 1
            if self._depth == 0:
                self._done += time.perf_counter() - self._start

    def seconds(self) -> float:
        """Seconds spent compiling so far (a compile in progress counted up to now)."""
        with self._lock:
            running = time.perf_counter() - self._start if self._depth else 0.0
            return self._done + running

    def __enter__(self) -> CompileClock:
        event.register("numba:compile", self)
        return self

    def __exit__(self, *exc: object) -> None:
        event.unregister("numba:compile", self)
