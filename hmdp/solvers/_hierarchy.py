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
``V = max_a (alpha_a + w_a V)`` is ``max_a alpha_a / (1 - w_a)``. The greedy policy is
evaluated exactly on ``Z`` (its values and exit kernel), and one pass over the other
states, in row order, picks each one's action and evaluates it from ``Z``'s exact values
and kernel rows. An exact evaluation (on ``Z``, or on the whole model where most states
are successors) takes one pass, each state after its successors, when the policy's chain
is acyclic (navigation: shortest paths), and otherwise one sparse LU factorization (one
right-hand side at a time: multi-column triangular solves go through threaded BLAS, which
is slow on a busy machine). Small subtasks of the same height in the graph (the 16 Nav
bindings of a 50 x 50 Taxi) are solved together as one block-diagonal SMDP. Value
iteration is Gauss-Seidel in breadth-first order from the exits (a navigation subtask
converges in a few sweeps, not its diameter), with the start values and stopping rule of
``value_iteration(method="gauss-seidel")``, which it defers to for undiscounted models.

A model is built by numba kernels (``_hkernels``) in one pass over its rows in CSR order,
straight from the flat model and the children's exit kernels. What does not depend on
rewards is kept per calling context with the graph's analysis: each representative's row
in each child, the exit-key shifts, and the model's CSR pattern, which depends on the
children's kernels only through their sparsity patterns and exit keys. A later solve whose
children have the same patterns (the same model with other rewards, when every policy
still reaches the same exits) reuses that pattern and only gathers the new weights and
rewards; otherwise it builds afresh. Either way the model is built and solved in working
arrays kept with the pattern for the next solve (fresh memory costs a page fault per 4 KiB,
which on a busy machine outweighed the solve), and a :class:`SubtaskSolution` keeps only
what builds its model again: its :attr:`~SubtaskSolution.smdp` (and ``child_values``), Q
and C tables are computed on first use, with the same numbers.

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

import itertools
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
from hmdp.solvers._common import UNDISCOUNTED, not_converged, overflowed
from hmdp.solvers._flat import value_iteration
from hmdp.taskgraph._graph import TaskGraph

__all__ = ["HierarchySolution", "SolvedPolicy", "SubtaskSolution", "solve_hierarchy"]

logger = logging.getLogger("hmdp.solvers")

#: subtask SMDPs with fewer states are swept on one thread
_PARALLEL_STATES = 200_000
#: models with more active states than this solve value iteration on Z only (_solve_model)
_SPLIT_STATES = 256
#: subtask SMDPs are solved by Gauss-Seidel sweeps, visiting states by distance to the exits: a
#: navigation subtask (a shortest path to its exit) converges in a few sweeps instead of its diameter
_VI_METHOD = "gauss-seidel"
#: sibling subtask SMDPs with more states than this in all are solved one by one, not combined
_COMBINE_STATES = 50_000
#: kernel entries below this are dropped (weights are at most 1)
_KERNEL_EPS = 1e-15
#: exact evaluations by LU factor the policy's chain by groups of connected components of this many states
_LU_GROUP = 2048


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
    outside_mask = _outside_mask(graph, an) if abstraction else np.zeros(S, dtype=bool)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=n_jobs, desc="solve_hierarchy", unit="subtask")
    solutions, timing = _solve_all(graph, an, overrides, t_overrides, checked, tol, max_iter, bar)
    if bar is not None:
        bar.close()
    root_sol = solutions[(graph.root.name,)]
    proj = root_sol.projection
    rows = root_sol.lookup if proj.is_identity else root_sol.lookup[an.phi(proj)]
    values = np.append(root_sol.values, 0.0)[rows]  # rows -1 (terminal or unreachable): the 0 appended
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
        # values that overflowed never count as converged (ValueOverflowWarning, as the flat solvers)
        _converged=all(s.converged for s in final.values())
        and not overflowed("solve_hierarchy", np.asarray(values, dtype=np.float64), False),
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


#: per Analyzer, its outside mask (read-only): the same for every solve
_OUTSIDE: weakref.WeakKeyDictionary[Analyzer, np.ndarray] = weakref.WeakKeyDictionary()


def _outside_mask(graph: TaskGraph, an: Analyzer) -> np.ndarray:
    """Bool (S,), read-only: active states of the root outside the abstraction's checked scope."""
    hit = _OUTSIDE.get(an)
    if hit is None:
        hit = ~an.scope & ~graph.root.terminal
        hit.flags.writeable = False
        _OUTSIDE[an] = hit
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
        needs = [any(len(p) > 1 for p in job.paths) for _, job in level]
        results = _solve_level(built, needs, tol, max_iter)
        for (mkey, job), b, res in zip(level, built, results, strict=True):
            solved[mkey] = _finish_node(b, job, *res)
            if bar is not None:
                bar.update(1)
        for b in built:  # nothing solved keeps a working array: the next solve may have them
            if b.scratch is not None:
                b.plan.give_scratch(b.scratch)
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


def _scratch(graph: TaskGraph) -> np.ndarray:
    """Return the graph's int64 (S,) scratch array of -1 (exit numbering; every kernel restores it)."""
    hit = _SCRATCH.get(graph)
    if hit is None:
        hit = np.full(graph.mdp.n_states, -1, dtype=np.int64)
        _SCRATCH[graph] = hit
    return hit


#: per graph, an int64 (S,) array of -1 that the model builds use to number exits (_hk.build_rows)
_SCRATCH: weakref.WeakKeyDictionary[TaskGraph, np.ndarray] = weakref.WeakKeyDictionary()


def _inv_arrays(an: Analyzer, names: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """Mixed radix and shape of the named variables, int64 each (``inv_radix``, ``inv_shape``)."""
    space = an.space
    pos = [space.position(v) for v in names]
    return (
        np.asarray([space.radix[p] for p in pos], dtype=np.int64),
        np.asarray([space.shape[p] for p in pos], dtype=np.int64),
    )


@dataclass(eq=False)
class _Plan:
    """What building one node's model needs that depends on the model and the graph only (not rewards)."""

    reps: np.ndarray  # [n] int64 representatives, contiguous
    colkind: np.ndarray  # [C] int64: primitive column number (>= 0) or -1 - macro column number
    prim_act: np.ndarray  # [n_prim] int64 flat action of each primitive column
    prim_avail: np.ndarray  # [n, n_prim] bool
    kid_lookups: tuple[np.ndarray, ...]  # the children's lookups G was read with (checked by identity)
    G: np.ndarray  # [n, n_macro] int32 each macro child's row at each representative (-1: terminal)
    kid_invariants: tuple[tuple[str, ...], ...]  # each macro child's invariant variables
    m_group: np.ndarray  # [n_macro] int64 each macro child's column of SH (-1: no invariant variable)
    SH: np.ndarray  # [n, n_groups] int32 (int64 for huge models) the invariant variables' part of each rep
    inv_radix: np.ndarray  # [k] int64 the node's own invariant variables
    inv_shape: np.ndarray  # [k] int64
    n_exits: int = 0  # exits of the last build (room kept for them; a guess)
    #: the model's structure for the children's kernel patterns of the last build
    pattern: _Pattern | None = None
    #: the structure of the block-diagonal batch this node's model led, for its siblings' patterns
    batch: tuple[tuple[_Pattern | None, ...], _Batch] | None = None
    #: working arrays of the last solve that reused :attr:`pattern`, for the next one (None while in use)
    scratch: _Scratch | None = None
    #: [n, n_prim] float64, never written: the primitive columns' rewards of the model's own reward
    prim_R: np.ndarray | None = None

    def take_scratch(self) -> _Scratch:
        """Take the plan's working arrays until :meth:`give_scratch` (fresh ones if in use)."""
        scr, self.scratch = self.scratch, None
        return _Scratch() if scr is None else scr

    def give_scratch(self, scr: _Scratch) -> None:
        """Keep working arrays for the next solve."""
        self.scratch = scr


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
        size = int(np.prod(shape))
        buf = self.bufs.get(name)
        if buf is None or buf.dtype != dt or buf.size < size:
            buf = self.bufs[name] = np.empty(size, dtype=dt)
        return buf[:size].reshape(shape)

    def adopt(self, name: str, arr: np.ndarray) -> None:
        """Keep ``arr`` (C-contiguous, no longer needed by its maker) as the working array ``name``."""
        flat = arr.reshape(-1)
        if np.shares_memory(flat, arr):
            self.bufs[name] = flat


@dataclass(frozen=True, eq=False)
class _Pattern:
    """A node's model structure given its children's exit-kernel patterns (their weights aside).

    Which entries a model has and where they lead depend on the children's kernels only through
    their sparsity patterns and exit keys (a navigation child reaches its target from every
    state, whatever its rewards); a later build whose children have the same patterns reuses
    this and only gathers the new weights and rewards (:func:`_hk.refill`).
    """

    kid_ptrs: tuple[np.ndarray, ...]  # each macro child's kernel indptr, indices, exit keys: the key
    kid_idx: tuple[np.ndarray, ...]
    kid_keys: tuple[np.ndarray, ...]
    indptr: np.ndarray  # [N * C + 1] int64, never written, shared by the models (a leaf's model: copied)
    indices: np.ndarray  # [nnz] int32 (never written, shared; a leaf's model: copied)
    ksrc: np.ndarray  # [nnz] int32 each entry's entry in the children's kernels (concatenated), or
    #: -1 - its number among the primitive entries
    prim_w: np.ndarray  # [n_prim_entries] float64 gamma * T of each primitive entry
    self_pos: np.ndarray  # entries into their own row's state, grouped by row
    self_row: np.ndarray  # their rows
    exit_keys: np.ndarray  # [n_exit] int64
    exit_full: np.ndarray  # [n_exit] int64 one full state of each exit
    zidx: np.ndarray  # sorted active states that are another state's successor

    def matches(self, kernels: Sequence[sp.csr_matrix], keys: Sequence[np.ndarray]) -> bool:
        """Whether the children's kernels and exit keys have the patterns this was built for."""
        return all(
            np.array_equal(K.indptr, p) and np.array_equal(K.indices, i) and np.array_equal(k, q)
            for K, k, p, i, q in zip(kernels, keys, self.kid_ptrs, self.kid_idx, self.kid_keys, strict=True)
        )


#: per analysis node, its _Plan (weak keys: a plan goes with its Analyzer)
_PLANS: weakref.WeakKeyDictionary[Node, _Plan] = weakref.WeakKeyDictionary()


def _plan(graph: TaskGraph, an: Analyzer, node: Node, kids: Mapping[str, SubtaskSolution]) -> _Plan:
    """Return the node's cached :class:`_Plan` (built on first use, or when the children's fibers differ)."""
    task = node.task
    macro = [k for k in task.children if not graph.is_primitive(k)]
    lookups = tuple(kids[k].lookup for k in macro)
    hit = _PLANS.get(node)
    if (
        hit is not None
        and all(a is b for a, b in zip(hit.kid_lookups, lookups, strict=True))
        and hit.kid_invariants == tuple(kids[k].invariant for k in macro)
    ):
        return hit
    mdp = graph.mdp
    reps = np.ascontiguousarray(node.reps, dtype=np.int64)
    n = int(reps.size)
    colkind = np.empty(len(task.children), dtype=np.int64)
    prim_act: list[int] = []
    for j, k in enumerate(task.children):
        if graph.is_primitive(k):
            colkind[j] = len(prim_act)
            prim_act.append(int(graph.primitive_index(k)))
        else:
            colkind[j] = -1 - macro.index(k)
    acts = np.asarray(prim_act, dtype=np.int64)
    prim_avail = np.empty((n, acts.size), dtype=bool)
    for jp, a in enumerate(acts):
        prim_avail[:, jp] = mdp.available[reps, a]
    G = np.empty((n, len(macro)), dtype=np.int32)
    # the exit-key shift of each macro column: one per distinct set of invariant variables (Taxi's Get:
    # the 16 Nav bindings share one), -1 for none
    groups: list[tuple[str, ...]] = []
    m_group = np.full(len(macro), -1, dtype=np.int64)
    for jm, k in enumerate(macro):
        inv = kids[k].invariant
        if inv:
            if inv not in groups:
                groups.append(inv)
            m_group[jm] = groups.index(inv)
    SH = np.empty((n, len(groups)), dtype=np.int64 if graph.mdp.n_states >= 2**31 else np.int32)
    for gi, inv in enumerate(groups):  # the codes of the invariant variables at each rep, times radix
        shift = np.zeros(n, dtype=np.int64)
        for r, size in zip(*_inv_arrays(an, inv), strict=True):
            shift += (reps // r) % size * r
        SH[:, gi] = shift
    for jm, k in enumerate(macro):  # the child's row at each rep (-1 where the child is terminal)
        sol = kids[k]
        g = sol.lookup[an.phi(sol.projection)[reps]]
        term = graph.subtask(k).terminal[reps]
        g[term] = -1
        G[:, jm] = g
        missing = np.flatnonzero((g < 0) & ~term)
        if missing.size:  # pragma: no cover - a callable child is active for its solution
            bad = int(reps[missing[0]])
            raise HMDPError(f"internal: child {k!r} of {task.name!r} has no row for state {bad}")
    inv_radix, inv_shape = _inv_arrays(an, node.invariant)
    plan = _Plan(
        reps=reps,
        colkind=colkind,
        prim_act=acts,
        prim_avail=prim_avail,
        kid_lookups=lookups,
        G=G,
        kid_invariants=tuple(kids[k].invariant for k in macro),
        m_group=m_group,
        SH=SH,
        inv_radix=inv_radix,
        inv_shape=inv_shape,
    )
    _PLANS[node] = plan
    return plan


def _concat(
    parts: Sequence[np.ndarray], dtype: Any, scratch: _Scratch | None = None, name: str = ""
) -> tuple[np.ndarray, np.ndarray]:
    """Concatenation of arrays (in ``scratch``'s working array ``name`` if given) and the offset of each.

    The offsets are int64 (len + 1,).
    """
    off = np.zeros(len(parts) + 1, dtype=np.int64)
    for i, a in enumerate(parts):
        off[i + 1] = off[i] + a.size
    if scratch is None:
        if not parts:
            return np.zeros(0, dtype=dtype), off
        return np.ascontiguousarray(np.concatenate(parts), dtype=dtype), off
    out = scratch.get(name, (int(off[-1]),), dtype)
    for i, a in enumerate(parts):
        out[off[i] : off[i + 1]] = a.ravel()
    return out, off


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
    plan = _plan(graph, an, node, kids)
    n = int(reps.size)
    C = len(task.children)
    T = mdp.transitions
    if reward is None:
        # the model's own rewards: kept (read-only) while they stay the same, so that a solution
        # that builds its model later needs no copy of its own
        own = mdp.rewards[plan.reps[:, None], plan.prim_act[None, :]]
        if plan.prim_R is None or not np.array_equal(own, plan.prim_R):
            plan.prim_R = np.ascontiguousarray(own)  # never written (writable: one kernel type)
        prim_R = plan.prim_R
    else:
        prim_R = np.empty((n, plan.prim_act.size))
        prim_R[:] = reward[states][:, None]
    macro = [kids[k] for k in task.children if not graph.is_primitive(k)]
    kernels = [sol.exit_kernel for sol in macro]
    if any(K is None for K in kernels):  # pragma: no cover - only the root has no kernel
        raise HMDPError(f"internal: a child of {task.name!r} has no exit kernel")
    ks = [K for K in kernels if K is not None]
    v_parts = tuple(sol.values for sol in macro)
    k_parts = tuple(K.data for K in ks)
    identity = proj.is_identity
    phi = lookup if identity else an.phi(proj)
    keys_in = [sol.exit_keys for sol in macro]
    pat = plan.pattern
    reuse = pat is not None and pat.matches(ks, keys_in)
    scratch = plan.take_scratch() if reuse else None
    m_values, m_voff = _concat(v_parts, np.float64, scratch, "m_values")
    m_kdat, _ = _concat(k_parts, np.float64, scratch, "m_kdat")
    # a model with subtask children shares its structure (indptr, indices: read-only) with every
    # solve that reuses it: at N = 50, k = 16 that is 30 MB a solve not to allocate and fill. A leaf's
    # is copied (CHIRL hands the leaves' models on to other solvers)
    shared = bool(macro)
    recipe: _Recipe | None = None
    if pat is not None and scratch is not None:
        # the same structure as the last build: gather the new weights and rewards, into the plan's
        # working arrays (the solution builds its own SMDP from the same inputs if it is asked for it)
        ne = int(pat.exit_keys.size)
        N = n + ne
        indptr, indices = pat.indptr, pat.indices
        R, avail, weights = _refill(scratch, pat, n, C)
        top = _hk.refill(
            plan.G,
            plan.colkind,
            prim_R,
            plan.prim_avail,
            m_values,
            m_voff,
            R,
            avail,
            pat.ksrc,
            m_kdat,
            pat.prim_w,
            weights,
            pat.self_pos,
            pat.self_row,
        )
        exit_keys, exit_full, zidx = pat.exit_keys.copy(), pat.exit_full, pat.zidx
    else:
        # room for as many exits as the last build had: their rows come after the active ones, and
        # growing these arrays later would copy them
        entry_off = np.cumsum([0, *(int(K.nnz) for K in ks)])
        m_kptr, m_kpoff = _concat(
            [K.indptr.astype(np.int64) + off for K, off in zip(ks, entry_off, strict=False)], np.int64
        )
        m_kidx, _ = _concat([K.indices for K in ks], np.int32)
        m_keys, m_koff = _concat(keys_in, np.int64)
        room = n + plan.n_exits
        R = np.empty((room, C))  # the active rows are all written by the build
        avail = np.empty((room, C), dtype=bool)
        indptr = np.empty(room * C + 1, dtype=np.int64)
        indices, weights, exit_keys, exit_full, zidx, top, bad, ksrc, prim_w, self_pos, self_row = (
            _hk.build_rows(
                plan.reps,
                plan.colkind,
                T.indptr,
                T.indices,
                T.data,
                mdp.n_actions,
                plan.prim_act,
                float(mdp.gamma),
                prim_R,
                plan.prim_avail,
                plan.G,
                m_values,
                m_voff,
                m_kptr,
                m_kpoff,
                m_kidx,
                m_kdat,
                m_keys,
                m_koff,
                plan.m_group,
                plan.SH,
                node.terminal,
                phi,
                identity,
                lookup,
                plan.inv_radix,
                plan.inv_shape,
                _scratch(graph),
                indptr,
                R,
                avail,
            )
        )
        if bad >= 0:  # pragma: no cover - successors of active states are active or exits
            raise HMDPError(
                f"internal: subtask {task.name!r}: entry {int(bad)} leads to a state with no abstract row"
            )
        ne = int(exit_keys.size)
        N = n + ne
        plan.n_exits = ne
        if N > room:  # more exits than room kept for them
            R = np.concatenate([R[:n], np.zeros((ne, C))])
            avail = np.concatenate([avail[:n], np.zeros((ne, C), dtype=bool)])
            indptr = np.concatenate([indptr[: n * C + 1], np.empty(ne * C, dtype=np.int64)])
        else:
            R, avail, indptr = R[:N], avail[:N], indptr[: N * C + 1]
        indptr[n * C + 1 :] = indices.size  # the exits' rows are empty and hold no reward
        R[n:] = 0.0
        avail[n:] = False
        # the pattern's arrays are never written again, but stay writable: the kernels they go to
        # compile one specialization for writable arrays (models show read-only views of them)
        if shared:
            p_indptr, p_indices = indptr, indices
        else:
            p_indptr, p_indices = indptr.copy(), indices.copy()
        plan.pattern = _Pattern(
            kid_ptrs=tuple(K.indptr.copy() for K in ks),
            kid_idx=tuple(K.indices.copy() for K in ks),
            kid_keys=tuple(k.copy() for k in keys_in),
            indptr=p_indptr,
            indices=p_indices,
            ksrc=ksrc,
            prim_w=prim_w,
            self_pos=self_pos,
            self_row=self_row,
            exit_keys=exit_keys.copy(),
            exit_full=exit_full,
            zidx=zidx.copy(),
        )
        # this model's arrays become the plan's working arrays: the next solve on the same pattern
        # reuses them (touched memory), and this solution builds its SMDP from its inputs if asked
        pat = plan.pattern
        scratch = plan.take_scratch()
        scratch.adopt("rewards", R)
        scratch.adopt("available", avail)
        scratch.adopt("weights", weights)
    if terminal_reward is not None:
        tv = terminal_reward[exit_full if identity else phi[exit_full]]
    else:
        tv = np.where(task.terminal[exit_full], task.pseudo_rewards[exit_full], 0.0)
    tv = np.ascontiguousarray(tv, dtype=np.float64)
    if scratch is not None and pat is not None:
        term = scratch.get("terminal", (N,), np.bool_)
        tvals = scratch.get("terminal_values", (N,))
        recipe = _Recipe(
            G=plan.G,
            colkind=plan.colkind,
            prim_avail=plan.prim_avail,
            pattern=pat,
            n=n,
            n_actions=C,
            prim_R=prim_R,
            values=v_parts,
            kernel_data=k_parts,
            exit_values=tv,
            shared=shared,
        )
    else:
        term = np.empty(N, dtype=bool)
        tvals = np.empty(N)
    term[:n] = False
    term[n:] = True
    tvals[:n] = 0.0
    tvals[n:] = tv
    smdp = SMDP._wrap_unchecked(  # built by hmdp's kernels; checked on first use by a flat solver
        indptr=indptr,
        indices=indices,
        weights=weights,
        rewards=R,
        terminal=term,
        terminal_values=tvals,
        available=avail,
    )
    return _Built(
        node=node,
        smdp=smdp,
        n=n,
        rewards=R[:n],
        available=avail[:n],
        exit_keys=exit_keys,
        zidx=zidx,
        top=float(top),
        plan=plan,
        scratch=scratch,
        recipe=recipe,
    )


def _refill(
    scratch: _Scratch | None,
    pat: _Pattern,
    n: int,
    C: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rewards [N, C], availability [N, C] and weights [nnz] of a model on a known pattern (not yet filled).

    In ``scratch``'s working arrays, or fresh ones (``None``); the exits' rows are set here.
    """
    N = n + int(pat.exit_keys.size)
    nnz = int(pat.indices.size)
    if scratch is None:
        R, avail, weights = np.empty((N, C)), np.empty((N, C), dtype=bool), np.empty(nnz)
    else:
        R = scratch.get("rewards", (N, C))
        avail = scratch.get("available", (N, C), np.bool_)
        weights = scratch.get("weights", (nnz,))
    R[n:] = 0.0
    avail[n:] = False
    return R, avail, weights


@dataclass(frozen=True, eq=False)
class _Recipe:
    """What builds a re-solved model's SMDP again (:attr:`SubtaskSolution.smdp`, on first use).

    The solve ran on working arrays (:class:`_Scratch`) that the next solve overwrites; these
    inputs are this solve's own (the plan's arrays and the pattern are never modified; the
    children's values and kernels are their solutions' arrays, which like every solution
    array are results, not to be modified: the lazy Q tables read them too), and
    :func:`_hk.refill` on them gives the same numbers again. (It holds no :class:`_Plan`: a
    solution would keep the plan's working arrays alive.)
    """

    G: np.ndarray  # the plan's arrays (_Plan)
    colkind: np.ndarray
    prim_avail: np.ndarray
    pattern: _Pattern
    n: int
    n_actions: int
    prim_R: np.ndarray  # [n, n_prim] float64
    values: tuple[np.ndarray, ...]  # each macro child's values (its solution's own array)
    kernel_data: tuple[np.ndarray, ...]  # each macro child's exit-kernel entries (its solution's own)
    exit_values: np.ndarray  # [n_exit] float64 the exits' values
    shared: bool  # the structure is shared (subtask children) or copied (a leaf)

    def build(self) -> SMDP:
        """Build the model's SMDP in new arrays (``indptr`` / ``indices`` read-only, shared if ``shared``)."""
        pat, n, C = self.pattern, self.n, self.n_actions
        R, avail, weights = _refill(None, pat, n, C)
        m_values, m_voff = _concat(self.values, np.float64)
        m_kdat, _ = _concat(self.kernel_data, np.float64)
        _hk.refill(
            self.G,
            self.colkind,
            self.prim_R,
            self.prim_avail,
            m_values,
            m_voff,
            R,
            avail,
            pat.ksrc,
            m_kdat,
            pat.prim_w,
            weights,
            pat.self_pos,
            pat.self_row,
        )
        N = R.shape[0]
        term = np.zeros(N, dtype=bool)
        term[n:] = True
        tvals = np.zeros(N)
        tvals[n:] = self.exit_values
        indptr, indices = pat.indptr, pat.indices
        if not self.shared:  # a leaf's model is its own (CHIRL hands it on to other solvers)
            indptr, indices = indptr.copy(), indices.copy()
        return SMDP._wrap_unchecked(  # built by hmdp's kernels; checked on first use by a flat solver
            indptr=indptr,
            indices=indices,
            weights=weights,
            rewards=R,
            terminal=term,
            terminal_values=tvals,
            available=avail,
        )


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
    rewards: np.ndarray  # [n, C] (a view of smdp.rewards)
    available: np.ndarray  # [n, C] (a view of smdp.available)
    exit_keys: np.ndarray  # [n_exit]
    zidx: np.ndarray  # sorted active states that are another state's successor (Z)
    top: float  # largest self-loop weight of a row
    plan: _Plan  # the node's plan (its pattern: the model's structure)
    scratch: _Scratch | None  # the plan's working arrays ``smdp`` lives in (None: its own arrays)
    recipe: _Recipe | None  # how to build ``smdp`` again after the scratch is reused (with ``scratch``)


#: a solved model: (policy [n], sweeps, converged, (real values [n], objective [n], exit kernel or None))
_Solved = tuple[np.ndarray, int, bool, tuple[np.ndarray, np.ndarray, sp.csr_matrix | None]]


def _finish_node(
    b: _Built,
    job: _Job,
    policy: np.ndarray,
    iterations: int,
    converged: bool,
    evaluated: tuple[np.ndarray, np.ndarray, sp.csr_matrix | None],
) -> SubtaskSolution:
    """Wrap a solved node as its :class:`SubtaskSolution` (the Q / C tables follow on first use)."""
    node, smdp, n = b.node, b.smdp, b.n
    task = node.task
    real, objective, kernel = evaluated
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
        _model=smdp if b.recipe is None else b.recipe,
        exit_keys=b.exit_keys,
        values=real,
        objective=objective,
        policy=policy,
        exit_kernel=kernel,
        interrupted=node.interrupted,
        iterations=iterations,
        converged=converged,
        _stored=int(np.count_nonzero(b.available)),
    )


@dataclass(frozen=True, eq=False)
class _Batch:
    """Block-diagonal union of sibling SMDPs: every block's active states first, then every exit."""

    smdp: SMDP  # its weights, rewards and terminal values are those of the models combined first
    act: np.ndarray  # [B + 1] offsets of each block's active states
    ex: np.ndarray  # [B + 1] offsets of each block's exits (after all active states)
    n_actions: int
    order: np.ndarray  # Gauss-Seidel order of the batch's active states (its structure only)


def _combine(smdps: Sequence[SMDP], ns: Sequence[int]) -> _Batch:
    """Block-diagonal union of SMDPs whose first ``ns[b]`` states are active (actions padded)."""
    Cm = max(m.n_actions for m in smdps)
    act = np.cumsum([0, *ns]).astype(np.int64)
    ex = np.cumsum([0, *(m.n_states - n for m, n in zip(smdps, ns, strict=True))]).astype(np.int64)
    n_act = int(act[-1])
    N = n_act + int(ex[-1])
    rewards = np.zeros((N, Cm))
    available = np.zeros((N, Cm), dtype=bool)
    terminal = np.zeros(N, dtype=bool)
    tvals = np.zeros(N)
    counts = np.zeros(N * Cm + 1, dtype=np.int64)
    for i, (m, n) in enumerate(zip(smdps, ns, strict=True)):
        C = m.n_actions
        # the block's row lengths at its batch rows: active state s at act[i] + s, exit e at n_act + ex[i] + e
        st = np.arange(m.n_states, dtype=np.int64)
        brow = np.where(st < n, int(act[i]) + st, n_act + int(ex[i]) - n + st)
        counts[(brow[:, None] * Cm + np.arange(C)).ravel() + 1] = np.diff(m._arrays.indptr)
        a0, a1, e0, e1 = int(act[i]), int(act[i + 1]), n_act + int(ex[i]), n_act + int(ex[i + 1])
        rewards[a0:a1, :C] = m.rewards[:n]
        rewards[e0:e1, :C] = m.rewards[n:]
        available[a0:a1, :C] = m.available[:n]
        available[e0:e1, :C] = m.available[n:]
        terminal[a0:a1] = m.terminal[:n]
        terminal[e0:e1] = m.terminal[n:]
        tvals[a0:a1] = m.terminal_values[:n]
        tvals[e0:e1] = m.terminal_values[n:]
    indptr = np.cumsum(counts, out=counts)
    indices = np.empty(int(indptr[-1]), dtype=np.int32)
    weights = np.empty(int(indptr[-1]), dtype=np.float64)
    for i, (m, n) in enumerate(zip(smdps, ns, strict=True)):
        _hk.block_fill(
            m._arrays.indptr,
            m._arrays.indices,
            m._arrays.weights,
            n,
            m.n_states,
            m.n_actions,
            int(act[i]),
            int(ex[i]),
            n_act,
            Cm,
            indptr,
            indices,
            weights,
        )
    smdp = SMDP._wrap_unchecked(  # built by hmdp's kernels; checked on first use by a flat solver
        indptr=indptr,
        indices=indices,
        weights=weights,
        rewards=rewards,
        terminal=terminal,
        terminal_values=tvals,
        available=available,
    )
    order = _hk.bfs_order(indptr, indices, weights, available, n_act, N, Cm)
    return _Batch(smdp=smdp, act=act, ex=ex, n_actions=Cm, order=order)


def _batch_of(built: Sequence[_Built]) -> tuple[_Batch, SMDP]:
    """Return the block-diagonal batch of sibling models and its SMDP with these models' numbers.

    The batch's structure is cached with the first model's plan while the models' patterns
    stay the same. Its entries are the blocks' entries in block order (their exit rows are
    empty), so its weights are the blocks' weights concatenated.
    """
    pats = tuple(b.plan.pattern for b in built)
    plan0 = built[0].plan
    hit = plan0.batch
    if (
        hit is not None
        and len(hit[0]) == len(pats)
        and all(a is b for a, b in zip(hit[0], pats, strict=True))
    ):
        batch = hit[1]
    else:
        batch = _combine([b.smdp for b in built], [b.n for b in built])
        if all(p is not None for p in pats):
            plan0.batch = (pats, batch)
        return batch, batch.smdp
    N, Cm = batch.smdp.n_states, batch.n_actions
    n_act = int(batch.act[-1])
    # in the first model's working arrays when it has them (nothing solved keeps these)
    scr = built[0].scratch if built[0].scratch is not None else _Scratch()
    rewards = scr.get("batch_rewards", (N, Cm))
    rewards[:] = 0.0
    tvals = scr.get("batch_terminal_values", (N,))
    tvals[:] = 0.0
    weights = scr.get("batch_weights", (int(batch.smdp.indices.size),))
    off = 0
    for b in built:
        w = b.smdp.weights
        weights[off : off + w.size] = w
        off += w.size
    for i, b in enumerate(built):
        a0, a1, e0 = int(batch.act[i]), int(batch.act[i + 1]), n_act + int(batch.ex[i])
        m = b.smdp
        rewards[a0:a1, : m.n_actions] = m.rewards[: b.n]
        tvals[e0 : e0 + m.n_states - b.n] = m.terminal_values[b.n :]
    smdp = SMDP._wrap_unchecked(  # built by hmdp's kernels; checked on first use by a flat solver
        indptr=batch.smdp._arrays.indptr,
        indices=batch.smdp._arrays.indices,
        weights=weights,
        rewards=rewards,
        terminal=batch.smdp._arrays.terminal,
        terminal_values=tvals,
        available=batch.smdp._arrays.available,
    )
    return batch, smdp


def _solve_level(built: Sequence[_Built], needs: Sequence[bool], tol: float, max_iter: int) -> list[_Solved]:
    """Greedy-optimal policies of independent subtask models and their exact evaluation.

    Small models (the Nav bindings) share one solve as one block-diagonal SMDP; large ones
    are solved one by one, where copying them into one block-diagonal SMDP would cost more
    than it saves. ``needs[b]``: whether model ``b``'s exit kernel is wanted (a caller reads it).
    """
    if len(built) == 1 or sum(b.smdp.n_states for b in built) > _COMBINE_STATES:
        return [
            _solve_model(b.smdp, b.n, need, tol, max_iter, b.node.task.name, b.zidx, b.top, scratch=b.scratch)
            for b, need in zip(built, needs, strict=True)
        ]
    batch, smdp = _batch_of(built)
    names = ", ".join(b.node.task.name for b in built)
    zidx = np.concatenate([b.zidx + batch.act[i] for i, b in enumerate(built)])
    policy, it, conv, (real, objective, kernel) = _solve_model(
        smdp,
        int(batch.act[-1]),
        any(needs),
        tol,
        max_iter,
        names,
        zidx,
        max(b.top for b in built),
        batch.order,
    )
    out: list[_Solved] = []
    for i, need in enumerate(needs):
        a0, a1, e0, e1 = int(batch.act[i]), int(batch.act[i + 1]), int(batch.ex[i]), int(batch.ex[i + 1])
        k = None
        if kernel is not None and need:
            # block-diagonal: the block's rows are contiguous and lead to the block's exits only
            p0, p1 = int(kernel.indptr[a0]), int(kernel.indptr[a1])
            k = sp.csr_matrix(
                (kernel.data[p0:p1], kernel.indices[p0:p1] - np.int32(e0), kernel.indptr[a0 : a1 + 1] - p0),
                shape=(a1 - a0, e1 - e0),
            )
        out.append((policy[a0:a1], it, conv, (real[a0:a1], objective[a0:a1], k)))
    return out


def _threads(n_states: int) -> int | None:
    """One numba thread for small SMDPs (thread start-up and contention outweigh the work), else all."""
    return 1 if n_states < _PARALLEL_STATES else None


def _solve_model(
    smdp: SMDP,
    n: int,
    need_kernel: bool,
    tol: float,
    max_iter: int,
    name: str,
    zidx: np.ndarray,
    top: float,
    order: np.ndarray | None = None,
    scratch: _Scratch | None = None,
) -> _Solved:
    """Greedy-optimal policy of a model whose first ``n`` states are the active ones, evaluated exactly.

    Value iteration runs on ``Z``, the states that are successors of *other* states (plus
    the exits); every other state's action, value and exit-kernel row follow in closed form
    from them, in one pass (module docstring). Without such a split (``Z`` is most states),
    value iteration on the whole model, then :func:`_evaluate`. ``zidx`` / ``top``: ``Z``
    and the largest self-loop weight (found by the build); ``order``: the Gauss-Seidel order
    (:func:`_hk.bfs_order`) when known; ``scratch``: working arrays to use (else new ones).
    """
    N, C = smdp.n_states, smdp.n_actions
    use_split = n > _SPLIT_STATES and zidx.size < 0.5 * n and top < 1.0 - 1e-12
    if not use_split:
        policy, _, iterations, converged = _gauss_seidel(smdp, n, tol, max_iter, order)
        real, extra, kernel = _evaluate(smdp, n, C, policy, need_kernel, name)
        return policy, iterations, converged, (real, real + extra, kernel)
    m = int(zidx.size)
    ne = N - n
    scr = _Scratch() if scratch is None else scratch
    real = np.empty(n)  # written at Z here, elsewhere by the pass
    extra = scr.get("extra", (n,))
    zmark = scr.get("zmark", (n,), np.bool_)
    zmark[:] = False
    zpos = scr.get("zpos", (n,), np.int32 if n < 2**31 else np.int64)  # read at Z only
    iterations, converged = 0, True
    if m:
        ids = np.concatenate([zidx, np.arange(n, N, dtype=np.int64)])
        s_ptr, s_idx, s_w = _hk.sub_model(
            smdp._arrays.indptr, smdp._arrays.indices, smdp._arrays.weights, zidx, n, N, C
        )
        sub = SMDP._wrap_unchecked(  # built by hmdp's kernels; checked on first use by a flat solver
            indptr=s_ptr,
            indices=s_idx,
            weights=s_w,
            rewards=np.ascontiguousarray(smdp.rewards[ids]),
            terminal=smdp.terminal[ids],
            terminal_values=smdp.terminal_values[ids],
            available=smdp.available[ids],
        )
        _, vz, iterations, converged = _gauss_seidel(sub, m, tol, max_iter)
        v = scr.get("v", (N,))  # read at Z and the exits only
        v[ids] = vz
        pz = _hk.closed_form_policy(s_ptr, s_idx, s_w, sub._arrays.rewards, sub._arrays.available, m, C, vz)
        rz, ez, kz = _evaluate(sub, m, C, pz, need_kernel, name, rows=zidx)
        real[zidx] = rz
        extra[zidx] = ez
        zmark[zidx] = True
        zpos[zidx] = np.arange(m, dtype=zpos.dtype)
        zk = kz if kz is not None else sp.csr_matrix((m, ne))
    else:
        v = smdp._arrays.terminal_values
        pz = np.zeros(0, dtype=np.int64)
        zk = sp.csr_matrix((0, ne))
    tv = np.ascontiguousarray(smdp.terminal_values[n:])
    # no exit value (Taxi's Root and Get: no pseudo-reward): the objective is the real value
    with_extra = bool(tv.any()) or bool(extra[zidx].any())
    zk_ptr = zk.indptr.astype(np.int64, copy=False)
    policy, kp, ki, kv = _hk.split_pass(
        smdp._arrays.indptr,
        smdp._arrays.indices,
        smdp._arrays.weights,
        smdp._arrays.rewards,
        smdp._arrays.available,
        n,
        C,
        v,
        zmark,
        zpos,
        pz,
        real,
        extra,
        zk_ptr,
        zk.indices,
        zk.data,
        tv,
        with_extra,
        need_kernel,
        _KERNEL_EPS,
    )
    kernel = sp.csr_matrix((kv, ki, kp), shape=(n, ne)) if need_kernel else None
    return policy, iterations, converged, (real, real + extra if with_extra else real, kernel)


def _gauss_seidel(
    smdp: SMDP, n: int, tol: float, max_iter: int, order: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, int, bool]:
    """Optimal values of a model (first ``n`` states active) by Gauss-Seidel, and its greedy policy.

    The sweeps, start values and stopping rule of ``value_iteration(method="gauss-seidel")``
    (states by distance to the exits, from a lower bound of V*, until the contraction bound
    meets ``tol``) without its per-model set-up; models it treats specially (undiscounted
    rows, ``tol = 0``, a state with no available action) go to it. Returns ``(policy [n],
    values [N], sweeps, converged)``.
    """
    N, C = smdp.n_states, smdp.n_actions
    k = smdp._arrays  # the arrays behind the read-only fields (their kernel types)
    ind, idx, w, R, avail = k.indptr, k.indices, k.weights, k.rewards, k.available
    rho, r_min, stuck = _hk.discount_bounds(ind, idx, w, R, avail, n, C)
    if stuck >= 0 or rho >= UNDISCOUNTED or not tol > 0 or n == 0:
        res = value_iteration(smdp, tol=tol, max_iter=max_iter, method=_VI_METHOD, n_threads=_threads(N))
        return np.ascontiguousarray(res.policy[:n], dtype=np.int64), res.values, res.iterations, res.converged
    if order is None:
        order = _hk.bfs_order(ind, idx, w, avail, n, N, C)
    v = smdp.terminal_values.copy()
    v[:n] = r_min / (1.0 - rho) + min(0.0, float(v.min()))
    coef = rho / (1.0 - rho)
    it, res_, conv, policy = _hk.gs_solve(
        ind, idx, w, R, avail, n, C, order, v, coef, float(tol), int(max_iter)
    )
    if not conv:
        not_converged("value_iteration", int(it), coef * float(res_), tol, False)
    return policy, v, int(it), bool(conv)


def _evaluate(
    smdp: SMDP,
    n: int,
    C: int,
    policy: np.ndarray,
    need_kernel: bool,
    name: str,
    rows: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, sp.csr_matrix | None]:
    """Exact real value, the exits' share of the objective and the exit kernel of a deterministic policy.

    Returns ``(real, extra, kernel)``: the objective value is ``real + extra``. The policy's
    chain is split like the optimal solve's: ``Z``, the states some other state's row leads
    to (all states when that is most of them), and the rest, which follow from ``Z`` in closed
    form. ``Z`` is evaluated in one pass successors first when the chain on it is acyclic
    (navigation: shortest paths), else by a sparse LU factorization. ``rows``: the abstract
    state row of each state, for messages (default: the state itself).
    """
    N = smdp.n_states
    ne = N - n
    pol = np.ascontiguousarray(policy, dtype=np.int64)
    r = np.ascontiguousarray(smdp.rewards[np.arange(n), pol])
    tv = np.ascontiguousarray(smdp.terminal_values[n:])
    in_ptr, in_cols, in_data, ex_ptr, ex_cols, ex_data, pself, ex_tv, zmark, n_z = _hk.policy_rows(
        smdp._arrays.indptr, smdp._arrays.indices, smdp._arrays.weights, n, C, pol, tv
    )
    if n and float(pself.max()) >= 1.0 - 1e-12:
        s = int(np.flatnonzero(pself >= 1.0 - 1e-12)[0])
        s = s if rows is None else int(rows[s])
        raise ModelError(
            f"subtask {name!r}: its policy stays forever in abstract state row {s} (undiscounted self-loop); "
            f"its value is undefined"
        )
    everything = n_z >= 0.5 * n
    Z = np.arange(n, dtype=np.int64) if everything else np.flatnonzero(zmark)
    ev = (in_ptr, in_cols, in_data, ex_ptr, ex_cols, ex_data, pself, r, ex_tv)
    real = np.zeros(n)
    extra = np.zeros(n)
    k_start = np.zeros(n if need_kernel else 0, dtype=np.int64)
    k_len = np.zeros(n if need_kernel else 0, dtype=np.int64)
    k_cols = np.empty(max(16, ex_cols.size) if need_kernel else 0, dtype=np.int64)
    k_vals = np.empty(k_cols.size)
    used = 0
    if Z.size:
        order, count = _hk.peel(in_ptr, in_cols, Z, everything)
        if count == Z.size:  # acyclic on Z: one pass, each state after its successors
            k_cols, k_vals, used = _eval_rows(
                order, ev, real, extra, need_kernel, k_start, k_len, k_cols, k_vals, 0, ne
            )
        else:
            k_cols, k_vals, used = _lu_on_z(
                Z,
                everything,
                in_ptr,
                in_cols,
                in_data,
                ex_ptr,
                ex_cols,
                ex_data,
                pself,
                r,
                ex_tv,
                real,
                extra,
                need_kernel,
                k_start,
                k_len,
                ne,
                name,
            )
    if not everything:  # the states outside Z, from Z in closed form
        rest = np.flatnonzero(~zmark)
        k_cols, k_vals, used = _eval_rows(
            rest, ev, real, extra, need_kernel, k_start, k_len, k_cols, k_vals, used, ne
        )
    kernel: sp.csr_matrix | None = None
    if need_kernel:
        kp, ki, kd = _hk.compact_rows(k_start, k_len, k_cols, k_vals)
        kernel = sp.csr_matrix((kd, ki, kp), shape=(n, ne))
    return real, extra, kernel


def _eval_rows(
    order: np.ndarray,
    ev: tuple[np.ndarray, ...],
    real: np.ndarray,
    extra: np.ndarray,
    need_kernel: bool,
    k_start: np.ndarray,
    k_len: np.ndarray,
    k_cols: np.ndarray,
    k_vals: np.ndarray,
    used: int,
    ne: int,
) -> tuple[np.ndarray, np.ndarray, int]:
    """:func:`_hk.eval_rows` over all of ``order``, growing the kernel buffers when they fill up."""
    start = 0
    while True:
        in_ptr, in_cols, in_data, ex_ptr, ex_cols, ex_data, pself, r, ex_tv = ev
        start, used = _hk.eval_rows(
            order,
            start,
            in_ptr,
            in_cols,
            in_data,
            ex_ptr,
            ex_cols,
            ex_data,
            pself,
            r,
            ex_tv,
            real,
            extra,
            need_kernel,
            k_start,
            k_len,
            k_cols,
            k_vals,
            used,
            ne,
            _KERNEL_EPS,
        )
        if start >= order.size:
            return k_cols, k_vals, used
        grow = max(k_cols.size, ne, 16)
        k_cols = np.concatenate([k_cols, np.empty(grow, dtype=np.int64)])
        k_vals = np.concatenate([k_vals, np.empty(grow)])


def _lu_on_z(
    Z: np.ndarray,
    everything: bool,
    in_ptr: np.ndarray,
    in_cols: np.ndarray,
    in_data: np.ndarray,
    ex_ptr: np.ndarray,
    ex_cols: np.ndarray,
    ex_data: np.ndarray,
    pself: np.ndarray,
    r: np.ndarray,
    ex_tv: np.ndarray,
    real: np.ndarray,
    extra: np.ndarray,
    need_kernel: bool,
    k_start: np.ndarray,
    k_len: np.ndarray,
    ne: int,
    name: str,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Evaluate the states ``Z`` (closed under the policy's successors) by sparse LU factorizations.

    One factorization per group of the chain's connected components (the Nav bindings of a
    batch are separate systems): each right-hand side, an exit-kernel column above all, is
    then solved only on the states that can reach it. Fills ``real`` / ``extra`` at ``Z``
    and, with ``need_kernel``, returns the exit-kernel rows of ``Z`` as buffers for
    :func:`_hk.eval_rows` (``k_start`` / ``k_len`` filled).
    """
    label, nc = _hk.components(in_ptr, in_cols, Z, everything)
    if nc == 1:
        groups = [Z]
    else:
        by_comp = Z[np.argsort(label, kind="stable")]
        ends = np.cumsum(np.bincount(label, minlength=nc))
        # close a group once it holds _LU_GROUP states: few factorizations, short solves
        cuts = [0]
        for e in ends:
            if e - cuts[-1] >= _LU_GROUP:
                cuts.append(int(e))
        if cuts[-1] != Z.size:
            cuts.append(int(Z.size))
        groups = [by_comp[a:b] for a, b in itertools.pairwise(cuts)]
    cols: list[np.ndarray] = []
    vals: list[np.ndarray] = []
    used = 0
    for zg in groups:
        mp, mi, md = _hk.z_system(in_ptr, in_cols, in_data, pself, zg, everything and nc == 1)
        m = int(zg.size)
        M = sp.csr_matrix((md, mi, mp), shape=(m, m)).tocsc()
        try:
            lu = spla.splu(M)
        except RuntimeError as exc:
            raise ModelError(
                f"subtask {name!r}: its policy never leaves some states (singular evaluation system): {exc}"
            ) from exc
        real[zg] = lu.solve(np.ascontiguousarray(r[zg]))
        extra[zg] = lu.solve(np.ascontiguousarray(ex_tv[zg])) if ne else 0.0
        if not need_kernel:
            continue
        kr: list[np.ndarray] = []
        kc: list[np.ndarray] = []
        kv: list[np.ndarray] = []
        if ne:
            bp, bi, bd = _hk.gather_rows(ex_ptr, ex_cols, ex_data, zg)
            B = sp.csr_matrix((bd, bi, bp), shape=(m, ne)).tocsc()
            # one right-hand side at a time: multi-column triangular solves go through threaded BLAS,
            # which on a busy machine costs far more than the arithmetic
            for j in np.flatnonzero(np.diff(B.indptr)):
                rhs = np.zeros(m)
                rhs[B.indices[B.indptr[j] : B.indptr[j + 1]]] = B.data[B.indptr[j] : B.indptr[j + 1]]
                x = lu.solve(rhs)
                # exit-kernel entries are discounted probabilities (>= 0); the LU solve can leave
                # rounding negatives of 1e-15 (Taxi 20x20 under a learned Nav policy), which no
                # model may hold: they go with the tiny entries
                keep = np.flatnonzero(x >= _KERNEL_EPS)
                kr.append(keep)
                kc.append(np.full(keep.size, j, dtype=np.int64))
                kv.append(x[keep])
        if kr:
            KZ = sp.csr_matrix((np.concatenate(kv), (np.concatenate(kr), np.concatenate(kc))), shape=(m, ne))
        else:
            KZ = sp.csr_matrix((m, ne))
        KZ.sort_indices()
        k_start[zg] = used + KZ.indptr[:-1]
        k_len[zg] = np.diff(KZ.indptr)
        cols.append(KZ.indices.astype(np.int64))
        vals.append(KZ.data.astype(np.float64))
        used += int(KZ.nnz)
    if not need_kernel:
        return np.empty(0, dtype=np.int64), np.empty(0), 0
    # room for the closed-form rows after them
    cap = used + max(16, ex_cols.size)
    k_cols = np.empty(cap, dtype=np.int64)
    k_vals = np.empty(cap)
    k_cols[:used] = np.concatenate(cols) if cols else 0
    k_vals[:used] = np.concatenate(vals) if vals else 0.0
    return k_cols, k_vals, used
