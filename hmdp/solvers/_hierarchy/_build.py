"""Building a subtask's abstract SMDP: its plan, its CSR pattern, and how to build it again.

A :class:`_Plan` holds what a node's model needs that depends on the model and the graph
only (each representative's row in each child, the exit-key shifts); it lives in the
solve's :class:`~hmdp.solvers.HierarchyCache`. A :class:`_Pattern` is the model's CSR
structure for the children's exit-kernel patterns of its last build: a later build on the
same patterns only gathers the new weights and rewards (:func:`_hk.refill`), in the plan's
working arrays. A :class:`_Recipe` builds a re-solved model's SMDP again on first use.

Concurrent solves sharing one cache: a plan's working arrays are taken by one build at a
time (:meth:`_Plan.take_scratch`, under the plan's lock; a second build gets fresh ones),
and each build reads the plan's pattern once and records it in its :class:`_Built`, so a
pattern another solve installs meanwhile never mixes with this build's arrays.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.sparse as sp

from hmdp._errors import HMDPError
from hmdp._smdp import SMDP
from hmdp.abstraction._check import Analyzer, Node
from hmdp.solvers import _hkernels as _hk
from hmdp.solvers._hierarchy._cache import HierarchyCache, _Scratch
from hmdp.taskgraph._graph import TaskGraph

if TYPE_CHECKING:
    from hmdp.solvers._hierarchy._batching import _Batch
    from hmdp.solvers._hierarchy._results import SubtaskSolution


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
    #: guards :attr:`scratch`: concurrent solves sharing the plan never get the same working arrays
    _lock: threading.Lock = field(default_factory=threading.Lock, init=False, repr=False)

    def take_scratch(self) -> _Scratch:
        """Take the plan's working arrays until :meth:`give_scratch` (fresh ones if in use)."""
        with self._lock:
            scr, self.scratch = self.scratch, None
        return _Scratch() if scr is None else scr

    def give_scratch(self, scr: _Scratch) -> None:
        """Keep working arrays for the next solve."""
        with self._lock:
            self.scratch = scr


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


def _plan(
    graph: TaskGraph, an: Analyzer, node: Node, kids: Mapping[str, SubtaskSolution], cache: HierarchyCache
) -> _Plan:
    """Return the node's :class:`_Plan` in ``cache`` (built on first use, or for new children's fibers)."""
    macro = [k for k in node.task.children if not graph.is_primitive(k)]
    lookups = tuple(kids[k].lookup for k in macro)
    invariants = tuple(kids[k].invariant for k in macro)

    def fits(hit: _Plan) -> bool:
        return (
            all(a is b for a, b in zip(hit.kid_lookups, lookups, strict=True))
            and hit.kid_invariants == invariants
        )

    return cache._plan(node, fits, lambda: _new_plan(graph, an, node, kids, macro, lookups))


def _new_plan(
    graph: TaskGraph,
    an: Analyzer,
    node: Node,
    kids: Mapping[str, SubtaskSolution],
    macro: Sequence[str],
    lookups: tuple[np.ndarray, ...],
) -> _Plan:
    """Build a node's :class:`_Plan` for its children's solutions (``macro``: its subtask children)."""
    task = node.task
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
    cache: HierarchyCache,
    numbering: np.ndarray,
) -> _Built:
    """Build the abstract SMDP of one subtask: active abstract states, then its exits.

    The node's plan is kept in ``cache``; ``numbering`` is the solve's own exit-numbering
    buffer (int64 (S,), all -1, restored by the kernel).
    """
    task = node.task
    mdp = graph.mdp
    proj, reps, lookup, states = node.projection, node.reps, node.lookup, node.states
    if (
        proj is None or reps is None or lookup is None or states is None
    ):  # pragma: no cover - fibers() fills them
        raise HMDPError(f"internal: subtask {task.name!r} has no fibers")
    plan = _plan(graph, an, node, kids, cache)
    n = int(reps.size)
    C = len(task.children)
    t_ptr, t_idx, t_dat = mdp._csr_views()  # no scipy matrix per solve: a small model's cost
    if reward is None:
        # the model's own rewards: kept (read-only) while they stay the same, so that a solution
        # that builds its model later needs no copy of its own
        own = mdp.rewards[plan.reps[:, None], plan.prim_act[None, :]]
        prim_R = plan.prim_R  # read once: a concurrent solve may replace it (by equal numbers)
        if prim_R is None or not np.array_equal(own, prim_R):
            prim_R = plan.prim_R = np.ascontiguousarray(own)  # never written (writable: one kernel type)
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
    pat = plan.pattern  # read once: a concurrent solve may install another pattern meanwhile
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
                t_ptr,
                t_idx,
                t_dat,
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
                numbering,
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
        pat = _Pattern(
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
        plan.pattern = pat
        # this model's arrays become the plan's working arrays: the next solve on the same pattern
        # reuses them (touched memory), and this solution builds its SMDP from its inputs if asked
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
        pattern=pat,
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


@dataclass(frozen=True, eq=False)
class _Built:
    """A subtask model built for one solve, with what solving and wrapping it need."""

    node: Node
    smdp: SMDP
    n: int
    rewards: np.ndarray  # [n, C] (a view of smdp.rewards)
    available: np.ndarray  # [n, C] (a view of smdp.available)
    exit_keys: np.ndarray  # [n_exit]
    zidx: np.ndarray  # sorted active states that are another state's successor (Z)
    top: float  # largest self-loop weight of a row
    plan: _Plan  # the node's plan
    pattern: _Pattern | None  # the model's structure (the plan's pattern this was built on)
    scratch: _Scratch | None  # the plan's working arrays ``smdp`` lives in (None: its own arrays)
    recipe: _Recipe | None  # how to build ``smdp`` again after the scratch is reused (with ``scratch``)
