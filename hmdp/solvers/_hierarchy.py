"""Model-based MAXQ: the recursively optimal solution of a task graph (Dietterich 2000).

Every subtask ``i`` is an SMDP over its own (abstract) active states, solved children
first. Its actions are its children:

- a primitive action ``a``: reward ``R(s, a)``, weights ``W(s, a, s') = gamma T(s, a, s')``;
- a child subtask ``g`` (a macro action): reward ``V(g, s)``, the expected discounted reward
  the child's policy collects until the call returns, and weights
  ``W(s, g, s') = E[gamma^N 1{exit = s'}]``, the child's discounted exit kernel under its
  policy (rows sum to less than 1).

so ``Q(i, s, a) = V(a, s) + C(i, s, a)`` with ``C(i, s, a) = sum_s' W(s, a, s') V(i, s')``
and ``V(i, s) = max_a Q(i, s, a)``: the MAXQ decomposition, solved by the value iteration
kernels of :mod:`hmdp.solvers` on the weight form (:class:`~hmdp.SMDP`). Terminal
(exit) states hold the subtask's pseudo-reward, which shapes its own policy only: the
value passed up to the parents (``V(g, s)`` above) is the real expected reward of the
chosen policy, evaluated exactly, without the pseudo-reward.

Where calls end (what the executor does)
----------------------------------------
A call of ``g`` ends as soon as the state is terminal for ``g`` (its predicate or an MDP
terminal state) or for any subtask above it on the stack. The exit kernel of ``g`` is
therefore a property of ``g`` *in a calling context*. The solver decides, from the model,
whether any caller's termination can interrupt ``g`` (a primitive transition, taken while
both run, into a state where the caller ends but ``g`` does not; see
``hmdp.abstraction._check``). If not, ``g`` has one solution shared by all its callers
(MAXQ's usual case: Taxi's Nav under Get and under Put). If so, ``g`` is solved in that
context with the callers' terminal states added to its own, where it collects no
pseudo-reward; its policy then depends on the call path, and :class:`SolvedPolicy` looks
the path up. Either way the solver's model of a call ends exactly where the executor
ends it, so the executed value of :attr:`HierarchySolution.policy` equals the solved value.

Abstraction
-----------
With ``abstraction=True`` each subtask works on the projection of its active states onto
its kept variables, one representative full state per abstract state (safe when the
conditions of ``hmdp.abstraction._check`` hold; ``check=True`` tests them first and
raises :class:`~hmdp.AbstractionError`). Dropped variables that the subtask never
changes carry through the call: exits are stored with those variables zeroed
(``exit_keys``) and shifted back to the caller's values.

Solving fast
------------
Most states of a subtask with macro children are never the *successor* of another
state: a macro jumps to a handful of exit states. The solver runs value iteration only
on the states that are (``Z``), then gets every other state in closed form: with a
self-loop of weight ``w`` (an illegal ``pickup`` that stays put), the fixed point of
``V = max_a (alpha_a + w_a V)`` is ``max_a alpha_a / (1 - w_a)``. The same split gives the
exact evaluation of the greedy policy and its exit kernel with one sparse LU
factorization on ``Z`` (one right-hand side at a time: multi-column triangular solves go
through threaded BLAS, which is slow on a busy machine). Small subtasks of the same height in
the graph (the 16 Nav bindings of a 50 x 50 Taxi) are solved together as one
block-diagonal SMDP, on one numba thread below 200,000 states. Value iteration uses
Gauss-Seidel sweeps in breadth-first order from the exits (a navigation subtask converges
in a few sweeps, not its diameter), and each model's rows are gathered from the flat model
and the children's exit kernels by numba kernels (``_hkernels``) straight into CSR order.

Exactness: every value is exact, with or without abstraction. With abstraction, the
conditions are checked on the states reachable from ``mdp.initial``; the active states
outside that scope (gymnasium's Taxi keeps 96 of them: the passenger at its destination,
the taxi elsewhere, where the abstraction is unsafe) are solved again on full states, on
their forward closure, by the same solver without abstraction (on first use of their
values or policy, or at once with ``outside="solve"``; :class:`HierarchySolution`), and
:class:`SolvedPolicy` uses those full-state solutions there. The returned ``values`` are
the exact values of the returned (greedy) policy, within the value-iteration tolerance of
the recursively optimal ones.

The safety check and the abstract state sets (fibers, representatives) are properties of
the model and the graph: they are computed on a graph's first solve (``timings["check"]``)
and reused by later solves of the same graph (CHIRL's re-solves with learned rewards).

References
----------
T. G. Dietterich, "Hierarchical Reinforcement Learning with the MAXQ Value Function
Decomposition", JAIR 13, 227-303, 2000 (sections 3-5).
R. S. Sutton, D. Precup, S. Singh, "Between MDPs and semi-MDPs", Artificial Intelligence
112, 181-211, 1999.
"""

from __future__ import annotations

import logging
import time
import weakref
from collections.abc import Hashable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from hmdp._errors import (
    AbstractionError,
    ExecutionError,
    HMDPError,
    ModelError,
    ModelTypeError,
    TaskGraphError,
)
from hmdp._hpolicy import HierarchicalPolicy
from hmdp._smdp import SMDP
from hmdp._space import State
from hmdp.abstraction._check import Analyzer, Node, describe_violations
from hmdp.abstraction._projection import Projection
from hmdp.solvers import _hkernels as _hk
from hmdp.solvers._flat import value_iteration
from hmdp.taskgraph._graph import TaskGraph

__all__ = ["HierarchySolution", "SolvedPolicy", "SubtaskSolution", "solve_hierarchy"]

logger = logging.getLogger("hmdp.solvers")

#: subtask SMDPs with fewer states are swept on one thread
_PARALLEL_STATES = 200_000
#: subtask SMDPs are solved by Gauss-Seidel sweeps, visiting states by distance to the exits: a
#: navigation subtask (a shortest path to its exit) converges in a few sweeps instead of its diameter
_VI_METHOD = "gauss-seidel"
#: sibling subtask SMDPs with more states than this in all are solved one by one, not combined
_COMBINE_STATES = 50_000
#: kernel entries below this are dropped (weights are at most 1)
_KERNEL_EPS = 1e-15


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
    smdp: SMDP  # [n + n_exit states, C actions] the abstract SMDP, macro rows = child exit kernels
    exit_keys: np.ndarray  # [n_exit] int64 full index of each exit with the invariant variables zeroed
    values: np.ndarray  # [n] float64 real value of the policy (no pseudo-reward): what callers see
    objective: np.ndarray  # [n] float64 value including pseudo-rewards (what the subtask maximises)
    q: np.ndarray  # [n, C] float64 objective Q(i, s, a); -inf where the child cannot be called
    child_values: np.ndarray  # [n, C] float64 V(a, s): expected reward of a primitive, V(child) of a macro
    c: np.ndarray  # [n, C] float64 completion C(i, s, a) = q - child_values; -inf where not callable
    policy: np.ndarray  # [n] int64 chosen child column
    exit_kernel: sp.csr_matrix | None  # [n, n_exit] E[gamma^N 1{exit}] under policy (None for the root)
    interrupted: bool  # True when a caller's termination can end this subtask's calls
    iterations: int  # value-iteration sweeps
    converged: bool

    @property
    def n_states(self) -> int:
        """Number of active abstract states n."""
        return int(self.states.shape[0])

    @property
    def stored_values(self) -> int:
        """Number of stored completion values C(i, s, a): active abstract states x callable children."""
        return int(self.smdp.available[: self.n_states].sum())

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


# ---- the solve --------------------------------------------------------------------------------------
def solve_hierarchy(
    graph: TaskGraph,
    abstraction: bool = True,
    *,
    check: bool = True,
    rewards: Mapping[str | tuple[str, ...], np.ndarray] | None = None,
    terminal_rewards: Mapping[str | tuple[str, ...], np.ndarray] | None = None,
    tol: float = 1e-9,
    max_iter: int = 100_000,
    progress: bool = False,
    outside: str = "lazy",
) -> HierarchySolution:
    """Recursively optimal MAXQ solution of a task graph, children first.

    Parameters
    ----------
    graph : TaskGraph
    abstraction : bool
        Solve each subtask on its abstract states (True) or on full states (False; exact
        on every state, no safety conditions needed).
    check : bool
        With ``abstraction``, test the safe-abstraction conditions first and raise
        :class:`~hmdp.AbstractionError` on a violation (``check=False`` trusts them).
    rewards : mapping, optional
        Learned rewards (CHIRL): subtask name, or call path tuple for one context only, ->
        state reward ``r`` of shape ``(projection.size,)`` over that subtask's abstract
        space (``(S,)`` without abstraction). It replaces the model's reward of the
        subtask's *primitive* children: ``Q(x, a) = r(x) + sum_x' W(x, a, x') V(x')``;
        macro children keep ``V(child)``. Values passed up use the new rewards.
    terminal_rewards : mapping, optional
        Same keys and shapes: the value held at each exit state is ``rt(abstract exit)``
        instead of the pseudo-reward.
    tol : float
        Value-iteration tolerance per subtask (``||V - V*||_inf <= tol``).
    max_iter : int
        Value-iteration sweep limit per subtask.
    progress : bool
        Show a tqdm bar over the subtasks.
    outside : {"lazy", "solve"}
        With ``abstraction``, when to solve the active states that are not reachable from
        ``mdp.initial`` (outside the scope where the abstraction is checked, so possibly
        unsafe there) on full states: on first use of their values or policy (``"lazy"``)
        or now (``"solve"``). Either way every value is exact (see
        :class:`HierarchySolution`).

    Returns
    -------
    HierarchySolution
        ``.value(state)``, ``.values`` [S], ``.policy`` (a HierarchicalPolicy),
        ``.solutions`` (per call path), ``.stored_values``, ``.timings``.

    Raises
    ------
    AbstractionError
        When ``abstraction`` and ``check`` and an abstraction is unsafe on the model.
    """
    if not isinstance(graph, TaskGraph):
        raise ModelTypeError(f"graph must be a TaskGraph; got {type(graph).__name__}")
    if outside not in ("lazy", "solve"):
        raise ModelError(f"outside must be 'lazy' or 'solve'; got {outside!r}")
    t0 = time.perf_counter()
    checked = bool(abstraction) and bool(check)
    an, violations = _analysis(graph, bool(abstraction), checked)
    if checked:
        if violations:
            raise AbstractionError(
                f"{len(violations)} unsafe abstraction condition(s) (solve with check=False to solve anyway, "
                f"or abstraction=False):\n{describe_violations(violations)}"
            )
    t1 = time.perf_counter()
    overrides = _check_overrides(graph, an, rewards, "rewards")
    t_overrides = _check_overrides(graph, an, terminal_rewards, "terminal_rewards")
    n_jobs = _count_jobs(an, overrides, t_overrides)
    S = graph.mdp.n_states
    # states outside the checked scope (not reachable from mdp.initial) where the root is active: the
    # abstraction may be unsafe there; a full-state pass solves them (now or on first use)
    outside_mask = ~an.scope & ~graph.root.terminal if abstraction else np.zeros(S, dtype=bool)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=n_jobs, desc="solve_hierarchy", unit="subtask")
    solutions, timing = _solve_all(graph, an, overrides, t_overrides, checked, tol, max_iter, bar)
    if bar is not None:
        bar.close()
    root_sol = solutions[(graph.root.name,)]
    rows = root_sol.index(np.arange(S, dtype=np.int64))
    values = np.where(rows >= 0, root_sol.values[np.maximum(rows, 0)], 0.0)
    final = {id(sol): sol for sol in solutions.values()}
    stored: dict[str, int] = {}
    for sol in final.values():
        stored[sol.name] = stored.get(sol.name, 0) + sol.stored_values
    stored = {t.name: stored[t.name] for t in graph.subtasks if t.name in stored}
    t2 = time.perf_counter()
    timings = {"check": t1 - t0, "build": timing["build"], "solve": timing["solve"], "total": t2 - t0}
    logger.info(
        "solve_hierarchy: %d subtask solutions, %d stored values, check %.3fs, build %.3fs, solve %.3fs",
        len(final),
        sum(stored.values()),
        timings["check"],
        timings["build"],
        timings["solve"],
    )
    lazy = None
    if outside_mask.any():
        lazy = _OutsidePass(
            graph,
            outside_mask,
            values,
            timings,
            _to_full(an, overrides),
            _to_full(an, t_overrides),
            tol,
            max_iter,
        )
        if outside == "solve":
            lazy.run()
    return HierarchySolution(
        graph=graph,
        _scope_values=values,
        policy=SolvedPolicy(graph, solutions, lazy),
        solutions=solutions,
        stored_values=stored,
        abstraction=bool(abstraction),
        _converged=all(s.converged for s in final.values()),
        timings=timings,
        _outside=lazy,
    )


class _OutsidePass:
    """The full-state solve of the states outside the abstraction's checked scope (run once, on demand).

    It solves the hierarchy without abstraction on the forward closure of those states
    (closed under every action, so the restricted full-state solve is exact there) and
    writes the root values of the outside states into the solution's value array.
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
    ) -> None:
        self.graph, self.mask, self.values, self.timings = graph, mask, values, timings
        self.overrides, self.t_overrides, self.tol, self.max_iter = overrides, t_overrides, tol, max_iter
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
        sols, _ = _solve_all(
            graph, an, self.overrides, self.t_overrides, False, self.tol, self.max_iter, None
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


#: per graph, (abstraction, checked) -> (Analyzer with its fibers, violations): the safety check and the
#: abstract state sets are properties of the model and the graph, computed once and reused by every solve
_ANALYSES: weakref.WeakKeyDictionary[TaskGraph, dict[tuple[bool, bool], tuple[Analyzer, list[Any]]]] = (
    weakref.WeakKeyDictionary()
)


def _analysis(graph: TaskGraph, abstraction: bool, checked: bool) -> tuple[Analyzer, list[Any]]:
    """Return the graph's (cached) Analyzer and, when ``checked``, its abstraction violations."""
    per_graph = _ANALYSES.setdefault(graph, {})
    hit = per_graph.get((abstraction, checked))
    if hit is None:
        an = Analyzer(graph, abstraction=abstraction)
        violations: list[Any] = []
        if checked:
            for key in an.order:
                violations.extend(an.violations(an.nodes[key]))
        for node in an.nodes.values():
            an.fibers(node, full_check=checked)
        hit = (an, violations)
        if not violations:  # an unsafe graph raises; nothing worth keeping
            per_graph[(abstraction, checked)] = hit
    return hit


def _count_jobs(
    an: Analyzer, overrides: Mapping[Any, np.ndarray], t_overrides: Mapping[Any, np.ndarray]
) -> int:
    """Count the distinct subtask solves (for the progress bar)."""
    keys = set()
    for path, key in an.path_key.items():
        keys.add((key, id(_override(dict(overrides), path)), id(_override(dict(t_overrides), path))))
    return len(keys)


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


def _solve_all(
    graph: TaskGraph,
    an: Analyzer,
    overrides: Mapping[Any, np.ndarray],
    t_overrides: Mapping[Any, np.ndarray],
    checked: bool,
    tol: float,
    max_iter: int,
    bar: Any,
) -> tuple[dict[tuple[str, ...], SubtaskSolution], dict[str, float]]:
    """Solve every calling context of ``an``, children first; return (path -> solution, timings)."""
    # plan: one job per distinct (context, overrides, children's jobs); paths share jobs
    jobs: dict[tuple[Any, ...], _Job] = {}
    path_job: dict[tuple[str, ...], tuple[Any, ...]] = {}

    def plan(path: tuple[str, ...]) -> tuple[tuple[Any, ...], int]:
        key = an.path_key[path]
        node = an.nodes[key]
        kids: dict[str, tuple[Any, ...]] = {}
        height = 0
        for g in node.task.subtask_children:
            kids[g], h = plan((*path, g))
            height = max(height, h + 1)
        r = _override(dict(overrides), path)
        rt = _override(dict(t_overrides), path)
        mkey = (key, id(r), id(rt), tuple(kids[g] for g in node.task.subtask_children))
        job = jobs.get(mkey)
        if job is None:
            job = _Job(node=node, kids=kids, reward=r, terminal_reward=rt, height=height)
            jobs[mkey] = job
        job.paths.append(path)
        path_job[path] = mkey
        return mkey, height

    plan((graph.root.name,))
    timing = {"build": 0.0, "solve": 0.0}
    solved: dict[tuple[Any, ...], SubtaskSolution] = {}
    for height in range(max(j.height for j in jobs.values()) + 1):
        level = [(k, j) for k, j in jobs.items() if j.height == height]
        tb = time.perf_counter()
        built = []
        for _, job in level:
            an.fibers(job.node, full_check=checked)
            kid_sols = {g: solved[m] for g, m in job.kids.items()}
            built.append(_build_node(graph, an, job.node, kid_sols, job.reward, job.terminal_reward))
        ts = time.perf_counter()
        policies, iterations, converged, batch = _optimal_batch([b.smdp for b in built], tol, max_iter)
        needs = [any(len(p) > 1 for p in job.paths) for _, job in level]
        evals: list[Any] = [None] * len(level)
        if batch is not None:
            evals = _evaluate_batch(batch, policies, any(needs), [b.node.task.name for b in built])
        for (mkey, job), b, pol, it, conv, need_kernel, ev in zip(
            level, built, policies, iterations, converged, needs, evals, strict=True
        ):
            if ev is not None and not need_kernel:
                ev = (ev[0], ev[1], None)
            solved[mkey] = _finish_node(b, job, pol, it, conv, need_kernel, ev)
            if bar is not None:
                bar.update(1)
        te = time.perf_counter()
        timing["build"] += ts - tb
        timing["solve"] += te - ts
    return {path: solved[m] for path, m in path_job.items()}, timing


def _check_overrides(
    graph: TaskGraph, an: Analyzer, given: Mapping[Any, np.ndarray] | None, what: str
) -> dict[Any, np.ndarray]:
    if given is None:
        return {}
    if not isinstance(given, Mapping):
        raise ModelTypeError(f"{what} must be a mapping from subtask names (or call paths) to arrays")
    out: dict[Any, np.ndarray] = {}
    for key, r in given.items():
        if isinstance(key, str):
            task = graph.subtask(key)
        elif isinstance(key, tuple) and key in an.path_key:
            task = graph.subtask(key[-1])
        else:
            raise TaskGraphError(f"{what}: unknown subtask or call path {key!r}")
        size = an.projection(task).size
        arr = np.array(r, dtype=np.float64)
        if arr.shape != (size,):
            raise ModelError(
                f"{what}[{key!r}] must have shape ({size},) (the abstract space of {task.name!r}); "
                f"got {arr.shape}"
            )
        if not np.isfinite(arr).all():
            raise ModelError(f"{what}[{key!r}] has non-finite entries")
        out[key] = arr
    return out


def _override(table: dict[Any, np.ndarray], path: tuple[str, ...]) -> np.ndarray | None:
    hit = table.get(path)
    return table.get(path[-1]) if hit is None else hit


def _shift(an: Analyzer, names: Sequence[str], idx: np.ndarray) -> np.ndarray:
    """``sum_v code_v(idx) * radix_v`` over the named variables."""
    out = np.zeros(idx.shape, dtype=np.int64)
    space = an.space
    for v in names:
        p = space.position(v)
        out += ((idx // space.radix[p]) % space.shape[p]) * space.radix[p]
    return out


def _build_node(
    graph: TaskGraph,
    an: Analyzer,
    node: Node,
    kids: Mapping[str, SubtaskSolution],
    reward: np.ndarray | None,
    terminal_reward: np.ndarray | None,
) -> _Built:
    """Build the abstract SMDP of one subtask: active abstract states, then its exits."""
    task = node.task
    mdp = graph.mdp
    proj, reps, lookup, states = node.projection, node.reps, node.lookup, node.states
    if (
        proj is None or reps is None or lookup is None or states is None
    ):  # pragma: no cover - fibers() fills them
        raise HMDPError(f"internal: subtask {task.name!r} has no fibers")
    E = node.terminal
    n = int(reps.size)
    C = len(task.children)
    A = mdp.n_actions
    T = mdp.transitions
    R = np.zeros((n, C))
    avail = np.zeros((n, C), dtype=bool)
    parts_x: list[np.ndarray] = []
    parts_j: list[np.ndarray] = []
    parts_s: list[np.ndarray] = []
    parts_w: list[np.ndarray] = []
    reps_c = np.ascontiguousarray(reps, dtype=np.int64)
    for j, k in enumerate(task.children):
        if graph.is_primitive(k):
            a = graph.primitive_index(k)
            av = mdp.available[reps, a]
            avail[:, j] = av
            R[:, j] = mdp.rewards[reps, a] if reward is None else reward[states]
            src, succ, w = _hk.primitive_entries(
                T.indptr, T.indices, T.data, A, int(a), float(mdp.gamma), reps_c
            )
        else:
            sol = kids[k]
            child = graph.subtask(k)
            K = sol.exit_kernel
            if K is None:  # pragma: no cover - only the root has no kernel
                raise HMDPError(f"internal: child {k!r} has no exit kernel")
            space = an.space
            inv_pos = [space.position(v) for v in sol.invariant]
            src, succ, w, bad = _hk.macro_entries(
                reps_c,
                an.phi(sol.projection),
                child.terminal,
                sol.lookup,
                sol.values,
                K.indptr.astype(np.int64, copy=False),
                K.indices,
                K.data,
                sol.exit_keys,
                np.asarray([space.radix[p] for p in inv_pos], dtype=np.int64),
                np.asarray([space.shape[p] for p in inv_pos], dtype=np.int64),
                j,
                R,
                avail,
            )
            if bad >= 0:  # pragma: no cover - a callable child is active for its solution
                raise HMDPError(
                    f"internal: child {k!r} of {task.name!r} has no row for state {int(reps[bad])}"
                )
        parts_x.append(src)
        parts_s.append(succ)
        parts_w.append(w)
        parts_j.append(np.full(parts_x[-1].size, j, dtype=np.int64))
    ex = np.concatenate(parts_x)
    ej = np.concatenate(parts_j)
    es = np.concatenate(parts_s)
    ew = np.concatenate(parts_w)
    is_exit = E[es]
    target = np.empty(es.size, dtype=np.int64)
    act = ~is_exit
    target[act] = lookup[an.phi(proj)[es[act]]] if not proj.is_identity else lookup[es[act]]
    if (target[act] < 0).any():  # pragma: no cover - successors of active states are active or exits
        s = int(es[act][np.flatnonzero(target[act] < 0)[0]])
        raise HMDPError(f"internal: subtask {task.name!r}: successor {s} has no abstract row")
    keys = es[is_exit] - _shift(an, node.invariant, es[is_exit])
    exit_keys, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    ne = int(exit_keys.size)
    target[is_exit] = n + inverse
    exit_full = es[is_exit][first]
    if terminal_reward is not None:
        ids = an.phi(proj)[exit_full] if not proj.is_identity else exit_full
        tv = terminal_reward[ids]
    else:
        tv = np.where(task.terminal[exit_full], task.pseudo_rewards[exit_full], 0.0)
    N = n + ne
    # CSR by a counting sort of the row ids (entries keep their order within a row; no (row, column)
    # pair repeats, so nothing needs summing)
    indptr, indices, weights = _hk.rows_to_csr(ex * C + ej, target, ew, N * C)
    term = np.zeros(N, dtype=bool)
    term[n:] = True
    tvals = np.zeros(N)
    tvals[n:] = tv
    smdp = SMDP(
        indptr=indptr,
        indices=indices,
        weights=weights,
        rewards=np.ascontiguousarray(np.vstack([R, np.zeros((ne, C))])),
        terminal=term,
        terminal_values=tvals,
        available=np.vstack([avail, np.zeros((ne, C), dtype=bool)]),
    )
    return _Built(node=node, smdp=smdp, n=n, rewards=R, available=avail, exit_keys=exit_keys.astype(np.int64))


@dataclass(eq=False)
class _Job:
    node: Node
    kids: dict[str, tuple[Any, ...]]
    reward: np.ndarray | None
    terminal_reward: np.ndarray | None
    height: int
    paths: list[tuple[str, ...]] = field(default_factory=list)


@dataclass(frozen=True, eq=False)
class _Built:
    node: Node
    smdp: SMDP
    n: int
    rewards: np.ndarray  # [n, C]
    available: np.ndarray  # [n, C]
    exit_keys: np.ndarray  # [n_exit]


def _finish_node(
    b: _Built,
    job: _Job,
    policy: np.ndarray,
    iterations: int,
    converged: bool,
    need_kernel: bool,
    evaluated: tuple[np.ndarray, np.ndarray, sp.csr_matrix | None] | None = None,
) -> SubtaskSolution:
    """Exact evaluation of the chosen policy (unless given), its Q / C tables and exit kernel."""
    node, smdp, n = b.node, b.smdp, b.n
    task = node.task
    C = len(task.children)
    R, avail = b.rewards, b.available
    tvals = smdp.terminal_values
    if evaluated is None:
        evaluated = _evaluate(smdp, n, C, policy, need_kernel, task.name)
    real, objective, kernel = evaluated
    v_full = np.concatenate([objective, tvals[n:]])
    q = (R.reshape(-1) + (smdp.weight_matrix() @ v_full)[: n * C]).reshape(n, C)
    q[~avail] = -np.inf
    cvals = np.where(avail, q - R, -np.inf)
    logger.debug(
        "subtask %s: %d abstract states, %d exits, %d sweeps", task.name, n, smdp.n_states - n, iterations
    )
    if node.projection is None or node.states is None or node.reps is None or node.lookup is None:
        raise HMDPError(f"internal: subtask {task.name!r} has no fibers")  # pragma: no cover
    return SubtaskSolution(
        name=task.name,
        paths=tuple(job.paths),
        children=task.children,
        projection=node.projection,
        states=node.states,
        representatives=node.reps,
        lookup=node.lookup,
        invariant=node.invariant,
        smdp=smdp,
        exit_keys=b.exit_keys,
        values=real,
        objective=objective,
        q=q,
        child_values=R,
        c=cvals,
        policy=policy,
        exit_kernel=kernel,
        interrupted=node.interrupted,
        iterations=iterations,
        converged=converged,
    )


@dataclass(frozen=True, eq=False)
class _Batch:
    """Block-diagonal union of sibling SMDPs: every block's active states first, then every exit."""

    smdp: SMDP
    act: np.ndarray  # [B + 1] offsets of each block's active states
    ex: np.ndarray  # [B + 1] offsets of each block's exits (after all active states)
    n_actions: int


def _combine(smdps: Sequence[SMDP], ns: Sequence[int]) -> _Batch:
    """Block-diagonal union of SMDPs whose first ``ns[b]`` states are active (actions padded)."""
    Cm = max(m.n_actions for m in smdps)
    act = np.cumsum([0, *ns]).astype(np.int64)
    ex = np.cumsum([0, *(m.n_states - n for m, n in zip(smdps, ns, strict=True))]).astype(np.int64)
    n_act = int(act[-1])
    N = n_act + int(ex[-1])
    rows, cols, data = [], [], []
    rewards = np.zeros((N, Cm))
    available = np.zeros((N, Cm), dtype=bool)
    terminal = np.zeros(N, dtype=bool)
    tvals = np.zeros(N)
    for i, (m, n) in enumerate(zip(smdps, ns, strict=True)):
        C = m.n_actions
        perm = np.concatenate(
            [act[i] + np.arange(n, dtype=np.int64), n_act + ex[i] + np.arange(m.n_states - n, dtype=np.int64)]
        )
        r = np.repeat(np.arange(m.n_states * C, dtype=np.int64), np.diff(m.indptr))
        rows.append(perm[r // C] * Cm + r % C)
        cols.append(perm[m.indices])
        data.append(m.weights)
        rewards[perm, :C] = m.rewards
        available[perm, :C] = m.available
        terminal[perm] = m.terminal
        tvals[perm] = m.terminal_values
    indptr, indices, weights = _hk.rows_to_csr(
        np.concatenate(rows), np.concatenate(cols), np.concatenate(data), N * Cm
    )
    smdp = SMDP(
        indptr=indptr,
        indices=indices,
        weights=weights,
        rewards=rewards,
        terminal=terminal,
        terminal_values=tvals,
        available=available,
    )
    return _Batch(smdp=smdp, act=act, ex=ex, n_actions=Cm)


def _optimal_batch(
    smdps: Sequence[SMDP], tol: float, max_iter: int
) -> tuple[list[np.ndarray], list[int], list[bool], _Batch | None]:
    """Greedy-optimal policies of independent SMDPs, solved together as one block-diagonal SMDP.

    Small SMDPs (the Nav bindings) share one solve (the returned batch, reused for their
    exact evaluation); large ones are solved one by one, where copying them into one
    block-diagonal SMDP would cost more than it saves.
    """
    ns = [int((~m.terminal).sum()) for m in smdps]
    if len(smdps) == 1 or sum(m.n_states for m in smdps) > _COMBINE_STATES:
        pols, its, convs = [], [], []
        for m, n in zip(smdps, ns, strict=True):
            pol, it, conv = _optimal(m, tol, max_iter)
            pols.append(pol[:n].astype(np.int64))
            its.append(it)
            convs.append(conv)
        return pols, its, convs, None
    batch = _combine(smdps, ns)
    policy, it, conv = _optimal(batch.smdp, tol, max_iter)
    out = [policy[batch.act[i] : batch.act[i + 1]].astype(np.int64) for i in range(len(smdps))]
    return out, [it] * len(smdps), [conv] * len(smdps), batch


def _evaluate_batch(
    batch: _Batch, policies: Sequence[np.ndarray], need_kernel: bool, names: Sequence[str]
) -> list[tuple[np.ndarray, np.ndarray, sp.csr_matrix | None]]:
    """:func:`_evaluate` of every block of a batch at once (one factorization), split per block."""
    n = int(batch.act[-1])
    real, objective, kernel = _evaluate(
        batch.smdp, n, batch.n_actions, np.concatenate(policies), need_kernel, ", ".join(names)
    )
    out = []
    for i in range(len(policies)):
        a0, a1, e0, e1 = int(batch.act[i]), int(batch.act[i + 1]), int(batch.ex[i]), int(batch.ex[i + 1])
        k = None
        if kernel is not None:
            k = sp.csr_matrix(kernel[a0:a1][:, e0:e1])
            k.sort_indices()
        out.append((real[a0:a1], objective[a0:a1], k))
    return out


def _members(idx: np.ndarray, size: int) -> np.ndarray:
    """Sorted distinct values of ``idx`` (all in [0, size)), by a mask: O(size + len(idx))."""
    m = np.zeros(size, dtype=bool)
    m[idx] = True
    return np.flatnonzero(m)


def _threads(n_states: int) -> int | None:
    """One numba thread for small SMDPs (thread start-up and contention outweigh the work), else all."""
    return 1 if n_states < _PARALLEL_STATES else None


def _split_self(W: sp.csr_matrix, C: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-entry mask of self-loops (row's state == column) and per-row self weight."""
    rows = np.repeat(np.arange(W.shape[0], dtype=np.int64), np.diff(W.indptr))
    is_self = W.indices == rows // C
    wself = np.bincount(rows[is_self], weights=W.data[is_self], minlength=W.shape[0])
    return is_self, wself


def _optimal(smdp: SMDP, tol: float, max_iter: int) -> tuple[np.ndarray, int, bool]:
    """Greedy-optimal action of every state (terminal states: 0).

    Value iteration runs on the states that are successors of *other* states (plus the
    terminal ones); every other state follows in closed form from them (module docstring).
    """
    N, C = smdp.n_states, smdp.n_actions
    W = smdp.weight_matrix()
    active = ~smdp.terminal
    is_self, wself = _split_self(W, C)
    others = W.indices[~is_self]
    Z = _members(others[active[others]], N)
    n_active = int(active.sum())
    use_split = n_active > 256 and Z.size < 0.5 * n_active and (wself < 1.0 - 1e-12).all()
    if not use_split:
        res = value_iteration(smdp, tol=tol, max_iter=max_iter, method=_VI_METHOD, n_threads=_threads(N))
        return np.where(active, res.policy, 0).astype(np.int64), res.iterations, res.converged
    keep = np.zeros(N, dtype=bool)
    keep[Z] = True
    keep |= smdp.terminal
    ids = np.flatnonzero(keep)
    Wns = sp.csr_matrix((np.where(is_self, 0.0, W.data), W.indices, W.indptr), shape=W.shape)
    if not Z.size:  # no state is another's successor: every value is in closed form
        v = np.where(smdp.terminal, smdp.terminal_values, 0.0)
        q = ((smdp.rewards.reshape(-1) + Wns @ v) / (1.0 - wself)).reshape(N, C)
        q[~smdp.available] = -np.inf
        return np.where(active, np.argmax(q, axis=1), 0).astype(np.int64), 0, True
    pos = np.full(N, -1, dtype=np.int64)
    pos[ids] = np.arange(ids.size)
    rows = (ids[:, None] * C + np.arange(C)[None, :]).reshape(-1)
    sub = W[rows]
    subW = sp.csr_matrix((sub.data, pos[sub.indices], sub.indptr), shape=(ids.size * C, ids.size))
    subW.sort_indices()
    sub_smdp = SMDP(
        indptr=np.ascontiguousarray(subW.indptr, dtype=np.int64),
        indices=np.ascontiguousarray(subW.indices, dtype=np.int32),
        weights=np.ascontiguousarray(subW.data),
        rewards=np.ascontiguousarray(smdp.rewards[ids]),
        terminal=smdp.terminal[ids],
        terminal_values=smdp.terminal_values[ids],
        available=smdp.available[ids],
    )
    res = value_iteration(
        sub_smdp, tol=tol, max_iter=max_iter, method=_VI_METHOD, n_threads=_threads(ids.size)
    )
    v = np.zeros(N)
    v[ids] = res.values
    q = ((smdp.rewards.reshape(-1) + Wns @ v) / (1.0 - wself)).reshape(N, C)
    q[~smdp.available] = -np.inf
    return np.where(active, np.argmax(q, axis=1), 0).astype(np.int64), res.iterations, res.converged


def _evaluate(
    smdp: SMDP, n: int, C: int, policy: np.ndarray, need_kernel: bool, name: str
) -> tuple[np.ndarray, np.ndarray, sp.csr_matrix | None]:
    """Exact real value, objective value and exit kernel of a deterministic policy."""
    N = smdp.n_states
    ne = N - n
    r = smdp.rewards[np.arange(n), policy]
    tv = smdp.terminal_values[n:]
    in_ptr, in_cols, in_data, ex_ptr, ex_cols, ex_data, pself = _hk.policy_rows(
        smdp.indptr, smdp.indices, smdp.weights, n, C, np.ascontiguousarray(policy, dtype=np.int64)
    )
    Pin = sp.csr_matrix((in_data, in_cols, in_ptr), shape=(n, n))
    Pex = sp.csr_matrix((ex_data, ex_cols, ex_ptr), shape=(n, ne))
    Z = _members(in_cols.astype(np.int64), n)
    if Z.size >= 0.5 * n:
        Z = np.arange(n, dtype=np.int64)
    outside = np.ones(n, dtype=bool)
    outside[Z] = False
    if (pself >= 1.0 - 1e-12).any():
        s = int(np.flatnonzero(pself >= 1.0 - 1e-12)[0])
        raise ModelError(
            f"subtask {name!r}: its policy stays forever in abstract state row {s} (undiscounted self-loop); "
            f"its value is undefined"
        )
    ex_tv = Pex @ tv if ne else np.zeros(n)
    real = np.zeros(n)
    extra = np.zeros(n)
    KZ: sp.csr_matrix | None = None
    if Z.size:
        M = sp.csc_matrix(sp.diags(1.0 - pself[Z]) - Pin[Z][:, Z])
        try:
            lu = spla.splu(M)
        except RuntimeError as exc:
            raise ModelError(
                f"subtask {name!r}: its policy never leaves some states (singular evaluation system): {exc}"
            ) from exc
        real[Z] = lu.solve(np.ascontiguousarray(r[Z]))
        extra[Z] = lu.solve(np.ascontiguousarray(ex_tv[Z])) if ne else 0.0
        if need_kernel and ne:
            # one right-hand side at a time: multi-column triangular solves go through threaded BLAS,
            # which on a busy machine costs far more than the arithmetic
            B = Pex[Z].tocsc()
            kr: list[np.ndarray] = []
            kc: list[np.ndarray] = []
            kv: list[np.ndarray] = []
            for j in np.flatnonzero(np.diff(B.indptr)):
                x = lu.solve(B[:, [j]].toarray().ravel())
                keep = np.flatnonzero(np.abs(x) >= _KERNEL_EPS)
                kr.append(keep)
                kc.append(np.full(keep.size, j, dtype=np.int64))
                kv.append(x[keep])
            if kr:
                KZ = sp.csr_matrix(
                    (np.concatenate(kv), (np.concatenate(kr), np.concatenate(kc))), shape=(Z.size, ne)
                )
            else:
                KZ = sp.csr_matrix((Z.size, ne))
        elif need_kernel:
            KZ = sp.csr_matrix((Z.size, 0))
    out_idx = np.flatnonzero(outside)
    if out_idx.size:
        d = 1.0 - pself[out_idx]
        real[out_idx] = (r[out_idx] + (Pin @ real)[out_idx]) / d
        extra[out_idx] = (ex_tv[out_idx] + (Pin @ extra)[out_idx]) / d
    kernel: sp.csr_matrix | None = None
    if need_kernel:
        stacked = []
        if Z.size:
            stacked.append(KZ if KZ is not None else sp.csr_matrix((Z.size, ne)))
        if out_idx.size:
            Ko = Pex[out_idx]
            if Z.size and KZ is not None:
                Ko = Ko + (Pin[out_idx][:, Z] @ KZ)
            stacked.append(sp.diags(1.0 / (1.0 - pself[out_idx])) @ Ko)
        perm = np.concatenate([Z, out_idx])
        if not stacked:  # no active state (a subtask idle on the states solved)
            return real, real + extra, sp.csr_matrix((0, ne))
        kernel = sp.csr_matrix(sp.vstack(stacked, format="csr")[np.argsort(perm)])
        kernel.eliminate_zeros()
        kernel.sort_indices()
    return real, real + extra, kernel
