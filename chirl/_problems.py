"""Leaf problems: the (S)MDP, features and state map of each context.

A CHIRL run is a set of *leaf problems*, one per context: the leaf model of the
context's subtask in weight form (abstract states; a macro action's weights are its
child's discounted exit kernel), the state features its reward network reads, the
names of its actions (primitive names or child subtask names), and the map from
flat-state indices to leaf states that places demonstrations in it. Baselines use
the same structure: DeepMaxEntIRL is one leaf problem per context on the flat MDP,
CHIRL without abstraction is one per context on full states.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from chirl._errors import CHIRLTypeError, ConfigError, ContextError
from chirl._hierarchy import Context, ContextHierarchy
from hmdp import SMDP, TabularMDP

__all__ = [
    "LeafProblem",
    "flat_problems",
    "leaf_rewards_to_abstract",
    "problems_by_context",
    "taskgraph_problems",
]


@dataclass(frozen=True, eq=False)
class LeafProblem:
    """The leaf model of one context.

    Problems that share one ``features`` array (the same object) are evaluated by the
    reward network in one batch (Taxi: the eight ``*/Nav(t)`` contexts share Nav's 25 states).
    """

    context: Context  # the context whose reward this problem learns
    model: SMDP  # leaf model in weight form; its rewards are ignored by the learner
    features: np.ndarray  # [S, d] state features read by the reward network
    actions: tuple[str, ...]  # [A] names of the leaf's actions (primitive or child subtask names)
    state_map: np.ndarray | None = None  # [S_flat] int64: flat state -> leaf state, -1 outside the leaf
    subtask: str | None = None  # name of the subtask whose model this is (None for a flat problem)
    true_reward: np.ndarray | None = None  # [S] the true state reward of this context, for EVD
    initial: np.ndarray | None = None  # [S] start distribution of the per-context EVD (None: uniform)
    path: tuple[str, ...] | None = None  # task-graph call path, root first, ending with `subtask`
    representatives: np.ndarray | None = None  # [S] int64: a flat state of each leaf state (for features)
    solution: Any = None  # the hmdp SubtaskSolution whose SMDP rows are the leaf states (task graphs)

    def __post_init__(self) -> None:
        S = self.model.n_states
        if not isinstance(self.model, SMDP):
            raise CHIRLTypeError(f"LeafProblem.model must be an hmdp.SMDP; got {type(self.model).__name__}")
        if self.features.ndim != 2 or self.features.shape[0] != S:
            raise ConfigError(
                f"context {self.context.label!r}: features must have shape ({S}, d); got "
                f"{self.features.shape}"
            )
        if len(self.actions) != self.model.n_actions:
            raise ConfigError(
                f"context {self.context.label!r}: {len(self.actions)} action names for "
                f"{self.model.n_actions} actions"
            )
        if self.state_map is not None:
            sm = self.state_map
            if sm.ndim != 1 or (sm.size and (sm.max() >= S or sm.min() < -1)):
                raise ConfigError(f"context {self.context.label!r}: state_map must map into [-1, {S})")
        for name, arr in (
            ("true_reward", self.true_reward),
            ("initial", self.initial),
            ("representatives", self.representatives),
        ):
            if arr is not None and arr.shape != (S,):
                raise ConfigError(
                    f"context {self.context.label!r}: {name} must have shape ({S},); got {arr.shape}"
                )

    @property
    def n_states(self) -> int:
        """Number of leaf states."""
        return self.model.n_states

    @property
    def projection(self) -> Any:
        """The subtask's abstraction projection (task-graph leaves), else None."""
        return None if self.solution is None else self.solution.projection

    @property
    def n_actions(self) -> int:
        """Number of leaf actions."""
        return self.model.n_actions

    def action_index(self, action: str | int) -> int:
        """Index of a leaf action given by name or index; raises :class:`ConfigError` when unknown."""
        if isinstance(action, (int, np.integer)) and not isinstance(action, bool):
            if 0 <= int(action) < len(self.actions):
                return int(action)
        elif action in self.actions:
            return self.actions.index(action)
        known = ", ".join(self.actions)
        raise ConfigError(
            f"context {self.context.label!r}: {action!r} is not a leaf action; actions: {known}"
        )

    def start_distribution(self) -> np.ndarray:
        """Return ``initial``, or uniform over the non-terminal leaf states."""
        if self.initial is not None:
            return self.initial
        d = (~self.model.terminal).astype(np.float64)
        return d / d.sum()


def problems_by_context(
    hierarchy: ContextHierarchy, problems: Mapping[Context, LeafProblem] | Iterable[LeafProblem]
) -> dict[Context, LeafProblem]:
    """Normalise leaf problems to a dict keyed by the hierarchy's contexts (validated)."""
    items = list(problems.values()) if isinstance(problems, Mapping) else list(problems)
    out: dict[Context, LeafProblem] = {}
    for p in items:
        if not isinstance(p, LeafProblem):
            raise CHIRLTypeError(f"expected LeafProblem; got {type(p).__name__}")
        ctx = hierarchy.context(p.context)
        if ctx in out:
            raise ContextError(f"two leaf problems for context {ctx.label!r}")
        out[ctx] = p
    return out


def flat_problems(
    hierarchy: ContextHierarchy,
    mdp: TabularMDP,
    features: np.ndarray,
    *,
    terminal: Mapping[Context | str, np.ndarray] | None = None,
    true_rewards: Mapping[Context | str, np.ndarray] | None = None,
    initial: Mapping[Context | str, np.ndarray] | None = None,
    contexts: Sequence[Context | str] | None = None,
) -> list[LeafProblem]:
    """One leaf problem per context on the flat model (no abstraction).

    Parameters
    ----------
    hierarchy : ContextHierarchy
    mdp : TabularMDP
        The flat model shared by every context.
    features : float array, shape (S, d)
    terminal : mapping context -> bool array (S,), optional
        Extra terminal states per context (a goal that ends the context's behaviour), on top of
        ``mdp.terminal``.
    true_rewards, initial : mapping context -> float array (S,), optional
        True state reward and EVD start distribution per context.
    contexts : sequence of contexts, optional
        Default: every context of the hierarchy.

    Raises
    ------
    ConfigError
        When an entry of ``terminal``, ``true_rewards`` or ``initial`` does not have shape (S,), or
        holds a value that is not finite (not 0/1 for ``terminal``); the message names the argument
        and the context.
    CHIRLTypeError
        When such an entry has the wrong dtype, or the argument is not a mapping.
    ContextError
        When a key is not a context of ``hierarchy``.
    """
    base = mdp.to_smdp()
    feats = np.ascontiguousarray(features, dtype=np.float64)
    ident = np.arange(mdp.n_states, dtype=np.int64)
    out = []

    S = mdp.n_states

    def lookup(
        table: Mapping[Context | str, np.ndarray] | None, ctx: Context, name: str, kinds: str
    ) -> np.ndarray | None:
        """``table``'s entry for ``ctx``, checked: shape (S,), dtype kind in ``kinds``, finite."""
        if table is None:
            return None
        if not isinstance(table, Mapping):
            raise CHIRLTypeError(
                f"{name} must be a mapping context -> array ({S},); got {type(table).__name__}"
            )
        for key, val in table.items():
            if hierarchy.context(key) == ctx:
                arr = np.asarray(val)
                where = f"flat_problems: {name}[{ctx.label!r}]"
                if arr.shape != (S,):
                    raise ConfigError(
                        f"{where} must have shape ({S},) (one entry per state); got {arr.shape}"
                    )
                if arr.dtype.kind not in kinds:
                    want = "a bool" if name == "terminal" else "a float"
                    raise CHIRLTypeError(f"{where} must be {want} array; got dtype {arr.dtype}")
                if name == "terminal" and arr.dtype.kind != "b" and not np.isin(arr, (0, 1)).all():
                    s = int(np.flatnonzero(~np.isin(arr, (0, 1)))[0])
                    raise ConfigError(
                        f"{where} must be True/False (or 0/1) per state; got {arr[s].item()!r} at state {s}"
                    )
                if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
                    s = int(np.flatnonzero(~np.isfinite(arr))[0])
                    raise ConfigError(f"{where} is {arr[s].item()!r} at state {s}; entries must be finite")
                return arr
        return None

    for c in contexts if contexts is not None else hierarchy.contexts:
        ctx = hierarchy.context(c)
        term = lookup(terminal, ctx, "terminal", "biu")
        model = base
        if term is not None:
            mask = base.terminal | term.astype(bool)
            model = SMDP.from_arrays(
                base.weight_matrix(), base.rewards, terminal=mask, available=base.available
            )
        tr = lookup(true_rewards, ctx, "true_rewards", "fiu")
        ini = lookup(initial, ctx, "initial", "fiu")
        out.append(
            LeafProblem(
                context=ctx,
                model=model,
                features=feats,
                actions=tuple(mdp.actions),
                state_map=ident,
                subtask=None,
                true_reward=None if tr is None else np.asarray(tr, dtype=np.float64),
                initial=None if ini is None else np.asarray(ini, dtype=np.float64),
            )
        )
    return out


FeatureSource = np.ndarray | Callable[[Any, np.ndarray], np.ndarray]


def _exit_keys(solution: Any) -> np.ndarray:
    keys = getattr(solution, "exit_keys", None)
    if keys is None or callable(keys):
        keys = solution.exit_states
    return np.asarray(keys, dtype=np.int64)


def leaf_rewards_to_abstract(solution: Any, rewards: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split a leaf reward over SMDP rows into ``solve_hierarchy``'s ``rewards`` / ``terminal_rewards``.

    Parameters
    ----------
    solution : SubtaskSolution
        Its SMDP rows are ``n`` active abstract states, then the exits.
    rewards : float array, shape (n + n_exit,)

    Returns
    -------
    (r, rt) : float arrays, shape (projection.size,) each
        ``r`` on the active abstract ids, ``rt`` on the abstract ids of the exits (0 elsewhere).
    """
    n = int(np.asarray(solution.states).shape[0])
    size = int(solution.projection.size)
    r = np.zeros(size)
    rt = np.zeros(size)
    r[np.asarray(solution.states, dtype=np.int64)] = rewards[:n]
    keys = _exit_keys(solution)
    if keys.size:
        rt[np.asarray(solution.projection.project(keys), dtype=np.int64)] = rewards[n:]
    return r, rt


def taskgraph_problems(
    graph: Any,
    features: FeatureSource,
    *,
    hierarchy: ContextHierarchy | None = None,
    solution: Any = None,
    abstraction: bool = True,
    true_reward: Callable[[LeafProblem], np.ndarray] | None = None,
    initial: Callable[[LeafProblem], np.ndarray] | None = None,
) -> list[LeafProblem]:
    """One leaf problem per context of a MAXQ task graph (every call path below the root).

    The leaf model of a context is its subtask's SMDP from ``solution``: the active abstract
    states (``abstraction=True``; Taxi: Get 100 + 4 exits, Put 100 + 16 exits, Nav 24 + 1) or the
    active full states (``abstraction=False``: CHIRL without state abstraction), then the exit
    states, which are terminal and hold their learned reward. Actions are the subtask's children;
    a macro action's weights are the child's discounted exit kernel under the child's policy in
    ``solution`` (default: the MAXQ solution of the model), taken as known dynamics, as the
    paper's appendix takes ``T(s, Nav(c)) = (x_c, y_c)``.

    Parameters
    ----------
    graph : hmdp.taskgraph.TaskGraph
    features : float array (S_flat, d), or callable (bound subtask, flat indices (n,)) -> (n, d)
        State features, read at a representative flat state of each leaf state (for an abstract
        state, the full state its model was read from); a callable can mark the abstracted
        variables (the paper's IGNORE).
    hierarchy : ContextHierarchy, optional
        Default :meth:`ContextHierarchy.from_taskgraph`.
    solution : HierarchySolution, optional
        A :func:`hmdp.solvers.solve_hierarchy` result whose subtask models to use.
    abstraction : bool
        Passed to ``solve_hierarchy`` when ``solution`` is None.
    true_reward, initial : callable LeafProblem -> (S,) array, optional
        The true state reward of each context (for EVD) and its EVD start distribution.

    Returns
    -------
    list of LeafProblem
        In hierarchy context order. Problems with the same representatives share one features array.
    """
    from hmdp.solvers import solve_hierarchy

    hier = hierarchy if hierarchy is not None else ContextHierarchy.from_taskgraph(graph)
    hs = solution if solution is not None else solve_hierarchy(graph, abstraction=abstraction)
    S_flat = graph.mdp.n_states
    all_idx = np.arange(S_flat, dtype=np.int64)
    include_root = graph.root.name in hier.variables
    shared: dict[tuple[Any, ...], np.ndarray] = {}
    by_ctx: dict[Context, LeafProblem] = {}
    for path, sol in hs.solutions.items():
        path = tuple(path)
        below = path if include_root else path[1:]
        if not below:
            continue
        ctx = hier.context(list(below))
        sub = graph.subtask(path[-1])
        proj = sol.projection
        n = int(np.asarray(sol.states).shape[0])
        keys = _exit_keys(sol)
        exit_abs = np.asarray(proj.project(keys), dtype=np.int64) if keys.size else np.zeros(0, np.int64)
        if np.unique(exit_abs).size != exit_abs.size:
            raise ConfigError(f"subtask {sol.name!r}: two exits share an abstract state")
        exit_row = np.full(int(proj.size), -1, dtype=np.int64)
        exit_row[exit_abs] = n + np.arange(exit_abs.size)
        abs_of = np.asarray(proj.project(all_idx), dtype=np.int64)
        lookup = np.asarray(sol.lookup, dtype=np.int64)
        state_map = np.where(np.asarray(sub.terminal, dtype=bool), exit_row[abs_of], lookup[abs_of])
        reps = np.concatenate([np.asarray(sol.representatives, dtype=np.int64), keys])
        key = (tuple(getattr(sub, "abstraction", ())), reps.tobytes())
        feats = shared.get(key)
        if feats is None:
            raw = features(sub, reps) if callable(features) else np.asarray(features)[reps]
            feats = np.ascontiguousarray(raw, dtype=np.float64)
            shared[key] = feats
        prob = LeafProblem(
            context=ctx,
            model=sol.smdp,
            features=feats,
            actions=tuple(sol.children),
            state_map=state_map,
            subtask=path[-1],
            path=path,
            representatives=reps,
            solution=sol,
        )
        if true_reward is not None:
            prob = dataclasses.replace(prob, true_reward=np.asarray(true_reward(prob), dtype=np.float64))
        if initial is not None:
            prob = dataclasses.replace(prob, initial=np.asarray(initial(prob), dtype=np.float64))
        if ctx in by_ctx:
            raise ContextError(f"two call paths map to context {ctx.label!r}")
        by_ctx[ctx] = prob
    return [by_ctx[c] for c in hier.contexts if c in by_ctx]
