"""Solving every calling context of an analysis, children first, one height of the graph at a time.

Calling contexts with the same node, overrides and children's solutions share one job;
the jobs of one height are built (:mod:`._build`), solved together (:mod:`._batching`) and
wrapped as :class:`SubtaskSolution` objects; then the working arrays go back to their plans.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp

from hmdp._errors import HMDPError
from hmdp.abstraction._check import Analyzer, Node
from hmdp.solvers._hierarchy._batching import _solve_level
from hmdp.solvers._hierarchy._build import _build_node, _Built
from hmdp.solvers._hierarchy._cache import HierarchyCache
from hmdp.solvers._hierarchy._results import SubtaskSolution
from hmdp.taskgraph._graph import TaskGraph

logger = logging.getLogger("hmdp.solvers")


@dataclass(eq=False)
class _Job:
    """One subtask solve: a node with its overrides and its children's jobs (shared by call paths)."""

    node: Node
    kids: dict[str, tuple[Any, ...]]
    reward: np.ndarray | None
    terminal_reward: np.ndarray | None
    height: int
    paths: list[tuple[str, ...]] = field(default_factory=list)


def _count_jobs(
    an: Analyzer, overrides: Mapping[Any, np.ndarray], t_overrides: Mapping[Any, np.ndarray]
) -> int:
    """Count the distinct subtask solves (for the progress bar)."""
    keys = set()
    for path, key in an.path_key.items():
        keys.add((key, id(_override(dict(overrides), path)), id(_override(dict(t_overrides), path))))
    return len(keys)


def _override(table: dict[Any, np.ndarray], path: tuple[str, ...]) -> np.ndarray | None:
    """Return a call path's override: its own entry, else its subtask's (else ``None``)."""
    hit = table.get(path)
    return table.get(path[-1]) if hit is None else hit


def _solve_all(
    graph: TaskGraph,
    an: Analyzer,
    overrides: Mapping[Any, np.ndarray],
    t_overrides: Mapping[Any, np.ndarray],
    checked: bool,
    tol: float,
    max_iter: int,
    bar: Any,
    cache: HierarchyCache,
) -> tuple[dict[tuple[str, ...], SubtaskSolution], dict[str, float]]:
    """Solve every calling context of ``an``, children first; return (path -> solution, timings).

    The plans and working arrays come from ``cache`` (bound to ``graph``); the exit-numbering
    buffer is this solve's until it returns.
    """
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
    numbering = cache._take_numbering(graph.mdp.n_states)
    timing = {"build": 0.0, "solve": 0.0}
    solved: dict[tuple[Any, ...], SubtaskSolution] = {}
    for height in range(max(j.height for j in jobs.values()) + 1):
        level = [(k, j) for k, j in jobs.items() if j.height == height]
        tb = time.perf_counter()
        built = []
        for _, job in level:
            an.fibers(job.node, full_check=checked)
            kid_sols = {g: solved[m] for g, m in job.kids.items()}
            built.append(
                _build_node(graph, an, job.node, kid_sols, job.reward, job.terminal_reward, cache, numbering)
            )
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
    # all -1 again (every build kernel restores it); not given back if a build failed part way
    cache._give_numbering(numbering)
    return {path: solved[m] for path, m in path_job.items()}, timing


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
