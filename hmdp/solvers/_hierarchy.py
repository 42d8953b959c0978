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
through threaded BLAS, which is slow on a busy machine). Subtasks of the same height in
the graph (the 16 Nav bindings of a 50 x 50 Taxi) are solved together as one
block-diagonal SMDP, on one numba thread below 200,000 states.

Exactness: with abstraction, values are exact on the states reachable from
``mdp.initial`` (where the abstraction conditions are checked); without, everywhere. The
returned ``values`` are the exact values of the returned (greedy) policy, within the
value-iteration tolerance of the recursively optimal ones.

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
from hmdp.solvers._flat import value_iteration
from hmdp.taskgraph._graph import TaskGraph, _ranges

__all__ = ["HierarchySolution", "SolvedPolicy", "SubtaskSolution", "solve_hierarchy"]

logger = logging.getLogger("hmdp.solvers")

#: subtask SMDPs with fewer states are swept on one thread
_PARALLEL_STATES = 200_000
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
    (contexts where a caller can interrupt), else the caller's first solution.
    """

    deterministic = True

    def __init__(self, graph: TaskGraph, solutions: Mapping[tuple[str, ...], SubtaskSolution]) -> None:
        super().__init__(graph)
        self._by_path = dict(solutions)
        self._by_name: dict[str, SubtaskSolution] = {}
        for path, sol in self._by_path.items():
            self._by_name.setdefault(path[-1], sol)

    def _solution(self, stack: Sequence[str]) -> SubtaskSolution:
        st = tuple(stack)
        hit = self._by_path.get(st)
        if hit is None:
            self._check_stack(st)
            hit = self._by_name.get(st[-1])
            if hit is None:
                raise ExecutionError(f"no solution for subtask {st[-1]!r}")
        return hit

    def act(self, stack: Sequence[str], state: State | Sequence[Hashable] | int) -> str:
        """Return the child ``stack[-1]`` calls at ``state``; raise ExecutionError where it is terminal."""
        sol = self._solution(stack)
        s = self._state_index(state)
        row = int(sol.index(s)[0])
        if row < 0:
            raise ExecutionError(
                f"subtask {sol.name!r} is terminal at state {s} {self.graph.mdp.space.state(s)!r} "
                f"(call stack {tuple(stack)!r}): it chooses nothing there"
            )
        return sol.children[int(sol.policy[row])]

    def choices(self, stack: Sequence[str], states: np.ndarray) -> np.ndarray:
        """Chosen child columns for many full states (vectorized); -1 where the caller is terminal."""
        sol = self._solution(stack)
        rows = sol.index(np.asarray(states, dtype=np.int64))
        return np.where(rows >= 0, sol.policy[np.maximum(rows, 0)], -1)


@dataclass(frozen=True, eq=False)
class HierarchySolution:
    """Result of :func:`solve_hierarchy`."""

    graph: TaskGraph
    values: np.ndarray  # [S] float64 root value of every flat state (0 where the root has ended)
    policy: SolvedPolicy  # the hierarchical policy (act(stack, state))
    solutions: Mapping[tuple[str, ...], SubtaskSolution]  # call path -> solution (shared where equal)
    stored_values: Mapping[str, int]  # subtask name -> stored C values (all its solutions)
    abstraction: bool
    converged: bool  # every subtask's value iteration met its tolerance
    timings: Mapping[str, float] = field(default_factory=dict)  # seconds: check, build, solve, total

    @property
    def n_stored(self) -> int:
        """Total number of stored values (the MAXQ decomposition's table size)."""
        return int(sum(self.stored_values.values()))

    def value(self, state: State | Sequence[Hashable] | int) -> float:
        """Root value of a full state (State, tuple of values or index)."""
        return float(self.values[self.graph.mdp.state_index(state)])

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
    t0 = time.perf_counter()
    an = Analyzer(graph, abstraction=bool(abstraction))
    checked = bool(abstraction) and bool(check)
    if checked:
        violations = []
        for key in an.order:
            violations.extend(an.violations(an.nodes[key]))
        if violations:
            raise AbstractionError(
                f"{len(violations)} unsafe abstraction condition(s) (solve with check=False to solve anyway, "
                f"or abstraction=False):\n{describe_violations(violations)}"
            )
    t1 = time.perf_counter()
    overrides = _check_overrides(graph, an, rewards, "rewards")
    t_overrides = _check_overrides(graph, an, terminal_rewards, "terminal_rewards")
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
        r = _override(overrides, path)
        rt = _override(t_overrides, path)
        mkey = (key, id(r), id(rt), tuple(kids[g] for g in node.task.subtask_children))
        job = jobs.get(mkey)
        if job is None:
            job = _Job(node=node, kids=kids, reward=r, terminal_reward=rt, height=height)
            jobs[mkey] = job
        job.paths.append(path)
        path_job[path] = mkey
        return mkey, height

    plan((graph.root.name,))
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(jobs), desc="solve_hierarchy", unit="subtask")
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
        policies, iterations, converged = _optimal_batch([b.smdp for b in built], tol, max_iter)
        for (mkey, job), b, pol, it, conv in zip(level, built, policies, iterations, converged, strict=True):
            need_kernel = any(len(p) > 1 for p in job.paths)
            solved[mkey] = _finish_node(b, job, pol, it, conv, need_kernel)
            if bar is not None:
                bar.update(1)
        te = time.perf_counter()
        timing["build"] += ts - tb
        timing["solve"] += te - ts
    if bar is not None:
        bar.close()
    solutions = {path: solved[m] for path, m in path_job.items()}
    final = {id(sol): sol for sol in solutions.values()}
    root_sol = solutions[(graph.root.name,)]
    S = graph.mdp.n_states
    rows = root_sol.index(np.arange(S, dtype=np.int64))
    values = np.where(rows >= 0, root_sol.values[np.maximum(rows, 0)], 0.0)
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
    return HierarchySolution(
        graph=graph,
        values=values,
        policy=SolvedPolicy(graph, solutions),
        solutions=solutions,
        stored_values=stored,
        abstraction=bool(abstraction),
        converged=all(s.converged for s in final.values()),
        timings=timings,
    )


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
    local = np.arange(n, dtype=np.int64)
    # per-representative quantities shared by sibling children (16 Nav bindings under Get)
    rep_phi: dict[tuple[str, ...], np.ndarray] = {}
    rep_shift: dict[tuple[str, ...], np.ndarray] = {}
    for j, k in enumerate(task.children):
        if graph.is_primitive(k):
            a = graph.primitive_index(k)
            av = mdp.available[reps, a]
            avail[:, j] = av
            R[:, j] = mdp.rewards[reps, a] if reward is None else reward[states]
            rows = reps * A + a
            starts = T.indptr[rows]
            lens = T.indptr[rows + 1] - starts
            pos = _ranges(starts, lens)
            parts_x.append(np.repeat(local, lens))
            parts_s.append(T.indices[pos].astype(np.int64))
            parts_w.append(T.data[pos] * mdp.gamma)
        else:
            sol = kids[k]
            child = graph.subtask(k)
            xs = np.flatnonzero(~child.terminal[reps])
            kp = sol.projection.kept
            if kp not in rep_phi:
                rep_phi[kp] = reps if sol.projection.is_identity else an.phi(sol.projection)[reps]
            gi = sol.lookup[rep_phi[kp][xs]]
            if (gi < 0).any():  # pragma: no cover - a callable child is active for its solution
                s = int(reps[xs][np.flatnonzero(gi < 0)[0]])
                raise HMDPError(f"internal: child {k!r} of {task.name!r} has no row for state {s}")
            avail[xs, j] = True
            R[xs, j] = sol.values[gi]
            K = sol.exit_kernel
            if K is None:  # pragma: no cover - only the root has no kernel
                raise HMDPError(f"internal: child {k!r} has no exit kernel")
            starts = K.indptr[gi]
            lens = K.indptr[gi + 1] - starts
            pos = _ranges(starts, lens)
            src = np.repeat(xs, lens)
            parts_x.append(src)
            if sol.invariant not in rep_shift:
                rep_shift[sol.invariant] = _shift(an, sol.invariant, reps)
            parts_s.append(sol.exit_keys[K.indices[pos]] + rep_shift[sol.invariant][src])
            parts_w.append(K.data[pos])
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
    # CSR by a stable sort of the row ids: the parts are increasing runs (one per child), which timsort
    # merges in O(nnz log C); no (row, column) pair repeats, so nothing needs summing
    row_id = ex * C + ej
    order = np.argsort(row_id, kind="stable")
    indptr = np.zeros(N * C + 1, dtype=np.int64)
    np.cumsum(np.bincount(row_id, minlength=N * C), out=indptr[1:])
    W = sp.csr_matrix((ew[order], target[order].astype(np.int32), indptr), shape=(N * C, N))
    term = np.zeros(N, dtype=bool)
    term[n:] = True
    tvals = np.zeros(N)
    tvals[n:] = tv
    smdp = SMDP(
        indptr=np.ascontiguousarray(W.indptr, dtype=np.int64),
        indices=np.ascontiguousarray(W.indices, dtype=np.int32),
        weights=np.ascontiguousarray(W.data, dtype=np.float64),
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
    b: _Built, job: _Job, policy: np.ndarray, iterations: int, converged: bool, need_kernel: bool
) -> SubtaskSolution:
    """Exact evaluation of the chosen policy, its Q / C tables and exit kernel."""
    node, smdp, n = b.node, b.smdp, b.n
    task = node.task
    C = len(task.children)
    R, avail = b.rewards, b.available
    tvals = smdp.terminal_values
    real, objective, kernel = _evaluate(smdp, n, C, policy, need_kernel, task.name)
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


def _combine(smdps: Sequence[SMDP]) -> tuple[SMDP, np.ndarray, int]:
    """Block-diagonal union of SMDPs (actions padded to the widest); returns (smdp, state offsets, C)."""
    if len(smdps) == 1:
        return smdps[0], np.asarray([0, smdps[0].n_states], dtype=np.int64), smdps[0].n_actions
    Cm = max(m.n_actions for m in smdps)
    offs = np.cumsum([0] + [m.n_states for m in smdps]).astype(np.int64)
    rows, cols, data = [], [], []
    for m, off in zip(smdps, offs[:-1], strict=True):
        C = m.n_actions
        r = np.repeat(np.arange(m.n_states * C, dtype=np.int64), np.diff(m.indptr))
        rows.append((off + r // C) * Cm + r % C)
        cols.append(m.indices.astype(np.int64) + off)
        data.append(m.weights)
    N = int(offs[-1])
    row = np.concatenate(rows)
    indptr = np.zeros(N * Cm + 1, dtype=np.int64)
    np.cumsum(np.bincount(row, minlength=N * Cm), out=indptr[1:])

    def pad(x: np.ndarray, fill: Any) -> np.ndarray:
        out = np.full((x.shape[0], Cm), fill, dtype=x.dtype)
        out[:, : x.shape[1]] = x
        return out

    smdp = SMDP(
        indptr=indptr,
        indices=np.concatenate(cols).astype(np.int32),
        weights=np.concatenate(data),
        rewards=np.ascontiguousarray(np.vstack([pad(m.rewards, 0.0) for m in smdps])),
        terminal=np.concatenate([m.terminal for m in smdps]),
        terminal_values=np.concatenate([m.terminal_values for m in smdps]),
        available=np.vstack([pad(m.available, False) for m in smdps]),
    )
    return smdp, offs, Cm


def _optimal_batch(
    smdps: Sequence[SMDP], tol: float, max_iter: int
) -> tuple[list[np.ndarray], list[int], list[bool]]:
    """Greedy-optimal policies of independent SMDPs, solved together as one block-diagonal SMDP."""
    smdp, offs, _ = _combine(smdps)
    policy, it, conv = _optimal(smdp, tol, max_iter)
    out = []
    for m, off in zip(smdps, offs[:-1], strict=True):
        n = int((~m.terminal).sum())
        out.append(policy[off : off + n].astype(np.int64))
    return out, [it] * len(smdps), [conv] * len(smdps)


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
        res = value_iteration(smdp, tol=tol, max_iter=max_iter, n_threads=_threads(N))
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
    res = value_iteration(sub_smdp, tol=tol, max_iter=max_iter, n_threads=_threads(ids.size))
    v = np.zeros(N)
    v[ids] = res.values
    q = ((smdp.rewards.reshape(-1) + Wns @ v) / (1.0 - wself)).reshape(N, C)
    q[~smdp.available] = -np.inf
    return np.where(active, np.argmax(q, axis=1), 0).astype(np.int64), res.iterations, res.converged


def _evaluate(
    smdp: SMDP, n: int, C: int, policy: np.ndarray, need_kernel: bool, name: str
) -> tuple[np.ndarray, np.ndarray, sp.csr_matrix | None]:
    """Exact real value, objective value and exit kernel of a deterministic policy."""
    W = smdp.weight_matrix()
    N = smdp.n_states
    ne = N - n
    P = W[np.arange(n) * C + policy]  # [n, N]
    r = smdp.rewards[np.arange(n), policy]
    tv = smdp.terminal_values[n:]
    rows = np.repeat(np.arange(n, dtype=np.int64), np.diff(P.indptr))
    cols = P.indices
    is_self = cols == rows
    pself = np.bincount(rows[is_self], weights=P.data[is_self], minlength=n)
    inner = (cols < n) & ~is_self
    exits = cols >= n
    # same CSR structure, other entries zeroed: no re-sorting
    Pin = sp.csr_matrix((np.where(inner, P.data, 0.0), np.where(inner, cols, 0), P.indptr), shape=(n, n))
    Pex = sp.csr_matrix((np.where(exits, P.data, 0.0), np.where(exits, cols - n, 0), P.indptr), shape=(n, ne))
    Z = _members(cols[inner], n)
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
        kernel = sp.csr_matrix(sp.vstack(stacked, format="csr")[np.argsort(perm)])
        kernel.eliminate_zeros()
        kernel.sort_indices()
    return real, real + extra, kernel
