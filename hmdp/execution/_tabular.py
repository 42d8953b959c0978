"""A hierarchical policy stored as tables: one per call path, over full flat states.

:class:`TabularPolicy` tabulates any :class:`~hmdp.taskgraph.HierarchicalPolicy` on
its graph: for every call path ``(Root, ..., caller)`` of ``graph.paths()`` and every
state where the caller is active, the chosen child column (deterministic policies) or
the distribution over children (stochastic ones). Lookups are array indexing, so
:meth:`TabularPolicy.choices` is vectorized, and the tables are what
:func:`hmdp.io.save_policy` writes (npz, no pickle).
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping, Sequence
from typing import Any

import numpy as np

from hmdp._errors import ExecutionError, ModelError, ModelTypeError
from hmdp._hpolicy import HierarchicalPolicy
from hmdp._space import State

__all__ = ["TabularPolicy"]


class TabularPolicy(HierarchicalPolicy):
    """A hierarchical policy given by per-path tables over full states.

    Parameters
    ----------
    graph : TaskGraph
        The graph the tables are for.
    choices : dict path -> int array (S,), optional
        Deterministic tables: chosen child column (into ``graph[path[-1]].children``)
        per full state, ``-1`` where the caller is terminal.
    probabilities : dict path -> float array (S, C), optional
        Stochastic tables: rows over the caller's children (zero rows where it is
        terminal). Give exactly one of ``choices`` and ``probabilities``.

    Notes
    -----
    A path not in the tables falls back to the table of the first path (in
    ``graph.paths()`` order) ending with the same caller, the rule of the MAXQ solver's
    own policy for contexts it did not distinguish.
    """

    def __init__(
        self,
        graph: Any,
        *,
        choices: Mapping[tuple[str, ...], np.ndarray] | None = None,
        probabilities: Mapping[tuple[str, ...], np.ndarray] | None = None,
    ) -> None:
        super().__init__(graph)
        if (choices is None) == (probabilities is None):
            raise ModelTypeError("TabularPolicy needs exactly one of choices= and probabilities=")
        S = graph.mdp.n_states
        self.deterministic = choices is not None
        tables: Mapping[tuple[str, ...], np.ndarray] = (
            choices if choices is not None else (probabilities or {})
        )
        self._tables: dict[tuple[str, ...], np.ndarray] = {}
        for path, table in tables.items():
            path = tuple(path)
            if not path or path[-1] not in graph:
                raise ModelError(f"TabularPolicy: path {path!r} does not end with a subtask of the graph")
            C = len(graph[path[-1]].children)
            arr = np.asarray(table)
            if self.deterministic:
                if arr.shape != (S,) or arr.dtype.kind not in "iu":
                    raise ModelError(
                        f"TabularPolicy: choices for {path!r} must be ints of shape ({S},); got "
                        f"{arr.dtype} {arr.shape}"
                    )
                if (arr >= C).any() or (arr < -1).any():
                    raise ModelError(f"TabularPolicy: choices for {path!r} must lie in [-1, {C})")
                arr = arr.astype(np.int16 if C < 2**15 else np.int64)
            else:
                if arr.shape != (S, C):
                    raise ModelError(
                        f"TabularPolicy: probabilities for {path!r} must have shape ({S}, {C}); "
                        f"got {arr.shape}"
                    )
                arr = np.asarray(arr, dtype=np.float64)
                sums = arr.sum(axis=1)
                if (
                    not np.isfinite(arr).all()
                    or (arr < 0).any()
                    or not np.all((np.abs(sums - 1) < 1e-8) | (sums == 0))
                ):
                    raise ModelError(
                        f"TabularPolicy: probabilities for {path!r} must be rows summing to 1 (or 0)"
                    )
            self._tables[path] = arr
        self._fallback: dict[str, tuple[str, ...]] = {}
        for path in graph.paths():
            if path in self._tables:
                self._fallback.setdefault(path[-1], path)
        for path in self._tables:
            self._fallback.setdefault(path[-1], path)

    # ---- construction ------------------------------------------------------------------------
    @classmethod
    def from_policy(cls, policy: HierarchicalPolicy, graph: Any = None) -> TabularPolicy:
        """Tabulate ``policy`` on every call path of its graph (``graph`` defaults to ``policy.graph``)."""
        g = graph if graph is not None else getattr(policy, "graph", None)
        if g is None:
            raise ModelTypeError("TabularPolicy.from_policy needs a graph (policy.graph is missing)")
        S = g.mdp.n_states
        det = bool(getattr(policy, "deterministic", False))
        tables: dict[tuple[str, ...], np.ndarray] = {}
        for path in g.paths():
            caller = g[path[-1]]
            live = np.flatnonzero(caller.active)
            if det:
                col = np.full(S, -1, dtype=np.int64)
                if live.size:
                    col[live] = np.asarray(policy.choices(path, live), dtype=np.int64)
                tables[path] = col
            else:
                C = len(caller.children)
                probs = np.zeros((S, C))
                pos = {c: j for j, c in enumerate(caller.children)}
                for s in live.tolist():
                    for child, p in policy.probabilities(path, s).items():
                        if child not in pos:
                            raise ExecutionError(f"subtask {caller.name!r} has no child {child!r}")
                        probs[s, pos[child]] += p
                tables[path] = probs
        return cls(g, choices=tables) if det else cls(g, probabilities=tables)

    # ---- access --------------------------------------------------------------------------------
    @property
    def tables(self) -> dict[tuple[str, ...], np.ndarray]:
        """The tables, path -> (S,) child columns or (S, C) probabilities (read-only views)."""
        out = {}
        for k, v in self._tables.items():
            view = v.view()
            view.flags.writeable = False
            out[k] = view
        return out

    def _table(self, stack: Sequence[str]) -> tuple[tuple[str, ...], np.ndarray]:
        st = tuple(stack)
        hit = self._tables.get(st)
        if hit is not None:
            return st, hit
        if not st:
            raise ExecutionError("the call stack is empty: it must hold at least the root subtask")
        alt = self._fallback.get(st[-1])
        if alt is None:
            raise ExecutionError(f"TabularPolicy has no table for caller {st[-1]!r} (stack {st!r})")
        return st, self._tables[alt]

    def act(self, stack: Sequence[str], state: State | Sequence[Hashable] | int) -> str:
        """Return the child the caller ``stack[-1]`` picks at ``state`` (the likeliest when stochastic)."""
        st, table = self._table(stack)
        s = self._state_index(state)
        kids = self.graph[st[-1]].children
        if self.deterministic:
            c = int(table[s])
        else:
            c = int(np.argmax(table[s])) if table[s].sum() > 0 else -1
        if c < 0:
            raise ExecutionError(
                f"subtask {st[-1]!r} is terminal at {self.graph.mdp.space.state(s)!r}: no choice"
            )
        return kids[c]

    def probabilities(
        self, stack: Sequence[str], state: State | Sequence[Hashable] | int
    ) -> Mapping[str, float]:
        """Return the caller's distribution over its children at ``state``."""
        if self.deterministic:
            return {self.act(stack, state): 1.0}
        st, table = self._table(stack)
        s = self._state_index(state)
        kids = self.graph[st[-1]].children
        row = table[s]
        if row.sum() <= 0:
            raise ExecutionError(
                f"subtask {st[-1]!r} is terminal at {self.graph.mdp.space.state(s)!r}: no choice"
            )
        return {kids[j]: float(p) for j, p in enumerate(row) if p > 0}

    def choices(self, stack: Sequence[str], states: np.ndarray) -> np.ndarray:
        """Chosen child columns of many full states at once, int64 ``(n,)``."""
        if not self.deterministic:
            raise ExecutionError("choices() is for deterministic policies; use probabilities()")
        st, table = self._table(stack)
        cols = table[np.asarray(states, dtype=np.int64)].astype(np.int64)
        if (cols < 0).any():
            s = int(np.asarray(states)[np.flatnonzero(cols < 0)[0]])
            raise ExecutionError(
                f"subtask {st[-1]!r} is terminal at {self.graph.mdp.space.state(s)!r}: no choice"
            )
        return cols
