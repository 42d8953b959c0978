"""Save and load hierarchical solutions and hierarchical policies (npz + JSON, no pickle).

- :func:`save_policy` / :func:`load_policy`: any
  :class:`~hmdp.taskgraph.HierarchicalPolicy`, tabulated on every call path of its graph
  (:class:`~hmdp.execution.TabularPolicy`); loading needs the same task graph (its
  predicates are Python code and are not stored) and checks that it matches (see What
  loading checks, below).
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

What loading checks
-------------------
The header holds the graph's signature (root name, subtask names and children, state space,
action names) and a *fingerprint*: BLAKE2b digests (128 bits) of what the saved numbers
depend on, one per part, each over the part's arrays in a fixed dtype with their shapes:

- the flat model: its transitions (CSR ``indptr``, ``indices``, ``data``), rewards, terminal
  states, available actions, start states (where ``mdp.initial > 0``: they set the scope of
  the abstraction check) and the discount (stored as a number);
- each subtask: its terminal states (own predicate or the model's), its pseudo-rewards
  (their nonzero positions and values) and its abstraction (the kept variables, stored as
  names).

:func:`load_solution` with a graph compares every part and raises ``ModelError`` naming
each part that differs (``"the model's rewards"``, ``"subtask 'Put''s pseudo-rewards"``):
the values were solved for another model. :func:`load_policy` compares the parts its tables
depend on (the model's terminal states and available actions, each subtask's terminal
states): a policy is a map from states to children and stays valid on a model with other
dynamics or rewards. Digests compare exact bytes, so the graph must be built the same way,
not merely be close. A file saved by an earlier hmdp has no fingerprint: it loads with the
signature checks alone and a :class:`UserWarning` that the rest could not be verified.
The fingerprint of a Taxi graph with 680,000 states (9.3 million transitions, 19 subtasks)
takes about 0.25 s to compute on an idle core (BLAKE2b over 170 MB of model arrays).
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from collections.abc import Hashable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hmdp._errors import ModelError, ModelTypeError
from hmdp._mdp import NpzReader
from hmdp._space import FactoredSpace, State
from hmdp.execution._tabular import TabularPolicy

__all__ = ["SavedSolution", "SavedSubtask", "load_policy", "load_solution", "save_policy", "save_solution"]

_VERSION = 1  # the header's "fingerprint" is optional within version 1: older readers ignore it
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


# ---- fingerprint ------------------------------------------------------------------------------------
_HASH = "blake2b-128"
#: the parts a policy's tables depend on (the others matter for a solution's values only)
_POLICY_MODEL_PARTS = ("terminal", "available")
_POLICY_SUBTASK_PARTS = ("termination",)
_MODEL_LABELS = {
    "transitions": "the model's dynamics (transition probabilities)",
    "rewards": "the model's rewards",
    "gamma": "the model's discount",
    "terminal": "the model's terminal states",
    "available": "the model's available actions",
    "start": "the model's start states (where mdp.initial > 0)",
}
_SUBTASK_LABELS = {
    "termination": "termination (its terminal states)",
    "pseudo_rewards": "pseudo-rewards",
    "abstraction": "abstraction",
}


def _digest(tag: str, *arrays: np.ndarray) -> str:
    """Hex BLAKE2b-128 digest of ``tag`` and each array's dtype, shape and bytes (C order)."""
    h = hashlib.blake2b(tag.encode(), digest_size=16)
    for a in arrays:
        c = np.ascontiguousarray(a)
        h.update(f";{c.dtype.str}{c.shape};".encode())
        h.update(c.data)
    return h.hexdigest()


def _fingerprint(graph: Any, *, solution: bool = True) -> dict[str, Any]:
    """Per-part digests of what a solution of ``graph`` depends on (module docstring).

    Without ``solution``, only the parts a policy's tables depend on (as :func:`load_policy` compares).
    """
    mdp = graph.mdp
    f8, b1 = np.dtype("<f8"), np.dtype(np.bool_)
    model: dict[str, Any] = {
        "terminal": _digest("terminal", np.asarray(mdp.terminal, dtype=b1)),
        "available": _digest("available", np.asarray(mdp.available, dtype=b1)),
    }
    subtasks: dict[str, dict[str, Any]] = {
        t.name: {"termination": _digest("termination", np.asarray(t.terminal, dtype=b1))}
        for t in graph.subtasks
    }
    if not solution:
        return {"hash": _HASH, "model": model, "subtasks": subtasks}
    T = mdp.transitions
    # one index dtype for models that fit it, whatever scipy chose: the same model, the same digest
    idx = np.dtype("<i8") if max(T.shape[1], T.nnz) >= 2**31 else np.dtype("<i4")
    model = {
        "transitions": _digest(
            f"transitions{T.shape}",
            np.asarray(T.indptr, dtype=idx),
            np.asarray(T.indices, dtype=idx),
            np.asarray(T.data, dtype=f8),
        ),
        "rewards": _digest("rewards", np.asarray(mdp.rewards, dtype=f8)),
        "gamma": float(mdp.gamma),
        **model,
        "start": _digest("start", np.asarray(mdp.initial) > 0),
    }
    for t in graph.subtasks:
        pr = np.asarray(t.pseudo_rewards, dtype=f8)
        nz = np.flatnonzero(pr)
        subtasks[t.name]["pseudo_rewards"] = _digest(f"pseudo_rewards{pr.shape}", nz.astype("<i8"), pr[nz])
        subtasks[t.name]["abstraction"] = list(t.abstraction)
    return {"hash": _HASH, "model": model, "subtasks": subtasks}


def _saved_fingerprint(meta: dict[str, Any], graph: Any) -> dict[str, Any] | None:
    """Return the header's fingerprint (None for a file without one), checked for ``graph``'s parts.

    Raises ``KeyError``, ``TypeError`` or ``ValueError`` for a malformed one (the caller's
    :meth:`NpzReader.context` turns them into :class:`FileFormatError`).
    """
    fp = meta.get("fingerprint")
    if fp is None:
        return None
    if not isinstance(fp, dict):
        raise TypeError("the fingerprint is not a JSON object")
    if fp.get("hash") != _HASH:
        raise ValueError(f"the fingerprint uses hash {fp.get('hash')!r}; this hmdp reads {_HASH!r}")
    model, subs = fp["model"], fp["subtasks"]
    if not isinstance(model, dict) or not isinstance(subs, dict):
        raise TypeError("the fingerprint's model and subtasks are not JSON objects")
    parts = [model]
    for t in graph.subtasks:
        part = subs[t.name]
        if not isinstance(part, dict):
            raise TypeError(f"the fingerprint of subtask {t.name!r} is not a JSON object")
        parts.append(part)
    for part, keys in zip(parts, [_MODEL_LABELS, *[_SUBTASK_LABELS] * (len(parts) - 1)], strict=True):
        missing = [k for k in keys if k not in part]
        if missing:
            raise KeyError(missing[0])
    return fp


def _check_fingerprint(graph: Any, saved: dict[str, Any] | None, path: PathLike, *, solution: bool) -> None:
    """Refuse (``ModelError``) a graph whose fingerprint differs from ``saved``, naming every differing part.

    ``solution`` compares every part; otherwise (a policy) only those its tables depend on.
    A file without a fingerprint loads with a warning.
    """
    where = os.fspath(path)
    if saved is None:
        warnings.warn(
            f"{where!r} has no model fingerprint (saved by an earlier hmdp): loading checked only its root, "
            f"subtask names and children, state space and actions; whether this graph's dynamics, rewards, "
            f"termination, pseudo-rewards and abstractions are the ones it was saved with could not be "
            f"verified",
            UserWarning,
            stacklevel=3,
        )
        return
    mine = _fingerprint(graph, solution=solution)
    model_keys = tuple(_MODEL_LABELS) if solution else _POLICY_MODEL_PARTS
    sub_keys = tuple(_SUBTASK_LABELS) if solution else _POLICY_SUBTASK_PARTS
    differ: list[str] = []
    for key in model_keys:
        old, new = saved["model"][key], mine["model"][key]
        if old != new:
            label = _MODEL_LABELS[key]
            differ.append(f"{label} (saved {old!r}, this graph {new!r})" if key == "gamma" else label)
    for t in graph.subtasks:
        for key in sub_keys:
            old, new = saved["subtasks"][t.name][key], mine["subtasks"][t.name][key]
            if old == new:
                continue
            label = f"subtask {t.name!r}'s {_SUBTASK_LABELS[key]}"
            if key == "abstraction":
                label += f" (saved keeps {', '.join(map(str, old))}; this graph keeps {', '.join(new)})"
            differ.append(label)
    if differ:
        what = (
            "Its values and policy would be stale: solve this graph again"
            if solution
            else "Its tables do not fit this graph"
        )
        raise ModelError(
            f"{where!r} was saved for another model or task graph; these parts differ from this graph's: "
            f"{'; '.join(differ)}. {what}"
        )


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
    meta = {
        "format": _POLICY,
        "version": _VERSION,
        "graph": _graph_signature(g),
        "fingerprint": _fingerprint(g),
        "policy": pmeta,
    }
    np.savez_compressed(path, header=_json_header(meta), **arrays)  # type: ignore[arg-type]  # numpy's stub types **kwds as the allow_pickle flag


def load_policy(path: PathLike, graph: Any) -> TabularPolicy:
    """Load a policy written by :func:`save_policy` (or the policy of :func:`save_solution`).

    Parameters
    ----------
    path : str or PathLike
    graph : TaskGraph
        The graph the policy was saved with. Checked: root, subtask names and children, state
        space and actions, and (fingerprint) the model's terminal states and available actions
        and every subtask's terminal states. The model's dynamics and rewards are not checked:
        the tables stay a valid policy on a model with other ones.

    Returns
    -------
    TabularPolicy

    Raises
    ------
    FileFormatError
        The file is not a valid policy or solution file.
    ModelError
        The file was saved for another graph; the message names each part that differs.

    Warns
    -----
    UserWarning
        The file has no fingerprint (saved by an earlier hmdp): only the signature was checked.
    """
    with NpzReader(path) as z:
        meta = z.header((_POLICY, _SOLUTION), _VERSION)
        with z.context("its policy entries"):
            sig = meta["graph"]
            if not isinstance(sig, dict):
                raise ValueError("the graph signature is not a JSON object")
        _check_graph(graph, sig, path)  # a file saved for another graph is fine: ModelError
        with z.context("its fingerprint entries"):
            fp = _saved_fingerprint(meta, graph)
        _check_fingerprint(graph, fp, path, solution=False)
        with z.context("its policy entries"):
            return _policy_from(meta["policy"], z, graph)


# ---- solutions ----------------------------------------------------------------------------------------
_SUB_ARRAYS = ("states", "values", "objective", "q", "c", "policy")
_SUB_OPTIONAL = ("child_values", "representatives", "exit_keys")


def save_solution(solution: Any, path: PathLike) -> None:
    """Save a :func:`~hmdp.solvers.solve_hierarchy` result to ``path`` (``.npz``).

    Stores the root values (S,), per calling context the subtask's abstract states,
    values, objective, Q, C, child values, policy, representative states and exit keys,
    the stored-value counts, the timings and the policy (tabulated per call path), with the
    graph's signature and fingerprint (module docstring) that :func:`load_solution` checks.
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
        "fingerprint": _fingerprint(graph),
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
        The graph it was solved on; needed for ``.policy``. Checked: root, subtask names and
        children, state space and actions, and (fingerprint) the model's transitions, rewards,
        discount, terminal states, available actions and start states, and every subtask's
        terminal states, pseudo-rewards and abstraction. Without it the tables and values
        load unchecked, and ``.policy`` is None.

    Returns
    -------
    SavedSolution

    Raises
    ------
    FileFormatError
        The file is not a valid solution file.
    ModelError
        The file was saved for another graph; the message names each part that differs.

    Warns
    -----
    UserWarning
        The file has no fingerprint (saved by an earlier hmdp): only the signature was checked.
    """
    with NpzReader(path) as z:
        meta = z.header(_SOLUTION, _VERSION)
        with z.context("its entries"):
            sig = meta["graph"]
            if not isinstance(sig, dict):
                raise ValueError("the graph signature is not a JSON object")
        if graph is not None:
            _check_graph(graph, sig, path)  # a file saved for another graph is fine: ModelError
            with z.context("its fingerprint entries"):
                fp = _saved_fingerprint(meta, graph)
            _check_fingerprint(graph, fp, path, solution=True)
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
