"""Save and load hierarchical solutions and hierarchical policies (npz + JSON, no pickle).

- :func:`save_policy` / :func:`load_policy`: any
  :class:`~hmdp.taskgraph.HierarchicalPolicy`, tabulated on every call path of its graph
  (:class:`~hmdp.execution.TabularPolicy`); loading needs the same task graph (its
  predicates are Python code and are not stored) and checks that it matches.
- :func:`save_solution` / :func:`load_solution`: a result of
  :func:`~hmdp.solvers.solve_hierarchy`: root values of every flat state, per calling
  context the subtask's abstract states, values, objective, Q, completion C, policy,
  the stored-value counts and timings, plus its policy as above.

Files are ``.npz`` archives read with ``allow_pickle=False``: numeric arrays, and one JSON
header (``header``) holding names, paths and shapes. The format is versioned.

Every loader raises :class:`~hmdp.FileFormatError` (a ``ModelError``) naming the file
and what is wrong for a file that is not a valid hmdp file: not a zip archive, truncated,
without its header or a member, of another kind or a later version, or declaring arrays
larger than it holds (checked on each member's ``.npy`` header before anything is
allocated). A file saved for another task graph raises ``ModelError`` (the file is fine).
"""

from __future__ import annotations

import json
import os
from collections.abc import Hashable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hmdp._errors import ModelError, ModelTypeError
from hmdp._mdp import NpzReader
from hmdp._space import FactoredSpace, State
from hmdp.execution._tabular import TabularPolicy

__all__ = ["SavedSolution", "SavedSubtask", "load_policy", "load_solution", "save_policy", "save_solution"]

_VERSION = 1
_POLICY = "hmdp.HierarchicalPolicy"
_SOLUTION = "hmdp.HierarchicalSolution"

PathLike = str | os.PathLike[str]


@dataclass(frozen=True, eq=False)
class SavedSubtask:
    """One subtask's solution in one calling context, as stored."""

    path: tuple[str, ...]  # calling context, root first, ending with the subtask
    name: str  # bound subtask name
    children: tuple[str, ...]  # child names: the column order of q, c and policy
    abstraction: tuple[str, ...]  # kept variables
    states: np.ndarray  # [n] int64: abstract indices of the active states
    values: np.ndarray  # [n] float64: value of the subtask's policy (no pseudo-reward)
    objective: np.ndarray  # [n] float64: value including pseudo-rewards
    q: np.ndarray  # [n, C] float64: objective Q (-inf where a child is not callable)
    c: np.ndarray  # [n, C] float64: completion values C = q - child_values
    policy: np.ndarray  # [n] int64: chosen child column
    child_values: np.ndarray | None = None  # [n, C] float64: V(child, s) (expected reward of a primitive)
    representatives: np.ndarray | None = None  # [n] int64: full state each abstract state was read from
    exit_keys: np.ndarray | None = None  # [n_exit] int64: exits, invariant variables zeroed
    invariant: tuple[str, ...] = ()  # dropped variables the subtask never changes


@dataclass(frozen=True, eq=False)
class SavedSolution:
    """A loaded hierarchical solution."""

    space: FactoredSpace  # the flat model's state space
    actions: tuple[str, ...]  # the flat model's action names
    root: str  # root subtask name
    values: np.ndarray  # [S] float64: root value of every flat state
    solutions: dict[tuple[str, ...], SavedSubtask]  # per calling context
    stored_values: dict[str, int]  # stored C values per subtask
    timings: dict[str, float] = field(default_factory=dict)  # seconds, as measured by the solver
    policy: TabularPolicy | None = None  # the solution's policy (needs the graph at load time)

    @property
    def n_stored(self) -> int:
        """Total number of stored values."""
        return int(sum(self.stored_values.values()))

    def value(self, state: State | Sequence[Hashable] | int) -> float:
        """Root value of a full state (State, tuple of values or index)."""
        if isinstance(state, (State, tuple, list)):
            return float(self.values[self.space.index(state)])
        if isinstance(state, bool) or not isinstance(state, (int, np.integer)):
            raise ModelTypeError(f"state must be a State, a tuple of values or an index; got {state!r}")
        return float(self.values[int(state)])

    def solution(self, key: str | tuple[str, ...]) -> SavedSubtask:
        """Return a subtask's solution by path, or by name (its first calling context)."""
        if isinstance(key, tuple):
            hit = self.solutions.get(key)
        else:
            hit = next((s for p, s in self.solutions.items() if p[-1] == key), None)
        if hit is None:
            raise KeyError(key)
        return hit


# ---- helpers ------------------------------------------------------------------------------------------
def _json_header(meta: dict[str, Any]) -> np.ndarray:
    try:
        return np.array(json.dumps(meta))
    except TypeError as exc:
        raise ModelTypeError(f"cannot save: a name or space value is not JSON-serializable ({exc})") from exc


def _graph_signature(graph: Any) -> dict[str, Any]:
    mdp = graph.mdp
    return {
        "root": graph.root.name,
        "n_states": mdp.n_states,
        "actions": list(mdp.actions),
        "space": mdp.space.to_spec(),
        "subtasks": {t.name: list(t.children) for t in graph.subtasks},
    }


def _check_graph(graph: Any, sig: dict[str, Any], path: PathLike) -> None:
    where = os.fspath(path)
    if not hasattr(graph, "mdp") or not hasattr(graph, "subtasks"):
        raise ModelTypeError(
            f"loading {where!r} needs the TaskGraph it was saved with; got {type(graph).__name__}"
        )
    mine = _graph_signature(graph)
    if mine["root"] != sig["root"]:
        raise ModelError(
            f"{where!r} was saved for root {sig['root']!r}; this graph's root is {mine['root']!r}"
        )
    if mine["n_states"] != sig["n_states"] or mine["actions"] != sig["actions"]:
        raise ModelError(
            f"{where!r} was saved for a model with {sig['n_states']} states and actions {sig['actions']}; "
            f"this graph's model has {mine['n_states']} states and actions {mine['actions']}"
        )
    if json.loads(json.dumps(mine["space"])) != sig["space"]:
        raise ModelError(f"{where!r} was saved for another state space ({sig['space']!r})")
    for name, kids in sig["subtasks"].items():
        if name not in mine["subtasks"]:
            raise ModelError(f"{where!r} has subtask {name!r}, which this graph lacks")
        if mine["subtasks"][name] != kids:
            raise ModelError(
                f"subtask {name!r}: saved with children {kids}, but this graph gives {mine['subtasks'][name]}"
            )


def _policy_arrays(policy: Any, graph: Any) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    tab = (
        policy
        if isinstance(policy, TabularPolicy) and policy.graph is graph
        else TabularPolicy.from_policy(policy, graph)
    )
    paths = list(tab.tables)
    arrays: dict[str, np.ndarray] = {}
    for k, p in enumerate(paths):
        arrays[f"policy_{k}"] = np.ascontiguousarray(tab.tables[p])
    meta = {"deterministic": tab.deterministic, "paths": [list(p) for p in paths]}
    return meta, arrays


def _policy_from(meta: dict[str, Any], z: NpzReader, graph: Any) -> TabularPolicy:
    tables = {tuple(p): z.array(f"policy_{k}") for k, p in enumerate(meta["paths"])}
    if meta["deterministic"]:
        return TabularPolicy(graph, choices=tables)
    return TabularPolicy(graph, probabilities=tables)


# ---- policies -----------------------------------------------------------------------------------------
def save_policy(policy: Any, path: PathLike, *, graph: Any = None) -> None:
    """Save a hierarchical policy (tabulated on every call path) to ``path`` (``.npz``).

    Parameters
    ----------
    policy : HierarchicalPolicy
        Deterministic (child per state) or stochastic (distribution per state).
    path : str or PathLike
        File to write (numpy appends ``.npz`` when missing).
    graph : TaskGraph, optional
        Defaults to ``policy.graph``.
    """
    g = graph if graph is not None else getattr(policy, "graph", None)
    if g is None:
        raise ModelTypeError("save_policy needs the policy's TaskGraph (policy.graph or graph=)")
    pmeta, arrays = _policy_arrays(policy, g)
    meta = {"format": _POLICY, "version": _VERSION, "graph": _graph_signature(g), "policy": pmeta}
    np.savez_compressed(path, header=_json_header(meta), **arrays)  # type: ignore[arg-type]  # numpy's stub types **kwds as the allow_pickle flag


def load_policy(path: PathLike, graph: Any) -> TabularPolicy:
    """Load a policy written by :func:`save_policy` (or the policy of :func:`save_solution`).

    Parameters
    ----------
    path : str or PathLike
    graph : TaskGraph
        The graph the policy was saved with (checked: root, subtask names and children,
        state space and actions).

    Returns
    -------
    TabularPolicy
    """
    with NpzReader(path) as z:
        meta = z.header((_POLICY, _SOLUTION), _VERSION)
        with z.context("its policy entries"):
            sig = meta["graph"]
            if not isinstance(sig, dict):
                raise ValueError("the graph signature is not a JSON object")
        _check_graph(graph, sig, path)  # a file saved for another graph is fine: ModelError
        with z.context("its policy entries"):
            return _policy_from(meta["policy"], z, graph)


# ---- solutions ----------------------------------------------------------------------------------------
_SUB_ARRAYS = ("states", "values", "objective", "q", "c", "policy")
_SUB_OPTIONAL = ("child_values", "representatives", "exit_keys")


def save_solution(solution: Any, path: PathLike) -> None:
    """Save a :func:`~hmdp.solvers.solve_hierarchy` result to ``path`` (``.npz``).

    Stores the root values (S,), per calling context the subtask's abstract states,
    values, objective, Q, C, child values, policy, representative states and exit keys,
    the stored-value counts, the timings and the policy (tabulated per call path).
    """
    policy = getattr(solution, "policy", None)
    graph = getattr(policy, "graph", None)
    if graph is None or not hasattr(solution, "solutions") or not hasattr(solution, "values"):
        raise ModelTypeError(
            f"save_solution needs a solve_hierarchy result (with .values, .solutions, .policy); got "
            f"{type(solution).__name__}"
        )
    arrays: dict[str, np.ndarray] = {"root_values": np.asarray(solution.values, dtype=np.float64)}
    subs = []
    for k, (p, sol) in enumerate(solution.solutions.items()):
        for name in _SUB_ARRAYS:
            arrays[f"sub_{k}_{name}"] = np.ascontiguousarray(getattr(sol, name))
        extra = []
        for name in _SUB_OPTIONAL:
            value = getattr(sol, name, None)
            if isinstance(value, np.ndarray):
                arrays[f"sub_{k}_{name}"] = np.ascontiguousarray(value)
                extra.append(name)
        subs.append(
            {
                "path": list(p),
                "name": sol.name,
                "children": list(sol.children),
                "abstraction": list(sol.projection.kept),
                "invariant": list(getattr(sol, "invariant", ())),
                "optional": extra,
            }
        )
    pmeta, parrays = _policy_arrays(policy, graph)
    arrays.update(parrays)
    meta = {
        "format": _SOLUTION,
        "version": _VERSION,
        "graph": _graph_signature(graph),
        "subtasks": subs,
        "stored_values": {k: int(v) for k, v in dict(getattr(solution, "stored_values", {})).items()},
        "timings": {k: float(v) for k, v in dict(getattr(solution, "timings", {})).items()},
        "policy": pmeta,
    }
    np.savez_compressed(path, header=_json_header(meta), **arrays)  # type: ignore[arg-type]  # numpy's stub types **kwds as the allow_pickle flag


def load_solution(path: PathLike, graph: Any = None) -> SavedSolution:
    """Load a solution written by :func:`save_solution`.

    Parameters
    ----------
    path : str or PathLike
    graph : TaskGraph, optional
        The graph it was solved on; needed for ``.policy`` (checked as in :func:`load_policy`).
        Without it the tables and values load, and ``.policy`` is None.

    Returns
    -------
    SavedSolution
    """
    with NpzReader(path) as z:
        meta = z.header(_SOLUTION, _VERSION)
        with z.context("its entries"):
            sig = meta["graph"]
            if not isinstance(sig, dict):
                raise ValueError("the graph signature is not a JSON object")
        if graph is not None:
            _check_graph(graph, sig, path)  # a file saved for another graph is fine: ModelError
        with z.context("its entries"):
            space = FactoredSpace([(n, v) for n, v in sig["space"]])
            sols: dict[tuple[str, ...], SavedSubtask] = {}
            for k, sub in enumerate(meta["subtasks"]):
                names = (*_SUB_ARRAYS, *sub.get("optional", ()))
                arr = {name: z.array(f"sub_{k}_{name}") for name in names}
                p = tuple(sub["path"])
                sols[p] = SavedSubtask(
                    path=p,
                    name=sub["name"],
                    children=tuple(sub["children"]),
                    abstraction=tuple(sub["abstraction"]),
                    invariant=tuple(sub.get("invariant", ())),
                    **arr,
                )
            policy = _policy_from(meta["policy"], z, graph) if graph is not None else None
            return SavedSolution(
                space=space,
                actions=tuple(sig["actions"]),
                root=sig["root"],
                values=z.array("root_values", kinds="f", ndim=1),
                solutions=sols,
                stored_values={k: int(v) for k, v in meta["stored_values"].items()},
                timings=dict(meta["timings"]),
                policy=policy,
            )
