"""From learned leaf rewards to a hierarchical policy executed by call and return.

The learned reward of each context is a state reward on its subtask's abstract
states. Planning is bottom-up, as in the seed paper's appendix ("Execution of the
learned policy"):

1. :func:`hmdp.solvers.solve_hierarchy` with ``rewards`` and ``terminal_rewards`` set
   to the learned rewards solves every subtask, children first, so each parent's
   macro actions carry the exit kernels of the *learned* child policies;
2. each learned context's leaf model (its subtask's SMDP in that solution) is solved by
   value iteration with the learned state reward,
   ``Q(x, a) = R_kappa(x) + sum_x' W(x, a, x') V(x')``: the same Bellman equation CHIRL
   trained on (macro actions are transitions of the leaf model, their inner rewards
   belong to the child's own context);
3. the greedy leaf policies, one per call path, form a :class:`LearnedPolicy`, which the
   executor runs by call and return (:func:`hmdp.execution.execute`); its exact value
   on the flat MDP comes from :func:`hmdp.execution.evaluate`.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from chirl._checks import check_count, check_tol, rng_of
from chirl._errors import CHIRLTypeError, ConfigError, ContextError
from chirl._hierarchy import Context
from chirl._maxent import state_reward_model
from chirl._problems import LeafProblem, _exit_keys, leaf_rewards_to_abstract
from hmdp import SMDP
from hmdp._hpolicy import HierarchicalPolicy

if TYPE_CHECKING:
    from hmdp.solvers import HierarchyCache

__all__ = [
    "TIE_TOLERANCE",
    "ExecutionReport",
    "LearnedPolicy",
    "PlanResult",
    "evaluate_policy",
    "optimal_policy",
    "plan",
]

#: relative tolerance within which two Q values are a tie (value iteration runs to 1e-10)
TIE_TOLERANCE = 1e-8


def optimal_policy(model: SMDP, reward: np.ndarray, *, tol: float = 1e-10) -> np.ndarray:
    """Return the optimal policy of a state reward on a model, ties split evenly.

    Parameters
    ----------
    model : SMDP
        A learner's model (:func:`absorbing_model`, or a subtask's leaf SMDP).
    reward : float array, shape (S,)
        The state reward, received in ``s`` (a terminal state's value is its reward).
    tol : float
        Value-iteration tolerance.

    Returns
    -------
    float64 array, shape (S, A)
        Uniform over the available actions whose Q is within ``TIE_TOLERANCE * (1 + max|Q|)``
        of the best; terminal rows uniform over available actions (never used).
    """
    from hmdp.solvers import value_iteration

    r = np.asarray(reward, dtype=np.float64)
    if r.shape != (model.n_states,):
        raise ConfigError(f"reward must have shape ({model.n_states},); got {r.shape}")
    if not np.all(np.isfinite(r)):
        s = int(np.flatnonzero(~np.isfinite(r))[0])
        raise ConfigError(f"reward is {float(r[s])!r} at state {s}")
    m = state_reward_model(model, r)
    nt = 1 if m.n_states * m.n_actions < 50_000 else None  # thread start-up dominates small solves
    return _split_ties(m, np.asarray(value_iteration(m, tol=tol, n_threads=nt).q, dtype=np.float64))


def _split_ties(model: SMDP, q: np.ndarray) -> np.ndarray:
    """Uniform over the available actions within ``TIE_TOLERANCE * (1 + max|Q|)`` of the best, (S, A)."""
    avail = np.asarray(model.available, dtype=bool)
    q = np.where(avail, q, -np.inf)
    best = q.max(axis=1, keepdims=True)
    scale = TIE_TOLERANCE * (1.0 + np.abs(np.where(avail, q, 0.0)).max())
    pi = (q >= best - scale).astype(np.float64)
    pi[model.terminal] = avail[model.terminal]
    pi[pi.sum(axis=1) == 0, 0] = 1.0  # rows with no available action (exits): never used
    return pi / pi.sum(axis=1, keepdims=True)


class LearnedPolicy(HierarchicalPolicy):
    """Optimal policies of learned leaf rewards, one per call path (ties split evenly); others delegate.

    Parameters
    ----------
    graph : TaskGraph
    leaves : mapping path -> (solution, children, policy)
        For each learned call path (root first): the subtask solution whose ``index(full states)``
        gives SMDP rows, its children names (column order of ``policy``) and the policy per row:
        the chosen column ``(n,)`` int, or probabilities ``(n, len(children))``.
    fallback : HierarchicalPolicy
        Used for call paths without a learned leaf (the dummy root).

    The policy is deterministic (vectorized :meth:`choices`) when every leaf policy is; otherwise
    :meth:`probabilities` gives each caller's distribution and the executor draws from it.
    """

    def __init__(
        self,
        graph: Any,
        leaves: Mapping[tuple[str, ...], tuple[Any, Sequence[str], np.ndarray]],
        fallback: HierarchicalPolicy,
    ) -> None:
        super().__init__(graph)
        self.fallback = fallback
        self._leaves: dict[tuple[str, ...], tuple[Any, tuple[str, ...], np.ndarray, np.ndarray]] = {}
        det = bool(getattr(fallback, "deterministic", True))
        for path, (proj, children, policy) in leaves.items():
            kids = tuple(children)
            graph_kids = tuple(graph.subtask(path[-1]).children)
            col = {k: i for i, k in enumerate(graph_kids)}
            to_graph = np.array([col[k] for k in kids], dtype=np.int64)
            pol = np.asarray(policy)
            if pol.ndim == 2:  # probabilities: one-hot rows collapse to the deterministic form
                if np.all((pol == 0) | (pol == 1)):
                    pol = pol.argmax(axis=1)
                else:
                    pol = np.asarray(pol, dtype=np.float64)
                    det = False
            if pol.ndim == 1:
                pol = np.asarray(pol, dtype=np.int64)
            self._leaves[tuple(path)] = (proj, kids, pol, to_graph)
        self.deterministic = det

    @property
    def paths(self) -> tuple[tuple[str, ...], ...]:
        """The learned call paths."""
        return tuple(self._leaves)

    def _rows(self, path: tuple[str, ...], sol: Any, states: np.ndarray) -> np.ndarray:
        x = np.asarray(sol.index(np.asarray(states, dtype=np.int64)), dtype=np.int64)
        if (x < 0).any():
            from hmdp import ExecutionError

            bad = int(np.asarray(states)[np.flatnonzero(x < 0)[0]])
            raise ExecutionError(f"caller {path[-1]!r} is not active at state {bad}")
        return x

    def probabilities(self, stack: Sequence[str], state: Any) -> Mapping[str, float]:
        """Return the caller's distribution over its children at ``state``."""
        path = tuple(stack)
        leaf = self._leaves.get(path)
        if leaf is None:
            return self.fallback.probabilities(stack, state)
        sol, kids, policy, _ = leaf
        x = int(self._rows(path, sol, np.array([self._state_index(state)]))[0])
        if policy.ndim == 1:
            return {kids[int(policy[x])]: 1.0}
        return {kids[j]: float(p) for j, p in enumerate(policy[x]) if p > 0}

    def act(self, stack: Sequence[str], state: Any) -> str:
        """Return the child the caller ``stack[-1]`` picks at ``state`` (the first of tied ones)."""
        path = tuple(stack)
        leaf = self._leaves.get(path)
        if leaf is None:
            return self.fallback.act(stack, state)
        sol, kids, policy, _ = leaf
        x = int(self._rows(path, sol, np.array([self._state_index(state)]))[0])
        return kids[int(policy[x] if policy.ndim == 1 else np.argmax(policy[x]))]

    def choices(self, stack: Sequence[str], states: np.ndarray) -> np.ndarray:
        """Vectorized :meth:`act`: column of the chosen child in ``graph[stack[-1]].children``."""
        path = tuple(stack)
        leaf = self._leaves.get(path)
        if leaf is None:
            return self.fallback.choices(stack, states)
        sol, _, policy, to_graph = leaf
        x = self._rows(path, sol, states)
        return to_graph[policy[x] if policy.ndim == 1 else policy[x].argmax(axis=1)]


@dataclass(frozen=True, eq=False)
class PlanResult:
    """Result of :func:`plan`."""

    policy: LearnedPolicy  # the executable hierarchical policy
    solution: Any  # HierarchySolution of solve_hierarchy with the learned rewards
    leaf_values: dict[tuple[str, ...], np.ndarray]  # path -> [n + n_exit] optimal leaf values (SMDP rows)
    leaf_policies: dict[tuple[str, ...], np.ndarray]  # path -> [n + n_exit, children] probabilities per row


def plan(
    graph: Any,
    problems: Iterable[LeafProblem] | Mapping[Context, LeafProblem],
    rewards: Mapping[Context, np.ndarray] | Mapping[str, np.ndarray],
    *,
    tol: float = 1e-10,
    cache: HierarchyCache | None = None,
) -> PlanResult:
    """Plan with learned leaf rewards into a :class:`LearnedPolicy` (see the module docstring).

    Parameters
    ----------
    graph : hmdp.taskgraph.TaskGraph
    problems : leaf problems from :func:`chirl.taskgraph_problems` (they carry paths and projections)
        One per call path below the root (the root too when it is a context).
    rewards : mapping context (or label) -> float array (S_kappa,)
        Learned leaf rewards on each problem's leaf states (:meth:`chirl.CHIRL.rewards`), one for
        every problem: no context falls back to the model's true reward.
    tol : float
        Tolerance of the solves.
    cache : hmdp.solvers.HierarchyCache, optional
        Passed to ``solve_hierarchy``: a caller that plans on the same graph again and again
        (every epoch's evaluation) keeps one beside the graph, so later plans skip the
        graph's analysis and reuse the models' structure. The numbers are the same without it.

    Returns
    -------
    PlanResult

    Raises
    ------
    ConfigError
        A context of ``problems`` (or a call path of ``graph`` below the root) has no learned
        reward (the message lists them), a reward has the wrong shape or a NaN or infinite entry
        (named with its context and state), or the problems are not task-graph leaf problems.
    ContextError
        A key of ``rewards`` names no leaf problem, or two keys name the same context.
    """
    from hmdp.solvers import solve_hierarchy, value_iteration

    tol = check_tol(tol)
    if not isinstance(rewards, Mapping):
        raise CHIRLTypeError(
            f"rewards must be a mapping context (or label) -> array; got {type(rewards).__name__}"
        )
    probs = list(problems.values()) if isinstance(problems, Mapping) else list(problems)
    by_label = {p.context.label: p for p in probs}
    path_rewards: dict[tuple[str, ...], tuple[np.ndarray, np.ndarray]] = {}
    given: set[str] = set()
    for key, r in rewards.items():
        label = key.label if isinstance(key, Context) else str(key)
        p = by_label.get(label)
        if p is None:
            raise ContextError(f"no leaf problem for context {label!r}")
        if label in given:
            raise ContextError(f"rewards: context {label!r} is given twice (as a Context and as a label)")
        given.add(label)
        if p.path is None or p.solution is None:
            raise ConfigError(
                f"context {label!r}: plan() needs task-graph leaf problems (taskgraph_problems)"
            )
        try:
            arr = np.ascontiguousarray(r, dtype=np.float64)
        except (TypeError, ValueError):
            raise CHIRLTypeError(f"context {label!r}: reward must be a float array; got {r!r}") from None
        if arr.shape != (p.n_states,):
            raise ConfigError(f"context {label!r}: reward must have shape ({p.n_states},); got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            s = int(np.flatnonzero(~np.isfinite(arr))[0])
            raise ConfigError(f"context {label!r}: reward is {float(arr[s])!r} at leaf state {s}")
        path_rewards[p.path] = leaf_rewards_to_abstract(p.solution, arr)
    missing = [label for label in by_label if label not in given]
    if missing:
        raise ConfigError(
            f"plan: no learned reward for context(s) {', '.join(repr(x) for x in missing)} "
            f"({len(given)} of {len(by_label)} given); plan() never falls back to the true reward"
        )
    uncovered = [p for p in graph.paths() if len(p) > 1 and p not in path_rewards]
    if uncovered:
        raise ConfigError(
            "plan: no leaf problem (and so no learned reward) for call path(s) "
            f"{', '.join('/'.join(p) for p in uncovered)} of the task graph; pass the problems of "
            "every context (taskgraph_problems)"
        )
    S_flat = graph.mdp.n_states
    abstraction = any(int(p.solution.projection.size) != S_flat for p in probs if p.solution is not None)
    hs = solve_hierarchy(
        graph,
        abstraction=abstraction,
        check=False,
        tol=tol,
        rewards={k: v[0] for k, v in path_rewards.items()},
        terminal_rewards={k: v[1] for k, v in path_rewards.items()},
        cache=cache,
    )
    leaves: dict[tuple[str, ...], tuple[Any, Sequence[str], np.ndarray]] = {}
    values: dict[tuple[str, ...], np.ndarray] = {}
    policies: dict[tuple[str, ...], np.ndarray] = {}
    nt = 1 if S_flat < 50_000 else None
    for path, (r_abs, rt_abs) in path_rewards.items():
        sol = hs.solutions[path]
        keys = _exit_keys(sol)
        rows = np.concatenate(
            [
                r_abs[np.asarray(sol.states, dtype=np.int64)],
                rt_abs[np.asarray(sol.projection.project(keys), dtype=np.int64)],
            ]
            if keys.size
            else [r_abs[np.asarray(sol.states, dtype=np.int64)]]
        )
        vi = value_iteration(state_reward_model(sol.smdp, rows), tol=tol, n_threads=nt)
        pol = _split_ties(sol.smdp, np.asarray(vi.q, dtype=np.float64))
        leaves[path] = (sol, tuple(sol.children), pol)
        values[path] = np.asarray(vi.values)
        policies[path] = pol
    return PlanResult(
        policy=LearnedPolicy(graph, leaves, hs.policy),
        solution=hs,
        leaf_values=values,
        leaf_policies=policies,
    )


@dataclass(frozen=True)
class ExecutionReport:
    """Call-and-return execution of a hierarchical policy on the flat task."""

    success_rate: float  # fraction of episodes whose root returned within max_steps
    mean_return: float  # mean undiscounted return per episode
    mean_discounted_return: float  # mean discounted return per episode
    mean_length: float  # mean primitive steps per episode
    exact_value: float  # sum_s nu0(s) V^pi(s), exact (hmdp.execution.evaluate)
    episodes: int  # number of episodes run


def evaluate_policy(
    graph: Any,
    policy: HierarchicalPolicy,
    *,
    episodes: int = 200,
    max_steps: int = 200,
    rng: int | np.random.Generator | None = 0,
    start: int | None = None,
) -> ExecutionReport:
    """Execute a hierarchical policy by call and return from ``mdp.initial``; success, return, exact value.

    An episode succeeds when the root returns (its task is done or the MDP terminates) within
    ``max_steps`` primitive steps (Taxi: 200, as gymnasium). ``start`` fixes the start state
    (default: sampled from ``mdp.initial``); ``rng`` seeds starts and transitions.

    Parameters
    ----------
    graph : hmdp.taskgraph.TaskGraph
    policy : HierarchicalPolicy
        E.g. :attr:`PlanResult.policy`.
    episodes : int
        Episodes to run, >= 1.
    max_steps : int
        Primitive step cap of an episode, >= 1.
    rng : int or Generator, optional
        Seeds starts and transitions.
    start : int, optional
        A flat state index in ``[0, S)``.

    Returns
    -------
    ExecutionReport

    Raises
    ------
    ConfigError
        ``episodes`` or ``max_steps`` is not an int >= 1, or ``start`` is not a state index.
    """
    from hmdp import ExecutionError
    from hmdp.execution import evaluate, execute

    episodes = check_count(episodes, "episodes")
    max_steps = check_count(max_steps, "max_steps")
    n_states = int(graph.mdp.n_states)
    if start is not None and (
        isinstance(start, bool) or not isinstance(start, (int, np.integer)) or not 0 <= int(start) < n_states
    ):
        raise ConfigError(f"start must be a state index in [0, {n_states}); got {start!r}")
    mdp = graph.mdp
    gen = rng_of(rng)
    ok = 0
    rets, disc, lens = [], [], []
    for _ in range(episodes):
        s0 = int(gen.choice(mdp.n_states, p=mdp.initial)) if start is None else int(start)
        seed = int(gen.integers(2**31 - 1))
        try:
            ep: Any = execute(graph, policy, s0, rng=seed, max_steps=max_steps)
            ok += bool(ep.terminated)
        except ExecutionError as exc:  # past max_steps: a failure, its partial episode still counts
            ep = getattr(exc, "episode", None)
            if ep is None:
                raise
        rets.append(float(np.sum(ep.rewards)))
        disc.append(ep.discounted_return(mdp.gamma))
        lens.append(len(ep))
    ev = evaluate(graph, policy)
    return ExecutionReport(
        success_rate=ok / episodes,
        mean_return=float(np.mean(rets)) if rets else float("nan"),
        mean_discounted_return=float(np.mean(disc)) if disc else float("nan"),
        mean_length=float(np.mean(lens)) if lens else float("nan"),
        exact_value=float(ev.value),
        episodes=episodes,
    )
