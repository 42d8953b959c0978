"""Exact value of an executed hierarchical policy: the state-by-stack Markov chain.

Under call-and-return execution (:func:`hmdp.execution.execute`) the process
``(s_t, stack_t)`` is a Markov chain, where ``stack_t`` is the call stack at a
decision (after the returns of the previous step). From a node ``(s, stack)`` the
policy descends, ``stack -> stack + (child,) -> ...``, until it picks a primitive
``a`` under the full stack ``stack'``; the step pays ``R(s, a)`` and moves to
``s' ~ T(s, a, .)``; the frames of ``stack'`` are checked root first and the stack
is cut before the highest frame ``i`` whose terminal set holds ``s'``, giving the
next node ``(s', stack'[:i])``, or the end of the episode when ``i = 0`` (the root
returned). With ``W`` the chain's discounted kernel (``gamma * T`` times the policy's
choice probabilities) and ``r`` the expected reward per node,

    v = r + W v,   i.e.   (I - W) v = r,

which is solved exactly (a sparse direct solve, :func:`hmdp.solvers.policy_evaluation`
on a one-action SMDP) over the nodes reachable from the start states. The value of a
start state ``s`` is ``v(s, (root,))`` (0 where the root is terminal). This is the
quantity EVD needs (:mod:`chirl.metrics`): no Monte Carlo. For the policy of
:func:`hmdp.solvers.solve_hierarchy` it equals the solver's root value, because the
solver models a call exactly as the executor runs it (Dietterich 2000, section 4: the
MAXQ value of a hierarchical policy is its expected return under call and return).

With ``gamma = 1`` a policy that never ends from some reachable node has no value; that
is refused with an :class:`~hmdp.ExecutionError` naming the (state, stack).

The chain is built breadth-first one call stack at a time, with vectorized choices
(``policy.choices(stack, states)``) for deterministic policies and
``policy.probabilities(stack, state)`` otherwise.
"""

from __future__ import annotations

import logging
from collections.abc import Hashable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from hmdp._csr import reachable_from
from hmdp._errors import ExecutionError, ModelError, ModelTypeError
from hmdp._mdp import TabularMDP
from hmdp._smdp import SMDP
from hmdp._space import State
from hmdp.execution._execute import _check_graph, _check_policy

__all__ = ["ExecutedValue", "evaluate"]

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class ExecutedValue:
    """Exact values of call-and-return execution of a hierarchical policy on the flat MDP."""

    values: np.ndarray  # [S] float64: value from each start state (NaN outside the start set)
    value: float  # sum_s start[s] * values[s]: the expected value under the start distribution
    start: np.ndarray  # [S] float64: the start distribution used for `value`
    node_states: np.ndarray  # [n] int64: flat state of each chain node
    node_stacks: np.ndarray  # [n] int32: index into `stacks` of each node's call stack (at a decision)
    node_values: np.ndarray  # [n] float64: value of each node
    stacks: tuple[tuple[str, ...], ...]  # distinct decision stacks, root first
    n_transitions: int  # stored chain transitions (nonzeros of W)

    @property
    def n_nodes(self) -> int:
        """Number of reachable (state, stack) nodes."""
        return int(self.node_states.shape[0])

    def node_value(self, state: int, stack: tuple[str, ...]) -> float:
        """Value of node ``(state, stack)``; raises ``KeyError`` when it was not reached."""
        k = self.stacks.index(tuple(stack))
        hit = np.flatnonzero((self.node_states == state) & (self.node_stacks == k))
        if hit.size == 0:
            raise KeyError((state, tuple(stack)))
        return float(self.node_values[hit[0]])


class _Chain:
    """The (state, stack) chain under construction."""

    def __init__(self, graph: Any, policy: Any, mdp: TabularMDP) -> None:
        self.graph = graph
        self.policy = policy
        self.mdp = mdp
        self.S = mdp.n_states
        self.A = mdp.n_actions
        self.T = mdp.transitions
        self.deterministic = bool(getattr(policy, "deterministic", False))
        self.stack_ids: dict[tuple[str, ...], int] = {}
        self.stacks: list[tuple[str, ...]] = []
        self.ids: list[np.ndarray] = []  # per stack: node id of each state, -1 if none  [S] int32
        self.node_state: list[np.ndarray] = []
        self.node_stack: list[np.ndarray] = []
        self.n = 0
        self.pending: list[tuple[tuple[str, ...], np.ndarray, np.ndarray]] = []
        self.rows: list[np.ndarray] = []
        self.cols: list[np.ndarray] = []
        self.wts: list[np.ndarray] = []
        self.rew_nodes: list[np.ndarray] = []
        self.rew_vals: list[np.ndarray] = []

    def register(self, stack: tuple[str, ...], states: np.ndarray) -> np.ndarray:
        """Node ids of ``(states, stack)``, creating new nodes (queued for expansion)."""
        k = self.stack_ids.get(stack)
        if k is None:
            k = len(self.stacks)
            self.stack_ids[stack] = k
            self.stacks.append(stack)
            self.ids.append(np.full(self.S, -1, dtype=np.int32))
        table = self.ids[k]
        uniq = np.unique(states)
        new = uniq[table[uniq] < 0]
        if new.size:
            table[new] = np.arange(self.n, self.n + new.size)
            self.n += new.size
            self.node_state.append(new.astype(np.int64))
            self.node_stack.append(np.full(new.size, k, dtype=np.int32))
            self.pending.append((stack, new.astype(np.int64), table[new].copy()))
        return table[states].astype(np.int64)

    def run(self) -> None:
        while self.pending:
            stack, states, nids = self.pending.pop()
            self.descend(stack, states, nids, np.ones(states.size))

    def _choices(
        self, stack: tuple[str, ...], states: np.ndarray, nids: np.ndarray, w: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(states, nids, weights, child column) of every choice the caller makes."""
        caller = self.graph[stack[-1]]
        if self.deterministic:
            cols = np.asarray(self.policy.choices(stack, states), dtype=np.int64)
            if cols.shape != states.shape:
                raise ExecutionError(
                    f"policy.choices({stack!r}, states) returned shape {cols.shape}; expected {states.shape}"
                )
            bad = (cols < 0) | (cols >= len(caller.children))
            if bad.any():
                s = int(states[np.flatnonzero(bad)[0]])
                raise ExecutionError(
                    f"policy.choices({stack!r}) returned column {int(cols[bad][0])} at "
                    f"{self.mdp.space.state(s)!r}; subtask {caller.name!r} has "
                    f"{len(caller.children)} children"
                )
            return states, nids, w, cols
        col_of = {c: j for j, c in enumerate(caller.children)}
        out_s, out_n, out_w, out_c = [], [], [], []
        for s, nid, ws in zip(states.tolist(), nids.tolist(), w.tolist(), strict=True):
            probs = self.policy.probabilities(stack, self.mdp.space.state(s))
            total = 0.0
            for child, p in probs.items():
                if p <= 0:
                    continue
                if child not in col_of:
                    raise ExecutionError(
                        f"subtask {caller.name!r} has no child {child!r} (policy.probabilities at "
                        f"{self.mdp.space.state(s)!r}); children: {', '.join(caller.children)}"
                    )
                out_s.append(s)
                out_n.append(nid)
                out_w.append(ws * p)
                out_c.append(col_of[child])
                total += p
            if abs(total - 1.0) > 1e-8:
                raise ExecutionError(
                    f"policy.probabilities({stack!r}, {self.mdp.space.state(s)!r}) sum to {total:.10g}, "
                    f"expected 1"
                )
        return (
            np.asarray(out_s, dtype=np.int64),
            np.asarray(out_n, dtype=np.int64),
            np.asarray(out_w, dtype=np.float64),
            np.asarray(out_c, dtype=np.int64),
        )

    def descend(self, stack: tuple[str, ...], states: np.ndarray, nids: np.ndarray, w: np.ndarray) -> None:
        if states.size == 0:
            return
        caller = self.graph[stack[-1]]
        states, nids, w, cols = self._choices(stack, states, nids, w)
        for c in np.unique(cols):
            sel = cols == c
            child = caller.children[int(c)]
            if self.graph.is_primitive(child):
                self.step(
                    stack, states[sel], nids[sel], w[sel], self.graph.primitive_index(child), caller.name
                )
                continue
            sub = self.graph[child]
            blocked = sub.terminal[states[sel]]
            if blocked.any():
                s = int(states[sel][np.flatnonzero(blocked)[0]])
                raise ExecutionError(
                    f"subtask {caller.name!r} calls {child!r} at {self.mdp.space.state(s)!r}, "
                    f"where {child!r} "
                    f"is not callable: the state is in its terminal set (stack {' > '.join(stack)})"
                )
            self.descend((*stack, child), states[sel], nids[sel], w[sel])

    def step(
        self, stack: tuple[str, ...], states: np.ndarray, nids: np.ndarray, w: np.ndarray, a: int, caller: str
    ) -> None:
        mdp = self.mdp
        ok = mdp.available[states, a]
        if not ok.all():
            s = int(states[np.flatnonzero(~ok)[0]])
            raise ExecutionError(
                f"subtask {caller!r} chooses action {mdp.actions[a]!r} at {mdp.space.state(s)!r}, "
                f"where it is not available"
            )
        self.rew_nodes.append(nids)
        self.rew_vals.append(w * mdp.rewards[states, a])
        rows = states * self.A + a
        lo = self.T.indptr[rows]
        counts = self.T.indptr[rows + 1] - lo
        src = np.repeat(np.arange(states.size), counts)
        offsets = np.cumsum(counts) - counts
        pos = lo[src] + (np.arange(src.size) - offsets[src])
        s2 = self.T.indices[pos].astype(np.int64)
        p = self.T.data[pos]
        # level[j]: the highest (root-most) frame whose terminal set holds s2[j]; len(stack) if none
        level = np.full(s2.size, len(stack), dtype=np.int64)
        for i in range(len(stack) - 1, -1, -1):
            level[self.graph[stack[i]].terminal[s2]] = i
        for lev in np.unique(level):
            if lev == 0:
                continue  # the root returned: the episode ends, nothing follows
            sel = level == lev
            nxt = self.register(stack[: int(lev)], s2[sel])
            self.rows.append(nids[src[sel]])
            self.cols.append(nxt)
            self.wts.append(mdp.gamma * w[src[sel]] * p[sel])


def _check_ends(W: sp.csr_matrix, chain: _Chain, mdp: TabularMDP) -> None:
    """Refuse (gamma = 1) a chain with nodes from which execution never ends."""
    n = W.shape[0]
    leak = np.asarray(W.sum(axis=1)).ravel() < 1.0 - 1e-12  # some mass leaves: the root returns from here
    coo = W.tocoo()
    reached = reachable_from(n, coo.col.astype(np.int64), coo.row.astype(np.int64), np.flatnonzero(leak))
    if not reached.all():
        k = int(np.flatnonzero(~reached)[0])
        node_state = np.concatenate(chain.node_state)
        node_stack = np.concatenate(chain.node_stack)
        st = mdp.space.state(int(node_state[k]))
        stack = " > ".join(chain.stacks[int(node_stack[k])])
        raise ExecutionError(
            f"with gamma = 1 the executed policy never ends from state {st!r} under stack {stack} "
            f"({int((~reached).sum())} such (state, stack) nodes): its value is undefined"
        )


def _cat(xs: list[np.ndarray], dtype: Any) -> np.ndarray:
    return np.concatenate(xs).astype(dtype) if xs else np.zeros(0, dtype=dtype)


def _start_distribution(mdp: TabularMDP, start: Any) -> tuple[np.ndarray, np.ndarray]:
    """(start weights used for `value`, mask of start states to report)."""
    S = mdp.n_states
    if start is None:
        d = mdp.initial.copy()
        return d, d > 0
    if isinstance(start, str):
        if start != "all":
            raise ModelError(f"start must be None, 'all', a state or a distribution (S,); got {start!r}")
        return mdp.initial.copy(), np.ones(S, dtype=bool)
    if isinstance(start, (State, tuple, int, np.integer)) and not isinstance(start, bool):
        d = np.zeros(S)
        d[mdp.state_index(start)] = 1.0
        return d, d > 0
    d = np.asarray(start, dtype=np.float64)
    if d.shape != (S,):
        raise ModelError(f"start distribution must have shape (S,) = ({S},); got {d.shape}")
    if not np.isfinite(d).all() or (d < 0).any() or abs(d.sum() - 1.0) > 1e-8:
        raise ModelError("start distribution must be finite, non-negative and sum to 1")
    return d, d > 0


def evaluate(
    graph: Any,
    policy: Any,
    start: State | Sequence[Hashable] | int | np.ndarray | str | None = None,
    *,
    method: str = "exact",
    tol: float = 1e-10,
) -> ExecutedValue:
    """Exact expected return of executing ``policy`` on ``graph`` by call and return.

    Parameters
    ----------
    graph : hmdp.taskgraph.TaskGraph
        The task graph; values are in the rewards of ``graph.mdp`` (pseudo-rewards are
        not paid: they only shape subtask policies).
    policy : HierarchicalPolicy
        Deterministic (``policy.deterministic``: vectorized ``choices``) or stochastic
        (``probabilities(stack, state)``).
    start : None, "all", a state, or float array (S,)
        Start states: ``graph.mdp.initial`` (default), every state (``"all"``; ``value``
        then weighs by ``mdp.initial``), one state, or a distribution.
    method : {"exact", "iterative"}
        Solve of ``(I - W) v = r``: sparse direct (default) or Jacobi sweeps to ``tol``
        (for very large chains), both through :func:`hmdp.solvers.policy_evaluation`.
    tol : float
        Tolerance of the iterative solve.

    Returns
    -------
    ExecutedValue
        ``values`` (S,) (NaN outside the start set), ``value`` (start-weighted), and the
        chain (node states, stacks, values).

    Raises
    ------
    ExecutionError
        When the policy makes a choice execution would refuse (no such child, a child that
        is not callable, an unavailable action).
    """
    from hmdp.solvers import policy_evaluation

    mdp = _check_graph(graph)
    _check_policy(policy)
    if not getattr(policy, "deterministic", False) and not callable(getattr(policy, "probabilities", None)):
        raise ModelTypeError("a stochastic policy needs probabilities(stack, state) to be evaluated exactly")
    dist, report = _start_distribution(mdp, start)
    root = graph.root
    chain = _Chain(graph, policy, mdp)
    live_starts = np.flatnonzero(report & ~root.terminal)
    start_ids = chain.register((root.name,), live_starts) if live_starts.size else np.zeros(0, dtype=np.int64)
    chain.run()
    n = chain.n
    log.debug("evaluate: %d nodes over %d call stacks", n, len(chain.stacks))
    values = np.full(mdp.n_states, np.nan)
    values[report & root.terminal] = 0.0
    if n:
        W = sp.csr_matrix(
            (_cat(chain.wts, np.float64), (_cat(chain.rows, np.int64), _cat(chain.cols, np.int64))),
            shape=(n, n),
        )
        W.sum_duplicates()
        r = np.bincount(
            _cat(chain.rew_nodes, np.int64), weights=_cat(chain.rew_vals, np.float64), minlength=n
        )
        if mdp.gamma >= 1.0:
            _check_ends(W, chain, mdp)
        model = SMDP.from_arrays(W, r[:, None])
        node_values = policy_evaluation(model, np.zeros(n, dtype=np.int64), method=method, tol=tol)
        values[live_starts] = node_values[start_ids]
        node_states = np.concatenate(chain.node_state)
        node_stacks = np.concatenate(chain.node_stack)
        nnz = int(W.nnz)
    else:
        node_values = np.zeros(0)
        node_states = np.zeros(0, dtype=np.int64)
        node_stacks = np.zeros(0, dtype=np.int32)
        nnz = 0
    value = (
        float(np.dot(dist[dist > 0], values[dist > 0]))
        if np.isfinite(values[dist > 0]).all()
        else float("nan")
    )
    return ExecutedValue(
        values=values,
        value=value,
        start=dist,
        node_states=node_states,
        node_stacks=node_stacks,
        node_values=np.asarray(node_values, dtype=np.float64),
        stacks=tuple(chain.stacks),
        n_transitions=nnz,
    )
