"""The entry point :func:`solve_hierarchy`: the analysis, the overrides, the solve, the result.

What a repeated solve of one graph reuses (the safety check and abstract state sets, the
outside mask, the plans and working arrays) lives in the caller's
:class:`~hmdp.solvers.HierarchyCache`; without one a solve uses a fresh cache of its own.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from hmdp._errors import AbstractionError, ModelError, ModelTypeError, TaskGraphError
from hmdp.abstraction._check import Analyzer, describe_violations
from hmdp.solvers._common import check_tol, overflowed
from hmdp.solvers._hierarchy._cache import HierarchyCache, check_cache
from hmdp.solvers._hierarchy._levels import _count_jobs, _solve_all
from hmdp.solvers._hierarchy._outside import _outside_mask, _OutsidePass, _to_full
from hmdp.solvers._hierarchy._results import HierarchySolution, SolvedPolicy
from hmdp.taskgraph._graph import TaskGraph

__all__ = ["solve_hierarchy"]

logger = logging.getLogger("hmdp.solvers")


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
    cache: HierarchyCache | None = None,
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
    cache : HierarchyCache, optional
        What repeated solves of this graph share (the safety check and abstract state sets,
        the models' structure and working arrays): pass one instance to every solve of the
        graph. Without it the solve uses a fresh cache of its own (it computes everything
        again and keeps nothing after it returns). The numbers are the same either way.

    Returns
    -------
    HierarchySolution
        ``.value(state)``, ``.values`` [S], ``.policy`` (a HierarchicalPolicy),
        ``.solutions`` (per call path), ``.stored_values``, ``.timings``.

    Raises
    ------
    AbstractionError
        When ``abstraction`` and ``check`` and an abstraction is unsafe on the model.
    ModelError
        When ``cache`` holds the analysis of another graph.
    """
    if not isinstance(graph, TaskGraph):
        raise ModelTypeError(f"graph must be a TaskGraph; got {type(graph).__name__}")
    if outside not in ("lazy", "solve"):
        raise ModelError(f"outside must be 'lazy' or 'solve'; got {outside!r}")
    tol, max_iter = check_tol(tol, max_iter)  # as the flat solvers: before any work
    given = check_cache(cache)
    mem = HierarchyCache() if given is None else given
    mem._bind(graph)
    t0 = time.perf_counter()
    checked = bool(abstraction) and bool(check)
    key = (bool(abstraction), checked)
    an, violations = mem._analysis(key, lambda: _analysis(graph, *key))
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
    outside_mask = (
        mem._outside_mask(key, lambda: _outside_mask(graph, an)) if abstraction else np.zeros(S, dtype=bool)
    )
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=n_jobs, desc="solve_hierarchy", unit="subtask")
    solutions, timing = _solve_all(graph, an, overrides, t_overrides, checked, tol, max_iter, bar, mem)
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
            given,  # the caller's cache, or none: a solution keeps no private cache alive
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


def _analysis(graph: TaskGraph, abstraction: bool, checked: bool) -> tuple[Analyzer, list[Any]]:
    """Return a new Analyzer with every node's fibers and, when ``checked``, its abstraction violations.

    The safety check and the abstract state sets are properties of the model and the graph:
    a :class:`HierarchyCache` keeps them for every later solve (not when there are violations).
    """
    an = Analyzer(graph, abstraction=abstraction)
    violations: list[Any] = []
    if checked:
        for key in an.order:
            violations.extend(an.violations(an.nodes[key]))
    for node in an.nodes.values():
        an.fibers(node, full_check=checked)
    return an, violations


def _check_overrides(
    graph: TaskGraph, an: Analyzer, given: Mapping[Any, np.ndarray] | None, what: str
) -> dict[Any, np.ndarray]:
    """Validate ``rewards`` / ``terminal_rewards`` (``what``): key -> float64 array on its abstract space."""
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
        raw = np.asarray(r)
        if raw.dtype.kind not in "biuf":  # strings, objects, complex: not a reward
            raise ModelTypeError(f"{what}[{key!r}] must be real numbers; got an array of dtype {raw.dtype}")
        arr = np.array(raw, dtype=np.float64)
        if arr.shape != (size,):
            raise ModelError(
                f"{what}[{key!r}] must have shape ({size},) (the abstract space of {task.name!r}); "
                f"got {arr.shape}"
            )
        if not np.isfinite(arr).all():
            raise ModelError(f"{what}[{key!r}] has non-finite entries")
        out[key] = arr
    return out
