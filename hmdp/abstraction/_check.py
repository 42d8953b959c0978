"""Safe state abstraction: the conditions, checked on the model, and the calling contexts.

A subtask ``i`` keeps variables ``K`` and drops the others (max-node irrelevance,
Dietterich 2000, section 5.1). Its abstract SMDP is built from one representative full
state per abstract state, so the abstraction is *safe* (the abstract model is the full
one, state for state) when, on the subtask's active states:

1. **rewards and transitions** -- for every primitive action in the subtask's subtree
   (its own and its descendants': they all run while it is on the stack), the expected
   reward, the kept variables' successor distribution and the change of every dropped
   variable are the same at all full states with the same kept values;
2. **unchanged or constant** -- each dropped variable is either left unchanged by every
   such transition (the caller's value carries through the call) or constant on the
   active states (the abstract state then fixes the full state there; Put drops
   ``passenger``, which is "taxi" all through Put and changes only on the exit step);
3. **termination** -- whether a successor ends the call (the subtask's predicate, the
   MDP's terminal states, and the termination of any caller that can interrupt it, see
   below) and the pseudo-reward paid there agree across each abstract state;
4. **children** -- which children can be called agrees across each abstract state, and no
   child keeps a variable that the subtask drops as unchanged (the child's choices
   could then depend on it).

The conditions are checked on the states reachable from ``mdp.initial`` (gymnasium's
Taxi has states that no episode reaches, e.g. the passenger at its destination with the
taxi elsewhere, where the MDP's terminal set depends on the dropped destination; the
abstraction is exact on every reachable state). ``solve_hierarchy`` solves the states
outside that scope again on full states (an :class:`Analyzer` without abstraction,
restricted to their forward closure, ``region``), so its values are exact everywhere;
``solve_hierarchy(abstraction=False)`` works on full states throughout.

Calling contexts
----------------
A call ends as soon as the state is terminal for the callee *or any subtask above it*.
A child ``g`` called by ``c`` can be interrupted by ``c``'s termination only through a
primitive transition, taken while both run, from a state active for both into a state
where ``c`` (in its own context) ends but ``g`` does not. When no such transition exists
(Taxi: no move changes ``passenger``), ``g`` has one solution shared by every caller;
otherwise ``g`` is solved in that context, with the caller's terminal set added to its
own (no pseudo-reward is paid at states where only the caller ends), and condition 3
covers the added states.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from hmdp._csr import row_ranges
from hmdp._space import State
from hmdp.abstraction import _kernels as _k
from hmdp.abstraction._projection import Projection

if TYPE_CHECKING:
    from hmdp.taskgraph._graph import BoundSubtask, TaskGraph

__all__ = ["AbstractionViolation", "check_abstractions"]

_R_TOL = 1e-9
_P_TOL = 1e-12

NodeKey = tuple[str, str | None]


@dataclass(frozen=True)
class AbstractionViolation:
    """One way in which a subtask's abstraction is unsafe on the model.

    Attributes
    ----------
    subtask : str
        The subtask whose abstraction fails.
    variable : str
        The dropped variable at fault.
    state : State
        An example full state where it shows.
    condition : str
        ``"reward"``, ``"transition"``, ``"unchanged-or-constant"``, ``"termination"``,
        ``"pseudo-reward"``, ``"children"`` or ``"child-abstraction"``.
    message : str
        A sentence saying what differs and where.
    """

    subtask: str
    variable: str
    state: State
    condition: str
    message: str

    def __str__(self) -> str:
        return self.message


@dataclass(eq=False)
class Node:
    """A subtask in one calling context (internal)."""

    key: NodeKey
    task: BoundSubtask
    terminal: np.ndarray  # [S] bool: where a call in this context ends
    interrupted: bool  # True when a caller's termination can end it early
    paths: list[tuple[str, ...]] = field(default_factory=list)
    children: dict[str, NodeKey] = field(default_factory=dict)
    # filled by Analyzer.fibers
    projection: Projection | None = None
    states: np.ndarray | None = None  # [n] abstract ids of the active abstract states
    reps: np.ndarray | None = None  # [n] representative full state of each
    lookup: np.ndarray | None = None  # [projection.size] row of each abstract id, -1 when not active
    invariant: tuple[str, ...] = ()  # dropped variables left unchanged (the call's "slice")
    constant: tuple[str, ...] = ()  # dropped variables constant on the active states


def _digest(mask: np.ndarray) -> str:
    return hashlib.blake2b(np.packbits(mask).tobytes(), digest_size=12).hexdigest()


class Analyzer:
    """Calling contexts, fibers and safety conditions of a graph (shared by the check and the solver)."""

    def __init__(
        self, graph: TaskGraph, *, abstraction: bool = True, region: np.ndarray | None = None
    ) -> None:
        self.graph = graph
        self.mdp = graph.mdp
        self.space = graph.mdp.space
        self.abstraction = abstraction
        S = self.mdp.n_states
        if region is not None and abstraction:
            raise ValueError("internal: a region restricts full-state solves only")  # pragma: no cover
        #: bool (S,) or None: without abstraction, solve only the states of this set (closed under
        #: every action: the solver's full-state pass over the states outside the checked scope)
        self.region = region
        self.scope: np.ndarray = graph.reachable if abstraction else np.ones(S, dtype=bool)
        if region is not None:
            self.scope = region
        self._phi: dict[tuple[str, ...], np.ndarray] = {}
        self._canon: dict[tuple[str, ...], np.ndarray] = {}
        self._codes: np.ndarray | None = None
        self._U: np.ndarray | None = None
        self._changed_idx: dict[int, dict[str, np.ndarray]] = {}
        self._boundary: dict[NodeKey, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._changed: dict[int, dict[str, np.ndarray]] = {}
        self._bad: dict[tuple[int, tuple[str, ...]], np.ndarray] = {}
        self.nodes: dict[NodeKey, Node] = {}
        self.order: list[NodeKey] = []  # children before parents
        self.path_key: dict[tuple[str, ...], NodeKey] = {}
        self._walk()

    # ---- helpers ----------------------------------------------------------------------------------
    def code(self, name: str, idx: np.ndarray) -> np.ndarray:
        """Codes of variable ``name`` at full indices ``idx``."""
        p = self.space.position(name)
        return (idx // self.space.radix[p]) % self.space.shape[p]

    def projection(self, task: BoundSubtask) -> Projection:
        """Return the projection used for ``task`` (the identity without abstraction)."""
        return task.projection if self.abstraction else Projection(self.space, None)

    def phi(self, proj: Projection) -> np.ndarray:
        """Abstract index of every full state under ``proj`` (cached)."""
        hit = self._phi.get(proj.kept)
        if hit is None:
            hit = proj.project()
            self._phi[proj.kept] = hit
        return hit

    @property
    def codes(self) -> np.ndarray:
        """Value codes of every state, int32 (S, k) (cached)."""
        if self._codes is None:
            self._codes = np.ascontiguousarray(self.space.decode(), dtype=np.int32)
        return self._codes

    def canonical(self, proj: Projection) -> np.ndarray:
        """First non-terminal state of each fiber, in scope where the fiber has one; -1 if none (cached)."""
        hit = self._canon.get(proj.kept)
        if hit is None:
            phi = self.phi(proj)
            hit = np.full(proj.size, -1, dtype=np.int64)
            idx = np.flatnonzero(~self.mdp.terminal)[::-1]
            hit[phi[idx]] = idx
            idx = idx[self.scope[idx]]
            hit[phi[idx]] = idx
            self._canon[proj.kept] = hit
        return hit

    def actions(self, task: BoundSubtask) -> list[int]:
        """Return the indices of the primitive actions of ``task``'s subtree."""
        return [self.graph.primitive_index(a) for a in task.primitives]

    def boundary(self, node: Node) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Transitions (s, a, s') from the node's active in-scope states into its terminal set."""
        hit = self._boundary.get(node.key)
        if hit is None:
            src = ~node.terminal & self.scope
            hit = self.graph.crossing(src, node.terminal, self.actions(node.task))
            self._boundary[node.key] = hit
        return hit

    # ---- contexts ---------------------------------------------------------------------------------
    def _walk(self) -> None:
        g = self.graph

        def visit(
            task: BoundSubtask, terminal: np.ndarray, key: NodeKey, interrupted: bool, path: tuple[str, ...]
        ) -> None:
            self.path_key[path] = key
            node = self.nodes.get(key)
            first = node is None
            if node is None:
                node = Node(key=key, task=task, terminal=terminal, interrupted=interrupted)
                self.nodes[key] = node
                if task.subtask_children:
                    bs, ba, bn = self.boundary(node)
                    for cname in task.subtask_children:
                        child = g.subtask(cname)
                        cacts = np.asarray(self.actions(child), dtype=np.int64)
                        hit = ~child.terminal[bs] & np.isin(ba, cacts) & ~child.terminal[bn]
                        if hit.any():
                            ct = child.terminal | terminal
                            node.children[cname] = (cname, _digest(ct))
                        else:
                            node.children[cname] = (cname, None)
            node.paths.append(path)
            for cname in task.subtask_children:
                ckey = node.children[cname]
                child = g.subtask(cname)
                if ckey[1] is None:
                    visit(child, child.terminal, ckey, False, (*path, cname))
                else:
                    visit(child, child.terminal | terminal, ckey, True, (*path, cname))
            if first:
                self.order.append(key)

        visit(g.root, g.root.terminal, (g.root.name, None), False, (g.root.name,))

    # ---- fibers -----------------------------------------------------------------------------------
    def fibers(self, node: Node, *, full_check: bool) -> Node:
        """Fill the node's abstract states, representatives and variable classes."""
        if node.states is not None:
            return node
        proj = self.projection(node.task)
        node.projection = proj
        active = ~node.terminal
        if proj.is_identity:
            states = np.flatnonzero(active if self.region is None else active & self.region).astype(np.int64)
            lookup = np.full(self.mdp.n_states, -1, dtype=np.int64)
            lookup[states] = np.arange(states.size)
            node.states, node.reps, node.lookup = states, states, lookup
            return node
        phi = self.phi(proj)
        # start from each fiber's canonical representative (shared by all subtasks with this
        # projection); only fibers whose canonical state is terminal here need a search
        rep_of = self.canonical(proj).copy()
        E = node.terminal
        has = rep_of >= 0
        stale = np.zeros(proj.size, dtype=bool)
        stale[has] = E[rep_of[has]]
        if stale.any():
            rep_of[stale] = -1
            idx = np.flatnonzero(stale[phi] & active)[::-1]
            if idx.size:
                rep_of[phi[idx]] = idx
                idx_scope = idx[self.scope[idx]]
                rep_of[phi[idx_scope]] = idx_scope  # prefer representatives in scope
        states = np.flatnonzero(rep_of >= 0).astype(np.int64)
        lookup = np.full(proj.size, -1, dtype=np.int64)
        lookup[states] = np.arange(states.size)
        node.states, node.reps, node.lookup = states, rep_of[states], lookup
        # which dropped variables are unchanged by the subtree's transitions
        acts = self.actions(node.task)
        if full_check:
            where = active & self.scope
            changed = {v: any(bool(where[self.changed_at(a)[v]].any()) for a in acts) for v in proj.dropped}
        else:
            changed = self._changed_at(node.reps, acts, proj.dropped)
        node.invariant = tuple(v for v in proj.dropped if not changed[v])
        node.constant = tuple(v for v in proj.dropped if changed[v])
        return node

    def _entries(self, states: np.ndarray, a: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """CSR entries of rows (s, a): (source s per entry, successor, probability)."""
        T = self.mdp.transitions
        A = self.mdp.n_actions
        rows = states * A + a
        starts = T.indptr[rows]
        lens = T.indptr[rows + 1] - starts
        pos = row_ranges(starts, lens)
        return np.repeat(states, lens), T.indices[pos].astype(np.int64), T.data[pos]

    def _changed_at(self, states: np.ndarray, acts: list[int], names: tuple[str, ...]) -> dict[str, bool]:
        T = self.mdp.transitions
        bits = np.zeros(states.size, dtype=np.int64)
        found = 0
        for a in acts:
            _k.changed_variables(
                T.indptr,
                T.indices,
                self.mdp.n_actions,
                int(a),
                np.ascontiguousarray(states, dtype=np.int64),
                np.empty((0, len(self.space.shape)), dtype=np.int32),  # no table: codes from the radix
                self.space.radix.astype(np.int64),
                np.asarray(self.space.shape, dtype=np.int64),
                bits,
            )
            found |= int(np.bitwise_or.reduce(bits)) if bits.size else 0
        return {v: bool((found >> self.space.position(v)) & 1) for v in names}

    def changed(self, a: int) -> dict[str, np.ndarray]:
        """Per variable, the in-scope non-terminal states where action ``a`` can change it (cached)."""
        hit = self._changed.get(a)
        if hit is None:
            U = np.flatnonzero(self.scope & ~self.mdp.terminal).astype(np.int64)
            T = self.mdp.transitions
            bits = np.zeros(U.size, dtype=np.int64)
            _k.changed_variables(
                T.indptr,
                T.indices,
                self.mdp.n_actions,
                int(a),
                U,
                self.codes,
                self.space.radix.astype(np.int64),
                np.asarray(self.space.shape, dtype=np.int64),
                bits,
            )
            hit = {}
            for p, v in enumerate(self.space.names):
                m = np.zeros(self.mdp.n_states, dtype=bool)
                m[U[(bits >> p) & 1 == 1]] = True
                hit[v] = m
            self._changed[a] = hit
        return hit

    def changed_at(self, a: int) -> dict[str, np.ndarray]:
        """As :meth:`changed`, as index arrays (usually short) (cached)."""
        hit = self._changed_idx.get(a)
        if hit is None:
            hit = {v: np.flatnonzero(m) for v, m in self.changed(a).items()}
            self._changed_idx[a] = hit
        return hit

    def mismatch(self, states: np.ndarray, reps: np.ndarray, a: int, proj: Projection) -> np.ndarray:
        """Bool (n,): rows (s, a) that differ from (rep, a) in reward, availability or successors."""
        mdp = self.mdp
        T = mdp.transitions
        kept = np.asarray([n in proj.kept for n in self.space.names], dtype=np.bool_)
        out = np.zeros(states.size, dtype=np.bool_)
        _k.row_mismatch(
            T.indptr,
            T.indices,
            T.data,
            mdp.rewards,
            mdp.available,
            mdp.n_actions,
            int(a),
            np.ascontiguousarray(states, dtype=np.int64),
            np.ascontiguousarray(reps, dtype=np.int64),
            self.codes,
            kept,
            _R_TOL,
            _P_TOL,
            out,
        )
        return out

    def bad_in_scope(self, a: int, proj: Projection) -> np.ndarray:
        """In-scope non-terminal states whose row under ``a`` differs from their fiber's (cached).

        Rows that agree on the fibers of a kept set agree on the (finer) fibers of any larger
        kept set, so a clean result for a subset of ``proj.kept`` answers without a scan.
        """
        key = (a, proj.kept)
        hit = self._bad.get(key)
        if hit is None:
            kept = set(proj.kept)
            for (a2, k2), m in self._bad.items():
                if a2 == a and set(k2) <= kept and not m.any():
                    self._bad[key] = m
                    return m
            if self._U is None:
                self._U = np.flatnonzero(self.scope & ~self.mdp.terminal)
            U = self._U
            rep = self.canonical(proj)[self.phi(proj)[U]]
            hit = np.zeros(self.mdp.n_states, dtype=bool)
            hit[U[self.mismatch(U, rep, a, proj)]] = True
            self._bad[key] = hit
        return hit

    # ---- the check --------------------------------------------------------------------------------
    def violations(self, node: Node) -> list[AbstractionViolation]:
        """Every condition of the module docstring that fails for this node (one example each)."""
        self.fibers(node, full_check=True)
        proj = node.projection
        if proj is None or node.reps is None or node.lookup is None or proj.is_identity:
            return []
        task = node.task
        space = self.space
        out: list[AbstractionViolation] = []
        seen: set[tuple[str, str]] = set()
        phi = self.phi(proj)
        lazy: dict[str, np.ndarray] = {}

        def where_() -> np.ndarray:  # in-scope active states (computed on first use)
            if "where" not in lazy:
                lazy["where"] = np.flatnonzero(~node.terminal & self.scope)
            return lazy["where"]

        def rep_() -> np.ndarray:  # the representative of each
            if "rep" not in lazy:
                lazy["rep"] = node.reps[node.lookup[phi[where_()]]]  # type: ignore[index]
            return lazy["rep"]

        def add(variable: str, s: int, condition: str, message: str) -> None:
            if (variable, condition) in seen:
                return
            seen.add((variable, condition))
            st = space.state(int(s))
            out.append(
                AbstractionViolation(
                    task.name, variable, st, condition, f"subtask {task.name!r}: {message} (at {st!r})"
                )
            )

        def differing(s: int, r: int) -> str:
            for v in proj.dropped:
                if self.code(v, np.asarray([s]))[0] != self.code(v, np.asarray([r]))[0]:
                    return v
            return proj.dropped[0]

        # 2. unchanged or constant
        live = ~node.terminal & self.scope
        for v in node.constant:
            codes = self.code(v, where_())
            if codes.size and (codes != codes[0]).any():
                changer, example = "?", int(where_()[int(np.flatnonzero(codes != codes[0])[0])])
                for a in self.actions(task):
                    m = self.changed(a)[v] & live
                    if m.any():
                        changer, example = self.mdp.actions[a], int(np.flatnonzero(m)[0])
                        break
                add(
                    v,
                    example,
                    "unchanged-or-constant",
                    f"drops variable {v!r}, which is neither left unchanged by its transitions "
                    f"(action {changer!r} "
                    f"changes it here) nor constant on its active states",
                )
        # 1. rewards and transitions
        for a in self.actions(task):
            bad_states = self.bad_in_scope(a, proj)
            if not bad_states.any() or not (bad_states & live).any():
                continue
            where, rep = where_(), rep_()
            bad = self.mismatch(where, rep, a, proj)
            for k in np.flatnonzero(bad)[:1]:
                s, r = int(where[k]), int(rep[k])
                v = differing(s, r)
                name = self.mdp.actions[a]
                if abs(self.mdp.rewards[s, a] - self.mdp.rewards[r, a]) > _R_TOL:
                    add(
                        v,
                        s,
                        "reward",
                        f"the reward of {name!r} depends on dropped variable {v!r} "
                        f"({self.mdp.rewards[s, a]:g} here, "
                        f"{self.mdp.rewards[r, a]:g} at {space.state(r)!r})",
                    )
                else:
                    add(
                        v,
                        s,
                        "transition",
                        f"the transitions of {name!r} depend on dropped variable {v!r} "
                        f"(they differ from those at {space.state(r)!r})",
                    )
        # 4. children
        for cname in task.subtask_children:
            child = self.graph.subtask(cname)
            where, rep = where_(), rep_()
            diff = child.terminal[where] != child.terminal[rep]
            if diff.any():
                k = int(np.flatnonzero(diff)[0])
                s, r = int(where[k]), int(rep[k])
                add(
                    differing(s, r),
                    s,
                    "children",
                    f"whether child {cname!r} can be called depends on dropped variable {differing(s, r)!r} "
                    f"(not the same at {space.state(r)!r})",
                )
            ckept = set(self.projection(child).kept)
            for v in node.invariant:
                if v in ckept and live.any():
                    add(
                        v,
                        int(np.flatnonzero(live)[0]),
                        "child-abstraction",
                        f"drops variable {v!r}, but its child {cname!r} keeps it "
                        f"(the child's choices may depend "
                        f"on it)",
                    )
        # 3. termination: successors that end the call must do so at every full state of the abstract state
        E = node.terminal
        inv = list(node.invariant)

        def shift(idx: np.ndarray, frm: np.ndarray, to: np.ndarray) -> np.ndarray:
            out_ = idx.copy()
            for v in inv:
                p = space.position(v)
                out_ += (self.code(v, to) - self.code(v, frm)) * space.radix[p]
            return out_

        bs, ba, bn = self.boundary(node)
        if bs.size:
            r = node.reps[node.lookup[phi[bs]]]
            twin = shift(bn, bs, r)
            diff = ~E[twin]
            pr = task.pseudo_rewards
            diff_pr = ~diff & task.terminal[bn] & (np.abs(pr[bn] - pr[twin]) > _R_TOL)
            for mask, cond, what in ((diff, "termination", "ends"), (diff_pr, "pseudo-reward", "pays")):
                if mask.any():
                    k = int(np.flatnonzero(mask)[0])
                    v = differing(int(bs[k]), int(r[k])) if inv else proj.dropped[0]
                    add(
                        v,
                        int(bs[k]),
                        cond,
                        f"{self.mdp.actions[int(ba[k])]!r} leads to {space.state(int(bn[k]))!r}, "
                        f"where the call {what} differently than at the matching successor of "
                        f"{space.state(int(r[k]))!r}; the "
                        f"termination depends on dropped variable {v!r}",
                    )
        # the mirror: representatives' exits must be exits from every full state of their abstract state
        reps_scope = np.zeros(self.mdp.n_states, dtype=bool)
        reps_scope[node.reps] = True
        reps_scope &= self.scope
        rs, ra, rn = self.graph.crossing(reps_scope, E, self.actions(task))
        if rs.size and inv:
            fib = phi[rs]
            order = np.argsort(fib, kind="stable")
            fib_sorted = fib[order]
            # a lookup over abstract states, not np.isin (which sorts both arrays): O(states)
            exiting = np.zeros(proj.size, dtype=bool)
            exiting[fib_sorted] = True
            w = where_()
            members = w[exiting[phi[w]]]
            lo = np.searchsorted(fib_sorted, phi[members], side="left")
            hi = np.searchsorted(fib_sorted, phi[members], side="right")
            pos = order[row_ranges(lo, hi - lo)]
            m = np.repeat(members, hi - lo)
            twin = shift(rn[pos], rs[pos], m)
            diff = ~E[twin]
            if diff.any():
                k = int(np.flatnonzero(diff)[0])
                s, r = int(m[k]), int(rs[pos][k])
                v = differing(s, r)
                add(
                    v,
                    s,
                    "termination",
                    f"{self.mdp.actions[int(ra[pos][k])]!r} ends the call from {space.state(r)!r} "
                    f"but not from "
                    f"here (it reaches {space.state(int(twin[k]))!r}); the termination depends on dropped "
                    f"variable {v!r}",
                )
        return out


def check_abstractions(graph: TaskGraph) -> list[AbstractionViolation]:
    """Check every subtask's state abstraction on the model, in every calling context.

    Parameters
    ----------
    graph : TaskGraph

    Returns
    -------
    list of AbstractionViolation
        Empty when every abstraction is safe; otherwise one entry per subtask, dropped
        variable and condition, each with an example state (see the module docstring for
        the conditions).
    """
    an = Analyzer(graph, abstraction=True)
    out: list[AbstractionViolation] = []
    for key in an.order:
        for v in an.violations(an.nodes[key]):
            if v not in out:
                out.append(v)
    return out


def describe_violations(violations: list[AbstractionViolation], limit: int = 5) -> str:
    """Format the first ``limit`` violations, one line each (for error messages)."""
    lines = [str(v) for v in violations[:limit]]
    if len(violations) > limit:
        lines.append(f"... and {len(violations) - limit} more")
    return "\n".join(lines)
