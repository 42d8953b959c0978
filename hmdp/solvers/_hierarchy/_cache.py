"""Caller-owned memory for repeated hierarchical solves of one task graph (CHIRL's re-solves).

A learner re-solves the same graph with new rewards every epoch. What does not depend on the
rewards is computed once and kept in a :class:`HierarchyCache` that the caller passes to every
solve of that graph:

- the :class:`~hmdp.abstraction._check.Analyzer` (calling contexts, fibers, representatives)
  and the abstraction violations, per ``(abstraction, checked)``;
- the outside mask of each analysis (the root's active states outside the checked scope);
- each calling context's plan (:class:`~hmdp.solvers._hierarchy._build._Plan`): its children's
  rows, exit-key shifts, CSR pattern and working arrays (:class:`_Scratch`);
- the exit-numbering buffers, int64 (S,) arrays of -1 that the model builds use.

The cache changes the cost of a solve, never its numbers. It is owned by the caller (one per
graph), so a solve without one is a pure function of its arguments and keeps nothing alive
after it returns. Solves of one graph may share a cache from several threads at once: every
field is read and written under the cache's lock, and the buffers a solve writes (the
exit-numbering buffer, a plan's working arrays) are taken by one solve at a time; a solve that
finds them taken allocates its own.
"""

from __future__ import annotations

import math
import threading
import weakref
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from hmdp._errors import ModelError, ModelTypeError
from hmdp.taskgraph._graph import TaskGraph

if TYPE_CHECKING:
    from hmdp.abstraction._check import Analyzer, Node
    from hmdp.solvers._hierarchy._build import _Plan

__all__ = ["HierarchyCache"]

#: an analysis: the Analyzer with its fibers and the abstraction violations found (empty if unchecked)
Analysis = tuple["Analyzer", list[Any]]


class HierarchyCache:
    """Memory shared by repeated ``solve_hierarchy(graph, cache=...)`` calls on one task graph.

    Pass the same instance as ``cache=`` to every solve of one graph (one instance per graph);
    see :mod:`hmdp.solvers._hierarchy._cache`. It binds to the graph of its first solve and
    raises :class:`~hmdp.ModelError` when used with another. It is safe to share between
    threads solving the same graph at once. A pickled cache unpickles empty (it holds nothing
    that a solve cannot rebuild).
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()  # guards every field below
        self._graph: TaskGraph | None = None
        self._analyses: dict[tuple[bool, bool], Analysis] = {}
        self._outside: dict[tuple[bool, bool], np.ndarray] = {}
        # weak keys: the full-state pass's analyses are built per pass; their plans go with them
        self._plans: weakref.WeakKeyDictionary[Node, _Plan] = weakref.WeakKeyDictionary()
        self._numbering: list[np.ndarray] = []  # free exit-numbering buffers

    def __repr__(self) -> str:
        with self._lock:
            g = self._graph
            if g is None:
                return "HierarchyCache(unbound, holds nothing)"
            counts = (
                (len(self._analyses), "analysis", "analyses"),
                (len(self._outside), "outside mask", "outside masks"),
                (len(self._plans), "plan", "plans"),
                (len(self._numbering), "numbering buffer", "numbering buffers"),
            )
            held = ", ".join(f"{n} {one if n == 1 else many}" for n, one, many in counts)
            return f"HierarchyCache(graph {g.root.name!r} on {g.mdp.n_states} states: {held})"

    def __getstate__(self) -> dict[str, Any]:
        return {}  # the lock does not pickle, and everything held is rebuilt by the next solve

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__()  # type: ignore[misc]

    @property
    def graph(self) -> TaskGraph | None:
        """The task graph this cache is bound to (``None`` before its first solve or after :meth:`clear`)."""
        return self._graph

    @property
    def plans(self) -> dict[Node, _Plan]:
        """A snapshot of the plans held: analysis node -> plan (internal structure, for tests)."""
        with self._lock:
            return dict(self._plans.items())

    def clear(self) -> None:
        """Drop everything held, and the binding to the graph (the next solve may be of any graph)."""
        with self._lock:
            self._graph = None
            self._analyses.clear()
            self._outside.clear()
            self._plans = weakref.WeakKeyDictionary()
            self._numbering.clear()

    # ---- used by solve_hierarchy ------------------------------------------------------------------
    def _bind(self, graph: TaskGraph) -> None:
        """Bind to ``graph`` on first use; raise :class:`ModelError` if bound to another graph."""
        with self._lock:
            if self._graph is None:
                self._graph = graph
            elif self._graph is not graph:
                g = self._graph
                raise ModelError(
                    "HierarchyCache: it holds the analysis of another task graph; use one cache per graph "
                    f"(this graph: root {graph.root.name!r} on {graph.mdp.n_states} states; the cached one: "
                    f"root {g.root.name!r} on {g.mdp.n_states} states), or clear() it first"
                )

    def _analysis(self, key: tuple[bool, bool], build: Callable[[], Analysis]) -> Analysis:
        """Return the analysis for ``key = (abstraction, checked)``, built by ``build()`` on a miss.

        Built under the lock, so concurrent first solves analyse once. An analysis with
        violations is not kept (the solve raises; nothing worth keeping).
        """
        with self._lock:
            hit = self._analyses.get(key)
            if hit is None:
                hit = build()
                if not hit[1]:
                    self._analyses[key] = hit
            return hit

    def _outside_mask(self, key: tuple[bool, bool], build: Callable[[], np.ndarray]) -> np.ndarray:
        """Return the (read-only) outside mask of the analysis ``key``, built by ``build()`` on a miss."""
        with self._lock:
            hit = self._outside.get(key)
            if hit is None:
                hit = self._outside[key] = build()
            return hit

    def _plan(self, node: Node, fits: Callable[[_Plan], bool], build: Callable[[], _Plan]) -> _Plan:
        """Return the node's plan if ``fits(plan)``, else a new one from ``build()`` (kept for later)."""
        with self._lock:
            hit = self._plans.get(node)
            if hit is None or not fits(hit):
                hit = self._plans[node] = build()
            return hit

    def _take_numbering(self, n_states: int) -> np.ndarray:
        """Take an int64 (S,) array of -1 (exit numbering), the solve's until :meth:`_give_numbering`."""
        with self._lock:
            if self._numbering:
                return self._numbering.pop()
        return np.full(n_states, -1, dtype=np.int64)

    def _give_numbering(self, buf: np.ndarray) -> None:
        """Keep a numbering buffer (all -1 again: every kernel restores it) for the next solve."""
        with self._lock:
            self._numbering.append(buf)


def check_cache(cache: Any) -> HierarchyCache | None:
    """``cache`` if it is a :class:`HierarchyCache` or ``None``; else a clear type error."""
    if cache is None or isinstance(cache, HierarchyCache):
        return cache
    raise ModelTypeError(f"cache must be a hmdp.solvers.HierarchyCache or None; got {type(cache).__name__}")


class _Scratch:
    """Named working arrays of a model's solve, kept for the next solve of the same model.

    A solve's big arrays (a 680,000-state model's rewards, weights, terminal values, value
    iteration's values) are only needed while it runs; fresh memory costs a page fault per
    4 KiB page, which on a busy VM outweighs the solve. Nothing a solution keeps may be one
    of these (their contents are overwritten by the next solve).
    """

    def __init__(self) -> None:
        self.bufs: dict[str, np.ndarray] = {}

    def get(self, name: str, shape: tuple[int, ...], dtype: Any = np.float64) -> np.ndarray:
        """Return an uninitialised array of this shape and dtype (the last one of that name if it fits)."""
        dt = np.dtype(dtype)
        size = math.prod(shape)  # plain ints: np.prod costs more than the rest of a small solve's call
        buf = self.bufs.get(name)
        if buf is None or buf.dtype != dt or buf.size < size:
            buf = self.bufs[name] = np.empty(size, dtype=dt)
        return buf[:size].reshape(shape)

    def adopt(self, name: str, arr: np.ndarray) -> None:
        """Keep ``arr`` (C-contiguous, no longer needed by its maker) as the working array ``name``."""
        flat = arr.reshape(-1)
        if np.shares_memory(flat, arr):
            self.bufs[name] = flat
