"""The bound task graph: subtask definitions evaluated on a :class:`~hmdp.TabularMDP`.

:class:`TaskGraph` resolves children (action names, subtask objects, parameterized
families, subtask names), orders the bound subtasks children first, evaluates every
termination predicate and pseudo-reward once over the full state space (vectorized
predicates in numpy time) and validates the result. Every error is a
:class:`~hmdp.TaskGraphError` naming the subtask at fault:

- a cycle (``Root -> A -> B -> A``), an unknown child name, empty children, a name used
  twice, an abstraction naming an unknown variable;
- a predicate or pseudo-reward that raises or returns the wrong kind (non-bool, wrong
  shape, non-finite);
- a subtask whose terminal set (own predicate or the MDP's terminal states) is empty, or
  cannot be entered from any of its active states by its primitive actions (unreachable
  under every policy), or that has an active state where no child can be called;
- a subtask that may run (called from the states reachable from ``mdp.initial``) in a
  state from which its terminal set cannot be reached by any policy of its primitives
  (unless the definition says ``must_terminate=False``).
"""

from __future__ import annotations

from collections.abc import Hashable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.sparse as sp

from hmdp._csr import row_ranges
from hmdp._errors import ModelTypeError, TaskGraphError
from hmdp._mdp import TabularMDP
from hmdp._space import State
from hmdp.abstraction._projection import Projection
from hmdp.taskgraph._subtask import Columns, ParameterizedSubtask, Subtask

if TYPE_CHECKING:
    import networkx as nx

    from hmdp.abstraction._check import AbstractionViolation

__all__ = ["BoundSubtask", "TaskGraph"]


@dataclass(frozen=True, eq=False)
class BoundSubtask:
    """A subtask evaluated on a graph's model; masks are over FULL flat state indices.

    Attributes
    ----------
    name : str
        ``"Get"``, ``"Nav(R)"``.
    family : str
        The definition's name (``"Nav"`` for ``"Nav(R)"``).
    parameter : (str, value) or None
        The binding of a parameterized subtask.
    children : tuple of str
        Child names in order: primitive action names and subtask names.
    abstraction : tuple of str
        Kept variables (every variable when the definition gave none).
    projection : Projection
        Full state -> abstract state over the kept variables.
    terminal : bool array, shape (S,)
        Where the subtask ends: its predicate or the MDP's terminal states.
    own_terminal : bool array, shape (S,)
        Its predicate alone.
    pseudo_rewards : float array, shape (S,)
        Pseudo-reward paid on reaching each terminal state (0 elsewhere).
    primitives : tuple of str
        Every primitive action in its subtree (its own and its descendants').
    spec : Subtask
        The definition.
    """

    name: str
    family: str
    parameter: tuple[str, Hashable] | None
    children: tuple[str, ...]
    primitive_children: tuple[str, ...]
    subtask_children: tuple[str, ...]
    abstraction: tuple[str, ...]
    projection: Projection
    terminal: np.ndarray  # [S] bool
    own_terminal: np.ndarray  # [S] bool
    pseudo_rewards: np.ndarray  # [S] float64
    primitives: tuple[str, ...]
    spec: Subtask = field(repr=False)
    declared_abstraction: bool = True

    @property
    def active(self) -> np.ndarray:
        """Where the subtask runs (not terminal), bool array (S,)."""
        return ~self.terminal

    def _index(self, state: Any) -> int:
        if isinstance(state, (int, np.integer)) and not isinstance(state, bool):
            return int(state)
        return self.projection.full.index(state)

    def is_terminal(self, state: State | Sequence[Hashable] | int) -> bool:
        """Whether the subtask ends at ``state`` (State, tuple of values or index)."""
        return bool(self.terminal[self._index(state)])

    def is_active(self, state: State | Sequence[Hashable] | int) -> bool:
        """Whether the subtask runs at ``state``."""
        return not self.is_terminal(state)

    def __repr__(self) -> str:
        return (
            f"BoundSubtask({self.name!r}, children={list(self.children)!r}, "
            f"abstraction={list(self.abstraction)!r}, terminal={int(self.terminal.sum())})"
        )


def _describe(space: Any, s: int) -> str:
    return f"state {s} {space.state(int(s))!r}"


#: deepest chain of nested subtasks a graph may have (root included): the abstraction analysis and
#: the solver recurse once or twice per level, well within Python's default recursion limit
MAX_DEPTH = 200


class TaskGraph:
    """A MAXQ task graph bound to a flat model.

    Parameters
    ----------
    mdp : TabularMDP
        The flat model whose primitive actions the leaves call.
    root : Subtask
        The root subtask (a binding ``p.bind(v)`` is fine; a :class:`ParameterizedSubtask` is not).

    Attributes
    ----------
    mdp : TabularMDP
    root : BoundSubtask
    subtasks : tuple of BoundSubtask
        Every bound subtask reachable from the root, children before parents (root last).
    """

    def __init__(self, mdp: TabularMDP, root: Subtask) -> None:
        if not isinstance(mdp, TabularMDP):
            raise ModelTypeError(f"mdp must be a TabularMDP; got {type(mdp).__name__}")
        if isinstance(root, ParameterizedSubtask):
            raise TaskGraphError(
                f"root {root.name!r} is a ParameterizedSubtask; give one binding, "
                f"e.g. {root.name}.bind(value)"
            )
        if not isinstance(root, Subtask):
            raise TaskGraphError(f"root must be a Subtask; got {type(root).__name__}")
        self.mdp: TabularMDP = mdp
        self._actions = {a: i for i, a in enumerate(mdp.actions)}
        specs = self._collect(root)
        order, kids = self._order(root, specs)
        self._columns: Columns | None = None
        self._states: list[State] | None = None
        self._transposed: sp.csr_matrix | None = None
        self._reachable: np.ndarray | None = None
        bound: dict[str, BoundSubtask] = {}
        for name in order:
            bound[name] = self._bind(specs[name], kids[name], bound)
        self._by_name = bound
        self.subtasks: tuple[BoundSubtask, ...] = tuple(bound[n] for n in order)
        self.root: BoundSubtask = bound[root.name]
        for t in self.subtasks:
            self._validate_reachable(t)
        self._validate_termination()
        self._columns = None  # free the decoded columns
        self._states = None

    # ---- resolution ------------------------------------------------------------------------------
    def _collect(self, root: Subtask) -> dict[str, Subtask]:
        """Every subtask definition reachable by object reference, by name (bindings expanded)."""
        specs: dict[str, Subtask] = {}
        families: dict[str, ParameterizedSubtask] = {}
        stack: list[Subtask] = [root]
        while stack:
            t = stack.pop()
            seen = specs.get(t.name)
            if seen is not None:
                if seen is not t:
                    raise TaskGraphError(f"subtask name {t.name!r} is used by two different subtasks")
                continue
            if t.name in self._actions:
                raise TaskGraphError(f"subtask {t.name!r} has the name of a primitive action")
            specs[t.name] = t
            for k in t.children:
                if isinstance(k, ParameterizedSubtask):
                    other = families.get(k.name)
                    if other is not None and other is not k:
                        raise TaskGraphError(f"subtask name {k.name!r} is used by two different subtasks")
                    families[k.name] = k
                    stack.extend(k.bindings())
                elif isinstance(k, Subtask):
                    stack.append(k)
        self._families = families
        return specs

    def _resolve(self, parent: Subtask, child: Any, specs: dict[str, Subtask]) -> list[str]:
        if isinstance(child, ParameterizedSubtask):
            return [b.name for b in child.bindings()]
        if isinstance(child, Subtask):
            return [child.name]
        if child in self._actions:
            return [child]
        if child in specs:
            return [child]
        fam = self._families.get(child)
        if fam is not None:
            return [b.name for b in fam.bindings()]
        raise TaskGraphError(
            f"subtask {parent.name!r}: unknown child {child!r}; "
            f"primitive actions: {', '.join(self.mdp.actions)}; "
            f"subtasks: {', '.join(sorted(specs)) or '(none)'}"
        )

    def _order(self, root: Subtask, specs: dict[str, Subtask]) -> tuple[list[str], dict[str, list[str]]]:
        kids: dict[str, list[str]] = {}
        for name, t in specs.items():
            out: list[str] = []
            for k in t.children:
                for n in self._resolve(t, k, specs):
                    if n in out:
                        raise TaskGraphError(f"subtask {name!r}: child {n!r} is listed twice")
                    out.append(n)
            kids[name] = out
        order: list[str] = []
        state: dict[str, int] = {root.name: 1}  # 1 on the path, 2 done
        # depth-first, children before parents, with an explicit stack: a graph may be deeper than
        # Python's recursion limit. path[i] is a subtask on the current path, nxt[i] its next child
        path: list[str] = [root.name]
        nxt: list[int] = [0]
        while path:
            n, i = path[-1], nxt[-1]
            if i == len(kids[n]):
                path.pop()
                nxt.pop()
                state[n] = 2
                order.append(n)
                continue
            nxt[-1] = i + 1
            k = kids[n][i]
            if k in self._actions:
                continue
            st = state.get(k, 0)
            if st == 1:
                cyc = [*path[path.index(k) :], k]
                raise TaskGraphError(f"subtask {k!r} is part of a cycle: {' -> '.join(cyc)}")
            if st == 0:
                state[k] = 1
                path.append(k)
                nxt.append(0)
        # the analysis and the solver walk call paths recursively: refuse a graph deeper than they can
        depth: dict[str, int] = {}
        for n in order:  # children first
            depth[n] = 1 + max((depth[k] for k in kids[n] if k in depth), default=0)
        if depth[root.name] > MAX_DEPTH:
            raise TaskGraphError(
                f"the task graph is {depth[root.name]} subtasks deep from {root.name!r}; at most "
                f"{MAX_DEPTH} levels are supported"
            )
        return order, kids

    # ---- evaluation ------------------------------------------------------------------------------
    def _cols(self) -> Columns:
        if self._columns is None:
            self._columns = Columns(self.mdp.space)
        return self._columns

    def _state_list(self) -> list[State]:
        if self._states is None:
            self._states = list(self.mdp.space)
        return self._states

    def _eval_predicate(self, t: Subtask) -> np.ndarray:
        S = self.mdp.n_states
        if t.vectorized:
            try:
                out = t._call_terminates(self._cols())
            except Exception as exc:
                raise TaskGraphError(
                    f"subtask {t.name!r}: vectorized termination predicate raised {type(exc).__name__}: {exc}"
                ) from exc
            if not isinstance(out, np.ndarray) or out.dtype != np.bool_ or out.shape != (S,):
                got = f"{type(out).__name__}" + (
                    f" of dtype {out.dtype} and shape {out.shape}" if isinstance(out, np.ndarray) else ""
                )
                raise TaskGraphError(
                    f"subtask {t.name!r}: vectorized termination predicate must return a bool array of shape "
                    f"({S},); got {got}"
                )
            return out.copy()
        mask = np.zeros(S, dtype=bool)
        for i, st in enumerate(self._state_list()):
            try:
                v = t._call_terminates(st)
            except Exception as exc:
                raise TaskGraphError(
                    f"subtask {t.name!r}: termination predicate raised {type(exc).__name__}: {exc} at {st!r}"
                ) from exc
            if not isinstance(v, (bool, np.bool_)):
                raise TaskGraphError(
                    f"subtask {t.name!r}: termination predicate must return a bool; got {v!r} at {st!r}"
                )
            mask[i] = bool(v)
        return mask

    def _eval_pseudo(self, t: Subtask, terminal: np.ndarray) -> np.ndarray:
        S = self.mdp.n_states
        out = np.zeros(S)
        if t.pseudo_reward is None:
            return out
        idx = np.flatnonzero(terminal)
        if t.vectorized:
            try:
                vals = t._call_pseudo(Columns(self.mdp.space, idx))
            except Exception as exc:
                raise TaskGraphError(
                    f"subtask {t.name!r}: vectorized pseudo_reward raised {type(exc).__name__}: {exc}"
                ) from exc
            try:
                arr = np.asarray(vals, dtype=np.float64) if np.ndim(vals) else np.full(idx.size, float(vals))
            except (TypeError, ValueError) as exc:
                raise TaskGraphError(
                    f"subtask {t.name!r}: vectorized pseudo_reward must return real numbers; got "
                    f"{type(vals).__name__} ({exc})"
                ) from exc
            if arr.shape != idx.shape:
                raise TaskGraphError(
                    f"subtask {t.name!r}: vectorized pseudo_reward must return shape ({idx.size},) over the "
                    f"terminal states; got {arr.shape}"
                )
        else:
            arr = np.empty(idx.size)
            for j, s in enumerate(idx):
                st = self.mdp.space.state(int(s))
                try:
                    v = t._call_pseudo(st)
                except Exception as exc:
                    raise TaskGraphError(
                        f"subtask {t.name!r}: pseudo_reward raised {type(exc).__name__}: {exc} at {st!r}"
                    ) from exc
                if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
                    raise TaskGraphError(
                        f"subtask {t.name!r}: pseudo_reward must return a number; got {v!r} at {st!r}"
                    )
                arr[j] = float(v)
        bad = ~np.isfinite(arr)
        if bad.any():
            bad_s = int(idx[np.flatnonzero(bad)[0]])
            raise TaskGraphError(
                f"subtask {t.name!r}: pseudo_reward is {float(arr[bad][0])!r} "
                f"at {_describe(self.mdp.space, bad_s)}"
            )
        out[idx] = arr
        return out

    def _bind(self, t: Subtask, kids: list[str], bound: dict[str, BoundSubtask]) -> BoundSubtask:
        space = self.mdp.space
        if t.abstraction is not None:
            unknown = [n for n in t.abstraction if n not in space.names]
            if unknown:
                raise TaskGraphError(
                    f"subtask {t.name!r}: abstraction names unknown variable {unknown[0]!r}; known: "
                    f"{', '.join(space.names)}"
                )
            if len(set(t.abstraction)) != len(t.abstraction):
                raise TaskGraphError(
                    f"subtask {t.name!r}: abstraction lists a variable twice: {t.abstraction!r}"
                )
        proj = Projection(space, t.abstraction)
        own = self._eval_predicate(t)
        terminal = own | self.mdp.terminal
        if not terminal.any():
            raise TaskGraphError(
                f"subtask {t.name!r}: its terminal set is empty "
                f"(the predicate holds nowhere and the MDP has no "
                f"terminal states), so it can never return"
            )
        prims = [k for k in kids if k in self._actions]
        subs = [k for k in kids if k not in self._actions]
        # every active state needs a callable child
        active = ~terminal
        callable_any = np.zeros(self.mdp.n_states, dtype=bool)
        for a in prims:
            callable_any |= self.mdp.available[:, self._actions[a]]
        for g in subs:
            callable_any |= ~bound[g].terminal
        stuck = active & ~callable_any
        if stuck.any():
            s = int(np.flatnonzero(stuck)[0])
            raise TaskGraphError(
                f"subtask {t.name!r}: no child can be called at active {_describe(space, s)} "
                f"({int(stuck.sum())} such states); every child is terminal or unavailable there"
            )
        descendants = set(prims)
        for g in subs:
            descendants.update(bound[g].primitives)
        return BoundSubtask(
            name=t.name,
            family=t.family,
            parameter=t.parameter,
            children=tuple(kids),
            primitive_children=tuple(prims),
            subtask_children=tuple(subs),
            abstraction=proj.kept,
            projection=proj,
            terminal=terminal,
            own_terminal=own,
            pseudo_rewards=self._eval_pseudo(t, terminal),
            primitives=tuple(a for a in self.mdp.actions if a in descendants),
            spec=t,
            declared_abstraction=t.abstraction is not None,
        )

    def _validate_reachable(self, t: BoundSubtask) -> None:
        acts = [self._actions[a] for a in t.primitives]
        s, _, _ = self.crossing(t.active, t.terminal, acts)
        if s.size == 0:
            raise TaskGraphError(
                f"subtask {t.name!r}: its terminal set ({int(t.terminal.sum())} states) cannot be entered "
                f"from any active state by its primitive actions ({', '.join(t.primitives)}): "
                f"it is unreachable under every "
                f"policy"
            )

    def _validate_termination(self) -> None:
        """Refuse a subtask that may be running in a state from which it can never end.

        Entering the terminal set from SOME active state (:meth:`_validate_reachable`) is
        not enough: from an active state that cannot reach it the solve returns the value of
        never returning (-1/(1-gamma) in Taxi) and only ``execute`` notices, at ``max_steps``.
        Where a subtask may run is found top down (the root on the states reachable from
        ``mdp.initial``, a child wherever a parent may run and the child is active, closed
        under the subtask's primitives), so a child meant for some states only (the
        tutorial's ``Nav(goal)``, called once the door is open) is checked there only. What
        a subtask can do is over-approximated by every primitive of its subtree.
        """
        from hmdp.taskgraph._kernels import termination_bits

        subs = self.subtasks
        T = self.mdp.transitions
        S, A = self.mdp.n_states, self.mdp.n_actions
        if len(subs) > 64:  # one bit per subtask in a uint64: check the root alone
            subs = (self.root,)
        bit_of = {t.name: np.uint64(1 << i) for i, t in enumerate(subs)}
        ok = np.zeros(S, dtype=np.uint64)
        active = np.zeros(S, dtype=np.uint64)
        actions = np.zeros(A, dtype=np.uint64)
        children = np.zeros(len(subs), dtype=np.uint64)
        for i, t in enumerate(subs):
            bit = bit_of[t.name]
            ok[t.terminal] |= bit
            active[~t.terminal] |= bit
            actions[[self._actions[a] for a in t.primitives]] |= bit
            for c in t.subtask_children:
                children[i] |= bit_of.get(c, np.uint64(0))
        run = np.where(self.reachable & ~self.root.terminal, bit_of[self.root.name], np.uint64(0))
        termination_bits(T.indptr, T.indices, T.data, A, active, actions, children, run, ok)
        for t in subs:
            if not getattr(t.spec, "must_terminate", True):
                continue
            bit = bit_of[t.name]
            stuck = ((run & bit) != 0) & ((ok & bit) == 0)
            if stuck.any():
                s0 = int(np.flatnonzero(stuck)[0])
                raise TaskGraphError(
                    f"subtask {t.name!r}: from active {_describe(self.mdp.space, s0)} its terminal set "
                    f"cannot be reached under any policy of its primitives ({', '.join(t.primitives)}); "
                    f"{int(stuck.sum())} such states where it may run. Fix its termination predicate or "
                    f"children, or pass must_terminate=False to accept a subtask that need not return"
                )

    # ---- model helpers (used by hmdp.abstraction and the hierarchical solver) ------------------------
    def primitive_index(self, name: str) -> int:
        """Index of a primitive action in ``mdp.actions``."""
        try:
            return self._actions[name]
        except KeyError:
            raise TaskGraphError(
                f"{name!r} is not a primitive action; actions: {', '.join(self.mdp.actions)}"
            ) from None

    def is_primitive(self, name: str) -> bool:
        """Whether ``name`` is a primitive action (else a subtask name)."""
        return name in self._actions

    @property
    def transposed(self) -> sp.csr_matrix:
        """Predecessor structure: CSR (S, S*A), row s' lists the state-action rows leading to s' (cached)."""
        if self._transposed is None:
            self._transposed = sp.csr_matrix(self.mdp.transitions.T)
        return self._transposed

    @property
    def reachable(self) -> np.ndarray:
        """States reachable from ``mdp.initial`` under some policy, bool (S,) (cached)."""
        if self._reachable is None:
            from hmdp.abstraction._kernels import reachable

            T = self.mdp.transitions
            out = np.zeros(self.mdp.n_states, dtype=np.bool_)
            reachable(
                T.indptr,
                T.indices,
                self.mdp.n_actions,
                np.flatnonzero(self.mdp.initial > 0).astype(np.int64),
                out,
            )
            self._reachable = out
        return self._reachable

    def crossing(
        self, source: np.ndarray, target: np.ndarray, actions: Sequence[int]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Transitions ``(s, a, s')`` with ``source[s]``, ``a`` in ``actions``, ``target[s']`` and T > 0.

        Scans forward from the source states or backward from the target states,
        whichever touches fewer entries (the backward scan builds :attr:`transposed`
        once). Returns three int64 arrays (s, a, s').
        """
        T = self.mdp.transitions
        A = self.mdp.n_actions
        acts = np.asarray(sorted(set(int(a) for a in actions)), dtype=np.int64)
        if acts.size == 0:
            e = np.zeros(0, dtype=np.int64)
            return e, e, e
        S = self.mdp.n_states
        nnz_per_row = T.nnz / max(1, S * A)
        fwd_cost = int(source.sum()) * acts.size * nnz_per_row
        bwd_cost = int(target.sum()) * A * nnz_per_row
        if fwd_cost <= bwd_cost:
            src = np.flatnonzero(source)
            rows = (src[:, None] * A + acts[None, :]).reshape(-1)
            starts = T.indptr[rows]
            lens = T.indptr[rows + 1] - starts
            pos = row_ranges(starts, lens)
            succ = T.indices[pos].astype(np.int64)
            row_of = np.repeat(rows, lens)
            hit = target[succ]
            r = row_of[hit]
            return r // A, r % A, succ[hit]
        TT = self.transposed
        tgt = np.flatnonzero(target)
        starts = TT.indptr[tgt]
        lens = TT.indptr[tgt + 1] - starts
        pos = row_ranges(starts, lens)
        rows = TT.indices[pos].astype(np.int64)
        dest = np.repeat(tgt, lens)
        s, a = rows // A, rows % A
        keep = source[s] & np.isin(a, acts)
        return s[keep], a[keep], dest[keep]

    # ---- access ------------------------------------------------------------------------------------
    @property
    def names(self) -> tuple[str, ...]:
        """Names of the bound subtasks, children before parents."""
        return tuple(t.name for t in self.subtasks)

    def subtask(self, name: str) -> BoundSubtask:
        """Return the bound subtask called ``name``."""
        hit = self._by_name.get(name)
        if hit is None:
            raise TaskGraphError(f"unknown subtask {name!r}; subtasks: {', '.join(self.names)}")
        return hit

    def __getitem__(self, name: str) -> BoundSubtask:
        return self.subtask(name)

    def __contains__(self, name: object) -> bool:
        return name in self._by_name

    def __iter__(self) -> Iterator[BoundSubtask]:
        return iter(self.subtasks)

    def __len__(self) -> int:
        return len(self.subtasks)

    def paths(self) -> list[tuple[str, ...]]:
        """Every call path from the root (tuples of subtask names, root first), parents before children."""
        out: list[tuple[str, ...]] = []
        todo: list[tuple[str, ...]] = [(self.root.name,)]
        while todo:
            p = todo.pop(0)
            out.append(p)
            todo.extend((*p, g) for g in self.subtask(p[-1]).subtask_children)
        return out

    def __repr__(self) -> str:
        return (
            f"TaskGraph(root={self.root.name!r}, subtasks={len(self.subtasks)}, states={self.mdp.n_states})"
        )

    # ---- export ------------------------------------------------------------------------------------
    def to_networkx(self) -> nx.DiGraph:
        """Export the graph as a :class:`networkx.DiGraph` (subtask and primitive nodes, parent -> child).

        Node attributes: ``kind`` ("subtask" or "primitive"); subtasks also get ``family``,
        ``parameter``, ``abstraction`` and ``n_terminal``. Edge attribute ``order``: the child's
        position among its parent's children.
        """
        import networkx as nx

        G = nx.DiGraph(name="taskgraph", root=self.root.name)
        for t in self.subtasks:
            G.add_node(
                t.name,
                kind="subtask",
                family=t.family,
                parameter=t.parameter,
                abstraction=t.abstraction,
                n_terminal=int(t.terminal.sum()),
            )
        for t in self.subtasks:
            for i, k in enumerate(t.children):
                if k not in G:
                    G.add_node(k, kind="primitive")
                G.add_edge(t.name, k, order=i)
        return G

    def to_dot(self) -> str:
        """Graphviz ``dot`` source: subtasks as boxes (with their abstraction), primitives as ellipses."""
        lines = ["digraph taskgraph {", "  rankdir=TB;", '  node [fontname="Helvetica"];']
        prims: list[str] = []
        for t in reversed(self.subtasks):
            keep = ", ".join(t.abstraction)
            lines.append(f'  "{t.name}" [shape=box, label="{t.name}\\n[{keep}]"];')
            prims.extend(k for k in t.primitive_children if k not in prims)
        for a in prims:
            lines.append(f'  "{a}" [shape=ellipse];')
        for t in reversed(self.subtasks):
            for k in t.children:
                lines.append(f'  "{t.name}" -> "{k}";')
        lines.append("}")
        return "\n".join(lines) + "\n"

    def describe(self) -> str:
        """Return a plain-text tree of the graph (each subtask once; shared subtasks are marked)."""
        lines: list[str] = []
        seen: set[str] = set()

        def walk(name: str, depth: int) -> None:
            t = self.subtask(name)
            keep = ", ".join(t.abstraction)
            mark = " (see above)" if name in seen else ""
            lines.append(f"{'  ' * depth}{name}  [{keep}]  terminal states: {int(t.terminal.sum())}{mark}")
            if name in seen:
                return
            seen.add(name)
            prims = [k for k in t.children if self.is_primitive(k)]
            if prims:
                lines.append(f"{'  ' * (depth + 1)}primitives: {', '.join(prims)}")
            for k in t.subtask_children:
                walk(k, depth + 1)

        walk(self.root.name, 0)
        return "\n".join(lines)

    def check_abstractions(self) -> list[AbstractionViolation]:
        """Violations of safe state abstraction found on the model; ``[]`` when every abstraction is safe.

        See :func:`hmdp.abstraction.check_abstractions` for the conditions.
        """
        from hmdp.abstraction._check import check_abstractions

        return check_abstractions(self)
