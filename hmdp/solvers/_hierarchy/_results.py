"""The results of :func:`~hmdp.solvers.solve_hierarchy`: per-context solutions, the policy, the whole.

:class:`SubtaskSolution` is one subtask's solved SMDP in one calling context (its model built
again on first use where the solve ran in working arrays), :class:`SolvedPolicy` the
recursively optimal hierarchical policy they form, and :class:`HierarchySolution` what the
solve returns: root values, solutions per call path, timings and the lazy full-state pass
over the states outside the abstraction's checked scope.
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.sparse as sp

from hmdp._errors import ExecutionError, TaskGraphError
from hmdp._hpolicy import HierarchicalPolicy
from hmdp._smdp import SMDP
from hmdp._space import State
from hmdp.abstraction._projection import Projection
from hmdp.solvers import _hkernels as _hk
from hmdp.taskgraph._graph import TaskGraph

if TYPE_CHECKING:
    from hmdp.solvers._hierarchy._build import _Recipe
    from hmdp.solvers._hierarchy._outside import _OutsidePass

__all__ = ["HierarchySolution", "SolvedPolicy", "SubtaskSolution"]


@dataclass(frozen=True, eq=False)
class SubtaskSolution:
    """The solved SMDP of one subtask in one calling context.

    Rows ``0 .. n-1`` of :attr:`smdp` are the subtask's active abstract states, the rows
    after them its exit states (terminal; their value is the pseudo-reward). Columns are
    the children, in :attr:`children` order.
    """

    name: str  # the subtask
    paths: tuple[tuple[str, ...], ...]  # the call paths (root first) that use this solution
    children: tuple[str, ...]  # [C] column order of q, c, child_values, policy
    projection: Projection  # full state -> abstract id (identity without abstraction)
    states: np.ndarray  # [n] int64 abstract ids of the active abstract states
    representatives: np.ndarray  # [n] int64 full state the abstract model was read from
    lookup: np.ndarray  # [projection.size] int64 SMDP row of each abstract id, -1 if not active
    invariant: tuple[str, ...]  # dropped variables the subtask never changes
    _model: SMDP | _Recipe = field(repr=False)  # the SMDP, or how to build it (:attr:`smdp`)
    exit_keys: np.ndarray  # [n_exit] int64 full index of each exit with the invariant variables zeroed
    values: np.ndarray  # [n] float64 real value of the policy (no pseudo-reward): what callers see
    objective: np.ndarray  # [n] float64 value including pseudo-rewards (what the subtask maximises)
    policy: np.ndarray  # [n] int64 chosen child column
    exit_kernel: sp.csr_matrix | None  # [n, n_exit] E[gamma^N 1{exit}] under policy (None for the root)
    interrupted: bool  # True when a caller's termination can end this subtask's calls
    iterations: int  # value-iteration sweeps
    converged: bool
    _stored: int = field(repr=False)  # stored_values, counted by the solve
    _tables: dict[str, Any] = field(default_factory=dict, repr=False)  # smdp, q and c, once computed

    @property
    def smdp(self) -> SMDP:
        """The abstract SMDP, ``[n + n_exit states, C actions]``; macro rows are the children's exit kernels.

        A re-solve that reuses a model's structure solves it in working arrays and builds this on
        first use (the same numbers: callers rarely read it, and at 680,000 states it is tens of
        MB a solve). Its ``indptr`` / ``indices`` are read-only and shared with the other solves'
        models where the subtask has subtask children; everything else is its own.
        """
        if isinstance(self._model, SMDP):
            return self._model
        hit = self._tables.get("smdp")
        if hit is None:
            hit = self._tables["smdp"] = self._model.build()
        return hit

    @property
    def child_values(self) -> np.ndarray:
        """``V(a, s)``, float64 [n, C]: a primitive's reward, a macro's ``V(child)``; 0 where not callable."""
        return self.smdp.rewards[: self.n_states]

    @property
    def q(self) -> np.ndarray:
        """Objective ``Q(i, s, a)``, float64 [n, C]; -inf where the child cannot be called."""
        return self._q_and_c()[0]

    @property
    def c(self) -> np.ndarray:
        """Completion ``C(i, s, a) = q - child_values``, float64 [n, C]; -inf where not callable."""
        return self._q_and_c()[1]

    def _q_and_c(self) -> tuple[np.ndarray, np.ndarray]:
        # computed on first use: a solve's callers read the values, policies and kernels only
        if "q" not in self._tables:
            n, m = self.n_states, self.smdp
            k = m._arrays  # the arrays behind the read-only fields (their kernel types)
            v = m.terminal_values.copy()
            v[:n] = self.objective
            q, c = _hk.q_table(
                k.indptr, k.indices, k.weights, self.child_values, k.available[:n], n, m.n_actions, v
            )
            self._tables["q"], self._tables["c"] = q, c
        return self._tables["q"], self._tables["c"]

    @property
    def n_states(self) -> int:
        """Number of active abstract states n."""
        return int(self.states.shape[0])

    @property
    def stored_values(self) -> int:
        """Number of stored completion values C(i, s, a): active abstract states x callable children."""
        return self._stored

    def index(self, states: np.ndarray | Sequence[int] | int) -> np.ndarray:
        """SMDP row of full flat states (-1 where the subtask is not active in this solution)."""
        idx = np.atleast_1d(np.asarray(states, dtype=np.int64))
        return self.lookup[self.projection.project(idx)]

    def exit_states(self, start: int) -> np.ndarray:
        """Full flat index of every exit for a call started at full state ``start``, shape (n_exit,)."""
        shift = 0
        sp_ = self.projection.full
        for v in self.invariant:
            p = sp_.position(v)
            shift += int((start // sp_.radix[p]) % sp_.shape[p]) * int(sp_.radix[p])
        return self.exit_keys + shift


class SolvedPolicy(HierarchicalPolicy):
    """The recursively optimal hierarchical policy of a :class:`HierarchySolution`.

    ``act(stack, state)`` uses the solution of the exact call path when it has one
    (contexts where a caller can interrupt), else the caller's first solution. At states
    outside the abstraction's checked scope (:attr:`HierarchySolution.outside`) it uses the
    full-state solutions (:attr:`HierarchySolution.fallback`) instead.
    """

    deterministic = True

    def __init__(
        self,
        graph: TaskGraph,
        solutions: Mapping[tuple[str, ...], SubtaskSolution],
        outside: _OutsidePass | None = None,
    ) -> None:
        super().__init__(graph)
        self._by_path = dict(solutions)
        self._by_name: dict[str, SubtaskSolution] = {}
        for path, sol in self._by_path.items():
            self._by_name.setdefault(path[-1], sol)
        # the full-state pass over the states outside the abstraction's checked scope (None: no such state)
        self._outside = outside

    def _solution(self, stack: Sequence[str], outside: bool = False) -> SubtaskSolution:
        st = tuple(stack)
        if outside and self._outside is not None:
            fb = self._outside.solutions()
            by_path, by_name = fb, {path[-1]: sol for path, sol in reversed(list(fb.items()))}
        else:
            by_path, by_name = self._by_path, self._by_name
        hit = by_path.get(st)
        if hit is None:
            self._check_stack(st)
            hit = by_name.get(st[-1])
            if hit is None:
                raise ExecutionError(f"no solution for subtask {st[-1]!r}")
        return hit

    def act(self, stack: Sequence[str], state: State | Sequence[Hashable] | int) -> str:
        """Return the child ``stack[-1]`` calls at ``state``; raise ExecutionError where it is terminal."""
        s = self._state_index(state)
        sol = self._solution(stack, self._outside is not None and bool(self._outside.mask[s]))
        row = int(sol.index(s)[0])
        if row < 0:
            raise ExecutionError(
                f"subtask {sol.name!r} is terminal at state {s} {self.graph.mdp.space.state(s)!r} "
                f"(call stack {tuple(stack)!r}): it chooses nothing there"
            )
        return sol.children[int(sol.policy[row])]

    def choices(self, stack: Sequence[str], states: np.ndarray) -> np.ndarray:
        """Chosen child columns for many full states (vectorized); -1 where the caller is terminal."""
        idx = np.asarray(states, dtype=np.int64)
        sol = self._solution(stack)
        rows = sol.index(idx)
        out = np.where(rows >= 0, sol.policy[np.maximum(rows, 0)], -1)
        if self._outside is not None:
            far = self._outside.mask[idx]
            if far.any():
                fb = self._solution(stack, True)
                r2 = fb.index(idx[far])
                out[far] = np.where(r2 >= 0, fb.policy[np.maximum(r2, 0)], -1)
        return out


@dataclass(frozen=True, eq=False)
class HierarchySolution:
    """Result of :func:`solve_hierarchy`.

    With abstraction, the active states that are not reachable from ``mdp.initial``
    (:attr:`outside`) lie outside the scope where the abstraction conditions were checked,
    and the abstraction may be unsafe there (gymnasium's Taxi: the passenger already at its
    destination, the taxi elsewhere). Their values come from a second, full-state solve of
    the hierarchy over the forward closure of those states, exact like
    ``abstraction=False``; unless ``solve_hierarchy(outside="solve")`` ran it at once, it runs
    on first use: reading :attr:`values`, :meth:`value` or :meth:`values_at` at such a state,
    or asking :attr:`policy` there (``timings["outside"]`` then holds its seconds).
    """

    graph: TaskGraph
    _scope_values: np.ndarray  # [S] float64 root values; outside states filled by the full-state pass
    policy: SolvedPolicy  # the hierarchical policy (act(stack, state))
    solutions: Mapping[tuple[str, ...], SubtaskSolution]  # call path -> solution (shared where equal)
    stored_values: Mapping[str, int]  # subtask name -> stored C values (all its solutions)
    abstraction: bool
    _converged: bool  # every subtask's value iteration met its tolerance (abstract solve)
    timings: Mapping[str, float] = field(default_factory=dict)  # seconds: check, build, solve, outside, total
    _outside: _OutsidePass | None = None  # the full-state pass (None when no state is outside)

    @property
    def values(self) -> np.ndarray:
        """Root value of every flat state, float64 (S,) (0 where the root has ended); exact everywhere."""
        if self._outside is not None:
            self._outside.run()
        return self._scope_values

    @property
    def outside(self) -> np.ndarray:
        """Bool (S,): active states outside the abstraction's checked scope (solved on full states)."""
        if self._outside is None:
            return np.zeros(self.graph.mdp.n_states, dtype=bool)
        return self._outside.mask

    @property
    def fallback(self) -> Mapping[tuple[str, ...], SubtaskSolution]:
        """Call path -> full-state solution used at the :attr:`outside` states (runs the pass)."""
        return {} if self._outside is None else self._outside.solutions()

    @property
    def converged(self) -> bool:
        """True when every subtask's value iteration met its tolerance (the full-state pass's once run)."""
        if self._outside is not None and self._outside.done:
            return self._converged and self._outside.converged
        return self._converged

    @property
    def n_stored(self) -> int:
        """Total number of stored values (the MAXQ decomposition's table size)."""
        return int(sum(self.stored_values.values()))

    def values_at(self, states: np.ndarray | Sequence[int]) -> np.ndarray:
        """Root values at state indices, float64 (n,); runs the full-state pass only if one is outside."""
        idx = np.asarray(states, dtype=np.int64)
        if self._outside is not None and self._outside.mask[idx].any():
            self._outside.run()
        return self._scope_values[idx]

    def value(self, state: State | Sequence[Hashable] | int) -> float:
        """Root value of a full state (State, tuple of values or index)."""
        s = self.graph.mdp.state_index(state)
        return float(self.values_at(np.asarray([s]))[0])

    def solution(self, key: str | Sequence[str]) -> SubtaskSolution:
        """Return the solution for a call path (tuple, root first) or a subtask name (its first path)."""
        if isinstance(key, str):
            for path, sol in self.solutions.items():
                if path[-1] == key:
                    return sol
            raise TaskGraphError(f"unknown subtask {key!r}; subtasks: {', '.join(self.graph.names)}")
        hit = self.solutions.get(tuple(key))
        if hit is None:
            raise TaskGraphError(f"unknown call path {tuple(key)!r}; paths: {list(self.solutions)!r}")
        return hit
