"""The full-state pass over the active states outside the abstraction's checked scope.

With abstraction, the safety conditions are checked on the states reachable from
``mdp.initial``; the root's active states outside that scope (the outside mask) are solved
again without abstraction on their forward closure, once, on first use of their values or
policy (or at once with ``outside="solve"``).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from hmdp._errors import HMDPError
from hmdp.abstraction._check import Analyzer
from hmdp.solvers._hierarchy._cache import HierarchyCache
from hmdp.solvers._hierarchy._levels import _solve_all
from hmdp.solvers._hierarchy._results import SubtaskSolution
from hmdp.taskgraph._graph import TaskGraph

logger = logging.getLogger("hmdp.solvers")


class _OutsidePass:
    """The full-state solve of the states outside the abstraction's checked scope (run once, on demand).

    It solves the hierarchy without abstraction on the forward closure of those states
    (closed under every action, so the restricted full-state solve is exact there) and
    writes the root values of the outside states into the solution's value array. It works
    in the caller's :class:`HierarchyCache` when the solve had one (else in a fresh one):
    its analysis is its own, built per pass.
    """

    def __init__(
        self,
        graph: TaskGraph,
        mask: np.ndarray,
        values: np.ndarray,
        timings: dict[str, float],
        overrides: dict[Any, np.ndarray],
        t_overrides: dict[Any, np.ndarray],
        tol: float,
        max_iter: int,
        cache: HierarchyCache | None = None,
    ) -> None:
        self.graph, self.mask, self.values, self.timings = graph, mask, values, timings
        self.overrides, self.t_overrides, self.tol, self.max_iter = overrides, t_overrides, tol, max_iter
        self.cache = cache
        self.done = False
        self.converged = True
        self._solutions: dict[tuple[str, ...], SubtaskSolution] = {}

    def run(self) -> None:
        """Solve the outside states on full states (once) and fill their values."""
        if self.done:
            return
        t0 = time.perf_counter()
        graph = self.graph
        region = _closure(graph, self.mask)
        an = Analyzer(graph, abstraction=False, region=region)
        cache = HierarchyCache() if self.cache is None else self.cache
        sols, _ = _solve_all(
            graph, an, self.overrides, self.t_overrides, False, self.tol, self.max_iter, None, cache
        )
        root = sols[(graph.root.name,)]
        out_idx = np.flatnonzero(self.mask)
        rows = root.index(out_idx)
        if (rows < 0).any():  # pragma: no cover - every outside state is active in the region's root
            raise HMDPError(
                f"internal: state {int(out_idx[rows < 0][0])} is missing from the full-state pass"
            )
        self.values[out_idx] = root.values[rows]
        self._solutions = sols
        self.converged = all(s.converged for s in sols.values())
        self.timings["outside"] = time.perf_counter() - t0
        self.done = True
        logger.info(
            "solve_hierarchy: %d states outside the checked scope solved on full states "
            "(closure %d) in %.3fs",
            out_idx.size,
            int(region.sum()),
            self.timings["outside"],
        )

    def solutions(self) -> dict[tuple[str, ...], SubtaskSolution]:
        """Call path -> full-state solution (runs the pass)."""
        self.run()
        return self._solutions


def _outside_mask(graph: TaskGraph, an: Analyzer) -> np.ndarray:
    """Bool (S,), read-only: active states of the root outside the abstraction's checked scope.

    The same for every solve with this analysis (a :class:`HierarchyCache` keeps it).
    """
    mask = ~an.scope & ~graph.root.terminal
    mask.flags.writeable = False
    return mask


def _closure(graph: TaskGraph, start: np.ndarray) -> np.ndarray:
    """Bool (S,): the states reachable from ``start`` (bool (S,)) under any actions, ``start`` included."""
    from hmdp.abstraction._kernels import reachable

    T = graph.mdp.transitions
    out = np.zeros(graph.mdp.n_states, dtype=np.bool_)
    reachable(T.indptr, T.indices, graph.mdp.n_actions, np.flatnonzero(start).astype(np.int64), out)
    return out


def _to_full(an: Analyzer, table: Mapping[Any, np.ndarray]) -> dict[Any, np.ndarray]:
    """Map overrides over abstract spaces to the same overrides over full states (shape (S,))."""
    out: dict[Any, np.ndarray] = {}
    for key, r in table.items():
        name = key if isinstance(key, str) else key[-1]
        proj = an.projection(an.graph.subtask(name))
        out[key] = r if proj.is_identity else r[an.phi(proj)]
    return out
