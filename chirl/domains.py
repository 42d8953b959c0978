"""Domain glue for CHIRL: Taxi, GoalNav and JctNav as IRL tasks.

An :class:`IRLTask` bundles, for one benchmark domain of the seed paper (section 4.3):

- the context hierarchy (GoalNav: ``destination``; JctNav: ``rule -> intention``; Taxi: one
  variable per subtask family, :meth:`chirl.ContextHierarchy.from_taskgraph`);
- leaf problems of three kinds, one per context, all on the same data:

  ``"abstract"``
      CHIRL's leaf models: the subtask's abstract states (Taxi: Get 125, Put 100, Nav 25;
      GoalNav: the 25 cells of the destination's view; JctNav has no abstraction: the flat
      1024 cells);
  ``"full"``
      the same leaf models on full states (CHIRL without state abstraction, the paper's
      section 5.2 ablation; Taxi: 500 states for every subtask);
  ``"flat"``
      the flat MDP with primitive actions only, one copy per context (ending where the
      context's subtask ends): what MaxEnt IRL and DeepMaxEntIRL learn on;

- state features (Taxi: the 4-tuple ``(row, col, passenger, destination)`` one-hot per
  variable with an extra ``IGNORE`` value for variables the leaf abstracts away, as the
  paper's appendix says; GoalNav: one-hot cell; JctNav: lane + local 3 x 3 road map);
- the true state reward of each context (for per-context EVD);
- an expert producing context-labelled demonstrations (Taxi: the MAXQ solution of
  :func:`hmdp.solvers.solve_hierarchy` executed by call and return with
  :func:`hmdp.execution.execute`; GoalNav and JctNav: the optimal policy of each context);
- :meth:`IRLTask.evaluate`: the learned rewards planned into a policy and measured on the
  flat task: EVD (exact: policy evaluation on the flat chain or the state-by-stack chain),
  the EVD of the uniform random policy over primitive actions, and the success rate of
  episodes from ``mdp.initial`` executed by call and return within the step cap.

Expert trajectories are generated once (:meth:`IRLTask.expert_trajectories`) and turned into
:class:`chirl.Demonstrations` for any kind of leaf problem
(:meth:`IRLTask.demonstrations`), so every method learns from exactly the same data.

Taxi true leaf rewards (a state reward received in ``s``; the paper gives none):
``Nav(t)``: -1 on every cell but the target, 0 at the target; ``Get``: -1 at every state with
the passenger waiting, 0 once aboard; ``Put``: -1 while the passenger is aboard, +20 at the
delivered exits and -10 at any other exit. Under each, the MAXQ expert's leaf policy is optimal
(tested). A flat-kind reward (over all flat states) is planned through the task graph by
averaging it over the flat states of each abstract state.
"""

from __future__ import annotations

import abc
import dataclasses
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from chirl._demos import Demonstrations
from chirl._errors import CHIRLError
from chirl._hierarchy import Context, ContextHierarchy
from chirl._maxent import state_reward_model
from chirl._problems import LeafProblem, flat_problems
from hmdp import TabularMDP

__all__ = [
    "IGNORE",
    "KINDS",
    "TASKS",
    "Evaluation",
    "ExpertTrajectories",
    "GoalNavTask",
    "IRLTask",
    "JctNavTask",
    "TaxiTask",
    "make_task",
    "rollouts",
    "taxi_feature_names",
    "taxi_features",
    "taxi_graph",
]

logger = logging.getLogger(__name__)

IGNORE = "IGNORE"  #: the feature value of a variable a leaf abstracts away (seed paper, appendix)
KINDS: tuple[str, ...] = ("abstract", "full", "flat")
_MAX_STEPS = 200


# ---- results ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Evaluation:
    """A learned policy measured on the flat task (see :meth:`IRLTask.evaluate`)."""

    evd: float  # sum_s nu0(s) [V*(s) - V^pi(s)] under the true reward, task reward units (exact)
    evd_random: float  # the same for the uniform random policy over primitive actions
    evd_fraction: float  # evd / evd_random (scale-free)
    evd_normalized: float  # evd / sum_s |R*(s)| for a state reward (NaN for Taxi's (s, a) reward)
    success_rate: float  # fraction of episodes that reached the goal within max_steps
    mean_return: float  # mean undiscounted return of those episodes
    optimal_value: float  # sum_s nu0(s) V*(s)
    policy_value: float  # sum_s nu0(s) V^pi(s)
    episodes: int  # number of executed episodes
    max_steps: int  # step cap of an episode

    def as_dict(self) -> dict[str, float | int]:
        """Return the fields as a plain dict (JSON-ready)."""
        return {
            k: (int(v) if k in ("episodes", "max_steps") else float(v))
            for k, v in dataclasses.asdict(self).items()
        }


@dataclass(frozen=True, eq=False)
class ExpertTrajectories:
    """Expert episodes on the flat task, each step labelled with its (deepest) context."""

    states: tuple[np.ndarray, ...]  # [n] int64 arrays (T_i + 1,): flat states
    actions: tuple[np.ndarray, ...]  # [n] int64 arrays (T_i,): primitive action indices
    labels: tuple[tuple[str, ...], ...]  # [n] (T_i,): label of the context each step was taken in
    stacks: tuple[tuple[tuple[str, ...], ...], ...] | None  # [n] (T_i,) call stacks (task-graph domains)
    reached: np.ndarray  # [n] bool: the episode reached the goal within the step cap

    def __len__(self) -> int:
        return len(self.states)

    @property
    def n_pairs(self) -> int:
        """Total number of primitive steps."""
        return int(sum(a.shape[0] for a in self.actions))


def _rng(rng: int | np.random.Generator | None) -> np.random.Generator:
    return rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)


def _check_count(n: object, what: str, lo: int = 1) -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or int(n) < lo:
        raise CHIRLError(f"{what} must be an int >= {lo}; got {n!r}")
    return int(n)


def rollouts(
    mdp: TabularMDP,
    policies: np.ndarray,
    starts: np.ndarray,
    which: np.ndarray,
    rng: np.random.Generator,
    *,
    max_steps: int = _MAX_STEPS,
    terminal: np.ndarray | None = None,
) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray]:
    """Vectorized episodes of deterministic flat policies.

    Parameters
    ----------
    mdp : TabularMDP
    policies : int array, shape (K, S)
        Action index per state of each of ``K`` policies.
    starts : int array, shape (n,)
        Start state of each episode.
    which : int array, shape (n,)
        Policy of each episode.
    rng : numpy Generator
    max_steps : int
        Step cap.
    terminal : bool array, shape (K, S), optional
        Where each policy's episodes end (default ``mdp.terminal``).

    Returns
    -------
    states, actions, reached
        Per episode the states (T + 1,) and actions (T,), and whether it ended in a terminal state.
    """
    A = mdp.n_actions
    T = mdp.transitions
    cum = np.cumsum(T.data)
    term = np.broadcast_to(mdp.terminal, (policies.shape[0], mdp.n_states)) if terminal is None else terminal
    state = np.asarray(starts, dtype=np.int64).copy()
    per_s: list[list[int]] = [[int(x)] for x in state]
    per_a: list[list[int]] = [[] for _ in range(state.shape[0])]
    alive = ~term[which, state]
    for _ in range(max_steps):
        if not alive.any():
            break
        ids = np.flatnonzero(alive)
        s = state[ids]
        a = policies[which[ids], s]
        row = s * A + a
        lo, hi = T.indptr[row], T.indptr[row + 1]
        base = np.where(lo > 0, cum[np.maximum(lo - 1, 0)], 0.0)
        target = base + rng.random(ids.size) * (cum[hi - 1] - base)
        pos = np.clip(np.searchsorted(cum, target, side="right"), lo, hi - 1)
        nxt = T.indices[pos].astype(np.int64)
        state[ids] = nxt
        for i, aa, s2 in zip(ids.tolist(), a.tolist(), nxt.tolist(), strict=True):
            per_a[i].append(aa)
            per_s[i].append(s2)
        alive[ids] = ~term[which[ids], nxt]
    reached = term[which, state]
    return (
        [np.asarray(x, dtype=np.int64) for x in per_s],
        [np.asarray(x, dtype=np.int64) for x in per_a],
        np.asarray(reached, dtype=bool),
    )


def _greedy(problem: LeafProblem, reward: np.ndarray, tol: float = 1e-10) -> np.ndarray:
    """Optimal leaf policy (action index per leaf state) of a state reward on a leaf model."""
    from hmdp.solvers import value_iteration

    model = state_reward_model(problem.model, np.asarray(reward, dtype=np.float64))
    nt = 1 if model.n_states * model.n_actions < 50_000 else None
    return np.asarray(value_iteration(model, tol=tol, n_threads=nt).policy, dtype=np.int64)


# ---- the task interface ----------------------------------------------------------------------
class IRLTask(abc.ABC):
    """A benchmark domain seen by the IRL learners (module docstring).

    Attributes
    ----------
    name : str
        ``"taxi"``, ``"goalnav"`` or ``"jctnav"``.
    domain : hmdp.domains.Domain
        The underlying domain (``.mdp`` is the flat task).
    hierarchy : ContextHierarchy
    max_steps : int
        Step cap of an episode (200, as gymnasium's Taxi).
    hyperparameters : dict
        The paper's per-benchmark ``lr``, ``l1``, ``l2`` and ``epochs`` (appendix table).
    """

    name: str
    domain: Any
    hierarchy: ContextHierarchy
    max_steps: int = _MAX_STEPS
    hyperparameters: ClassVar[dict[str, float]] = {"lr": 1e-2, "l1": 1e-3, "l2": 0.8, "epochs": 500}

    def __init__(self) -> None:
        self._problems: dict[str, list[LeafProblem]] = {}

    @property
    def mdp(self) -> TabularMDP:
        """The flat task."""
        return self.domain.mdp

    def problems(self, kind: str = "abstract") -> list[LeafProblem]:
        """Leaf problems of one kind, in hierarchy context order (cached).

        Parameters
        ----------
        kind : {"abstract", "full", "flat"}
        """
        if kind not in KINDS:
            raise CHIRLError(f"unknown kind of leaf problems {kind!r}; kinds: {', '.join(KINDS)}")
        if kind not in self._problems:
            self._problems[kind] = self._build_problems(kind)
        return self._problems[kind]

    @abc.abstractmethod
    def _build_problems(self, kind: str) -> list[LeafProblem]: ...

    @abc.abstractmethod
    def expert_trajectories(self, n: int, rng: int | np.random.Generator | None = 0) -> ExpertTrajectories:
        """``n`` expert episodes from the task's start distribution, labelled by context."""

    def demonstrations(self, trajectories: ExpertTrajectories, kind: str = "abstract") -> Demonstrations:
        """Turn expert trajectories into :class:`~chirl.Demonstrations` on the leaf problems of ``kind``."""
        probs = self.problems(kind)
        items: list[tuple[Sequence[Any], Sequence[Any], Sequence[Any]]] = [
            (st.tolist(), ac.tolist(), lab)
            for st, ac, lab in zip(
                trajectories.states, trajectories.actions, trajectories.labels, strict=True
            )
        ]
        return Demonstrations.from_arrays(self.hierarchy, items, probs)

    def true_rewards(self, kind: str = "abstract") -> dict[str, np.ndarray]:
        """Return the true state reward of each context on its leaf states, by context label."""
        return {
            p.context.label: np.asarray(p.true_reward)
            for p in self.problems(kind)
            if p.true_reward is not None
        }

    @abc.abstractmethod
    def evaluate(
        self,
        rewards: Mapping[Context, np.ndarray] | Mapping[str, np.ndarray],
        kind: str = "abstract",
        *,
        episodes: int = 200,
        rng: int | np.random.Generator | None = 0,
    ) -> Evaluation:
        """Plan with learned leaf rewards (of leaf problems of ``kind``) and measure on the flat task.

        Parameters
        ----------
        rewards : mapping context (or label) -> float array (S_kappa,)
            Learned leaf rewards, e.g. :meth:`chirl.CHIRL.rewards`.
        kind : {"abstract", "full", "flat"}
            The kind of leaf problems the rewards live on.
        episodes : int
            Episodes executed for the success rate (from ``mdp.initial``).
        rng : int or Generator
            Seeds the episodes.
        """

    def evaluate_expert(
        self, *, episodes: int = 200, rng: int | np.random.Generator | None = 0
    ) -> Evaluation:
        """:meth:`evaluate` with the true leaf rewards (a sanity check: EVD about 0, success 1)."""
        return self.evaluate(self.true_rewards("abstract"), "abstract", episodes=episodes, rng=rng)

    def _rewards_by_label(
        self, rewards: Mapping[Context, np.ndarray] | Mapping[str, np.ndarray], kind: str
    ) -> dict[str, np.ndarray]:
        probs = {p.context.label: p for p in self.problems(kind)}
        out: dict[str, np.ndarray] = {}
        for key, r in rewards.items():
            label = self.hierarchy.context(key).label
            p = probs.get(label)
            if p is None:
                raise CHIRLError(f"{self.name}: no {kind} leaf problem for context {label!r}")
            arr = np.asarray(r, dtype=np.float64)
            if arr.shape != (p.n_states,):
                raise CHIRLError(
                    f"{self.name}: reward of context {label!r} must have shape ({p.n_states},) on the {kind} "
                    f"leaf; got {arr.shape}"
                )
            out[label] = arr
        missing = [lab for lab in probs if lab not in out]
        if missing:
            raise CHIRLError(f"{self.name}: no learned reward for context(s) {', '.join(missing)}")
        return out

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.domain!r}, {self.hierarchy.n_contexts} contexts)"


def _evd_fields(
    mdp: TabularMDP,
    true_reward: np.ndarray | None,
    *,
    policy: np.ndarray | None = None,
    values: np.ndarray | None = None,
    initial: np.ndarray | None = None,
) -> tuple[float, float, float, float, float, float]:
    from chirl.metrics import evd

    e = evd(mdp, true_reward, policy=policy, values=values, initial=initial)
    return e.raw, e.random, e.fraction, e.normalized, e.optimal_value, e.policy_value


# ---- GoalNav -----------------------------------------------------------------------------------
class GoalNavTask(IRLTask):
    """GoalNav (seed paper, section 4.3.1): one context variable ``destination`` (R, G, Y, B).

    The flat task has states ``(row, col, destination)`` (100 at size 5); each context's
    abstract leaf is the 25-cell navigation MDP of its destination
    (:func:`hmdp.domains.goalnav.view`), with the one-hot cell as features and the true state
    reward +5 at the goal cell. The expert is the optimal policy of each view; episodes start
    from the flat ``mdp.initial`` (uniform over non-goal states of all destinations) and are
    labelled with their destination.

    Parameters
    ----------
    size : int
        Grid side (5 in the paper).
    slip : float
        Probability of a perpendicular move (0.2: the paper's 0.8 / 0.1 / 0.1).
    gamma : float
        Discount.
    max_steps : int
        Step cap of an episode.
    """

    name = "goalnav"

    def __init__(self, size: int = 5, *, slip: float = 0.2, gamma: float = 0.95, max_steps: int = _MAX_STEPS):
        super().__init__()
        from hmdp.domains import goalnav

        self.domain = goalnav.make(gamma=gamma, size=size, slip=slip)
        self.views = goalnav.views(gamma=gamma, size=size, slip=slip)
        self.destinations = tuple(self.views)
        self.hierarchy = ContextHierarchy({"destination": list(self.destinations)})
        self.max_steps = _check_count(max_steps, "max_steps")
        codes = self.mdp.space.decode()
        n = int(size)
        self._cell = codes[:, 0] * n + codes[:, 1]  # [S] cell of each flat state
        self._dest = codes[:, 2]  # [S] destination code of each flat state
        self._true_cells = goalnav.destination_rewards(n)

    def context_of(self, destination: str) -> Context:
        """Return the context of a destination."""
        return self.hierarchy.context([("destination", destination)])

    def _build_problems(self, kind: str) -> list[LeafProblem]:
        out = []
        if kind == "abstract":
            n_cells = self._cell.max() + 1
            feats = np.eye(int(n_cells))
            for k, (d, v) in enumerate(self.views.items()):
                smap = np.where(self._dest == k, self._cell, -1).astype(np.int64)
                out.append(
                    LeafProblem(
                        self.context_of(d),
                        v.mdp.to_smdp(),
                        feats,
                        tuple(v.mdp.actions),
                        state_map=smap,
                        true_reward=self._true_cells[d],
                        initial=v.mdp.initial,
                    )
                )
            return out
        # "full" and "flat" coincide here: the flat model has primitive actions only
        true: dict[Context | str, np.ndarray] = {}
        ini: dict[Context | str, np.ndarray] = {}
        for k, d in enumerate(self.destinations):
            true[self.context_of(d).label] = np.where(self._dest == k, self.domain.state_reward, 0.0)
            block = (self._dest == k) & ~self.mdp.terminal
            ini[self.context_of(d).label] = block / block.sum()
        return flat_problems(self.hierarchy, self.mdp, self.domain.features, true_rewards=true, initial=ini)

    def _expert_policies(self) -> np.ndarray:
        from hmdp.solvers import value_iteration

        pol = np.zeros((1, self.mdp.n_states), dtype=np.int64)
        for k, v in enumerate(self.views.values()):
            leaf = np.asarray(value_iteration(v.mdp, tol=1e-12, n_threads=1).policy, dtype=np.int64)
            block = self._dest == k
            pol[0, block] = leaf[self._cell[block]]
        return pol

    def expert_trajectories(self, n: int, rng: int | np.random.Generator | None = 0) -> ExpertTrajectories:
        """``n`` expert episodes from ``mdp.initial``; each labelled with its destination."""
        n = _check_count(n, "n")
        gen = _rng(rng)
        starts = gen.choice(self.mdp.n_states, size=n, p=self.mdp.initial)
        st, ac, reached = rollouts(
            self.mdp,
            self._expert_policies(),
            starts,
            np.zeros(n, dtype=np.int64),
            gen,
            max_steps=self.max_steps,
        )
        labels = tuple(
            (self.context_of(self.destinations[int(self._dest[s[0]])]).label,) * a.shape[0]
            for s, a in zip(st, ac, strict=True)
        )
        return ExpertTrajectories(tuple(st), tuple(ac), labels, None, reached)

    def flat_policy(self, rewards: Mapping[Any, np.ndarray], kind: str = "abstract") -> np.ndarray:
        """Greedy flat policy (S,) of learned leaf rewards: each state follows its destination's leaf."""
        table = self._rewards_by_label(rewards, kind)
        pol = np.zeros(self.mdp.n_states, dtype=np.int64)
        for p in self.problems(kind):
            k = self.destinations.index(str(p.context.values[0]))
            leaf = _greedy(p, table[p.context.label])
            block = np.flatnonzero(self._dest == k)
            assert p.state_map is not None  # both kinds carry a state map
            pol[block] = leaf[p.state_map[block]]
        return pol

    def evaluate(
        self,
        rewards: Mapping[Context, np.ndarray] | Mapping[str, np.ndarray],
        kind: str = "abstract",
        *,
        episodes: int = 200,
        rng: int | np.random.Generator | None = 0,
    ) -> Evaluation:
        """EVD on the flat task under the +5 goal reward, and the success of episodes from ``mdp.initial``."""
        pol = self.flat_policy(rewards, kind)
        raw, rand, frac, norm, opt, val = _evd_fields(self.mdp, self.domain.state_reward, policy=pol)
        gen = _rng(rng)
        episodes = _check_count(episodes, "episodes", 0)
        if episodes == 0:
            return Evaluation(raw, rand, frac, norm, math.nan, math.nan, opt, val, 0, self.max_steps)
        starts = gen.choice(self.mdp.n_states, size=episodes, p=self.mdp.initial)
        _, _, reached = rollouts(
            self.mdp, pol[None], starts, np.zeros(episodes, np.int64), gen, max_steps=self.max_steps
        )
        rets = np.where(reached, float(self.domain.state_reward.max()), 0.0)
        return Evaluation(
            raw,
            rand,
            frac,
            norm,
            float(reached.mean()),
            float(rets.mean()),
            opt,
            val,
            episodes,
            self.max_steps,
        )


# ---- JctNav ------------------------------------------------------------------------------------
class JctNavTask(IRLTask):
    """JctNav (seed paper, section 4.3.2): contexts ``rule (RS, LS) -> intention (ST, TL, TR)``.

    All kinds of leaf problems are the flat 1024-cell model (the domain has no state
    abstraction), one per context with its own true reward and start
    (:meth:`hmdp.domains.jctnav.JctNavDomain.reward`, ``initial``). Features: the 36 one-hot
    columns of the domain. The expert is each context's optimal policy; ``n`` trajectories
    cycle through the six contexts. Success: the episode leaves the map through the intended
    exit in a correct lane (the +1 cells) within the step cap.

    Parameters
    ----------
    seed : int
        Places the junction.
    size : int
        Grid side (32 in the paper).
    slip : float
    gamma : float
    max_steps : int
    """

    name = "jctnav"
    hyperparameters: ClassVar[dict[str, float]] = {"lr": 5e-2, "l1": 2.0, "l2": 0.8, "epochs": 500}

    def __init__(
        self,
        seed: int = 0,
        size: int = 32,
        *,
        slip: float = 0.1,
        gamma: float = 0.95,
        max_steps: int = _MAX_STEPS,
    ) -> None:
        super().__init__()
        from hmdp.domains import jctnav

        self.domain = jctnav.make(seed=seed, size=size, gamma=gamma, slip=slip)
        self.hierarchy = ContextHierarchy(
            dict(self.domain.context_variables), list(self.domain.context_edges)
        )
        self.max_steps = _check_count(max_steps, "max_steps")

    def context_of(self, k: int) -> Context:
        """Return the hierarchy context of the domain's context ``k``."""
        rule, intention = self.domain.contexts[k]
        return self.hierarchy.context([("rule", rule), ("intention", intention)])

    def _build_problems(self, kind: str) -> list[LeafProblem]:
        d = self.domain
        ctxs = [self.context_of(k) for k in range(len(d.contexts))]
        return flat_problems(
            self.hierarchy,
            d.mdp,
            d.features,
            true_rewards={c.label: d.reward(k) for k, c in enumerate(ctxs)},
            initial={c.label: d.initial(k) for k, c in enumerate(ctxs)},
            contexts=ctxs,
        )

    def expert_trajectories(self, n: int, rng: int | np.random.Generator | None = 0) -> ExpertTrajectories:
        """``n`` expert rollouts (``JctNavDomain.demonstrations``), the contexts in turn."""
        n = _check_count(n, "n")
        ro = self.domain.demonstrations(n, rng, max_steps=self.max_steps)
        st, ac, lab = [], [], []
        reached = np.zeros(n, dtype=bool)
        pass_cells = self._pass_cells()
        for i in range(ro.n_episodes):
            s, a = ro.episode(i)
            k = int(ro.episode_contexts[i])
            st.append(s.astype(np.int64))
            ac.append(a.astype(np.int64))
            lab.append((self.context_of(k).label,) * a.shape[0])
            reached[i] = bool(pass_cells[k, s[-1]])
        return ExpertTrajectories(tuple(st), tuple(ac), tuple(lab), None, reached)

    def _pass_cells(self) -> np.ndarray:
        from hmdp.domains import jctnav

        d = self.domain
        return np.stack(
            [d.mdp.terminal & (d.reward(k) == jctnav.REWARD_PASS) for k in range(len(d.contexts))]
        )  # [K, S]

    def evaluate(
        self,
        rewards: Mapping[Context, np.ndarray] | Mapping[str, np.ndarray],
        kind: str = "abstract",
        *,
        episodes: int = 200,
        rng: int | np.random.Generator | None = 0,
    ) -> Evaluation:
        """Mean over the six contexts of the exact EVD (each from its start), and the success rate."""
        d = self.domain
        table = self._rewards_by_label(rewards, kind)
        probs = self.problems(kind)
        K = len(probs)
        pols = np.stack([_greedy(p, table[p.context.label]) for p in probs])  # [K, S]
        fields = np.array(
            [_evd_fields(d.mdp, d.reward(k), policy=pols[k], initial=d.initial(k)) for k in range(K)]
        )
        raw, rand, _, norm, opt, val = fields.mean(axis=0)
        gen = _rng(rng)
        episodes = _check_count(episodes, "episodes", 0)
        frac = float(raw / rand) if rand > 0 else math.nan
        if episodes == 0:
            return Evaluation(
                float(raw),
                float(rand),
                frac,
                float(norm),
                math.nan,
                math.nan,
                float(opt),
                float(val),
                0,
                self.max_steps,
            )
        which = np.arange(episodes, dtype=np.int64) % K
        starts = np.array([gen.choice(d.mdp.n_states, p=d.initial(int(k))) for k in which], dtype=np.int64)
        st, _, _ = rollouts(d.mdp, pols, starts, which, gen, max_steps=self.max_steps)
        pass_cells = self._pass_cells()
        ok = np.array([bool(pass_cells[which[i], st[i][-1]]) for i in range(episodes)])
        rets = np.array([float(d.reward(int(which[i]))[st[i]].sum()) for i in range(episodes)])
        return Evaluation(
            float(raw),
            float(rand),
            frac,
            float(norm),
            float(ok.mean()),
            float(rets.mean()),
            float(opt),
            float(val),
            episodes,
            self.max_steps,
        )


# ---- Taxi ----------------------------------------------------------------------------------------
def taxi_graph(domain: Any) -> Any:
    """Dietterich's Taxi task graph over a Taxi domain's flat model (the domain's own when it has one).

    Root -> Get, Put; Get -> pickup, Nav(t); Put -> dropoff, Nav(t); Nav(t) -> the four moves;
    abstractions Get (row, col, passenger), Put (row, col, destination), Nav (row, col). A domain
    without a graph gets :func:`hmdp.domains.taxi_graph.build` over its ``mdp`` and ``landmarks``.
    """
    if getattr(domain, "graph", None) is not None:
        return domain.graph
    from hmdp.domains.taxi_graph import build

    return build(domain.mdp, dict(domain.landmarks))


def taxi_features(space: Any, keep: Sequence[str] | None, states: np.ndarray) -> np.ndarray:
    """Encode the 4-tuple ``(row, col, passenger, destination)`` with ``IGNORE`` for abstracted variables.

    Each variable is one-hot over its values plus one extra column, ``IGNORE``, set for every
    state when the variable is not kept (the seed paper's appendix: in Get the destination is
    ``IGNORE``, so ``(x, y, pl, IGNORE)``). All leaves thus share one feature layout.

    Parameters
    ----------
    space : FactoredSpace
        The Taxi state space.
    keep : sequence of str or None
        Kept variables (None: all).
    states : int array, shape (n,)
        Flat state indices.

    Returns
    -------
    float64 array, shape (n, sum_v (|v| + 1))
        At size 5 with 4 terminals: 6 + 6 + 6 + 5 = 23 columns.
    """
    codes = space.decode(np.asarray(states, dtype=np.int64))  # [n, k]
    kept = set(space.names if keep is None else keep)
    cols = []
    for j, name in enumerate(space.names):
        size = space.variable(name).size
        block = np.zeros((codes.shape[0], size + 1))
        if name in kept:
            block[np.arange(codes.shape[0]), codes[:, j]] = 1.0
        else:
            block[:, size] = 1.0
        cols.append(block)
    return np.concatenate(cols, axis=1)


def taxi_feature_names(space: Any) -> tuple[str, ...]:
    """Column names of :func:`taxi_features`."""
    names: list[str] = []
    for name in space.names:
        var = space.variable(name)
        names.extend(f"{name}={v}" for v in var.values)
        names.append(f"{name}={IGNORE}")
    return tuple(names)


class TaxiTask(IRLTask):
    """Taxi (seed paper, section 4.3.3 and appendix): ten contexts, the paths of the MAXQ task graph.

    Parameters
    ----------
    size : int
        Grid side (5: gymnasium's Taxi).
    terminals : int
        Number of landmarks.
    slip : float
        Probability of a perpendicular move.
    gamma : float
        Discount.
    max_steps : int
        Step cap of an episode (200, as gymnasium).
    """

    name = "taxi"

    def __init__(
        self,
        size: int = 5,
        terminals: int = 4,
        *,
        slip: float = 0.0,
        gamma: float = 0.95,
        max_steps: int = _MAX_STEPS,
    ) -> None:
        super().__init__()
        from hmdp.domains import taxi
        from hmdp.solvers import solve_hierarchy

        self.domain = taxi.make(size=size, terminals=terminals, slip=slip, gamma=gamma)
        self.graph = taxi_graph(self.domain)
        self.hierarchy = ContextHierarchy.from_taskgraph(self.graph)
        self.max_steps = _check_count(max_steps, "max_steps")
        self.solution = solve_hierarchy(self.graph, abstraction=True)
        self._solution_full: Any = None
        self.space = self.mdp.space
        self.feature_names = taxi_feature_names(self.space)
        self.flat_features = taxi_features(self.space, None, np.arange(self.mdp.n_states))

    # -- leaf problems
    def _leaf_features(self, sub: Any, states: np.ndarray) -> np.ndarray:
        return taxi_features(self.space, tuple(sub.abstraction), states)

    def _full_features(self, sub: Any, states: np.ndarray) -> np.ndarray:
        return taxi_features(self.space, None, states)

    def _true_leaf_reward(self, problem: LeafProblem) -> np.ndarray:
        """Return the true leaf reward (module docstring): -1 at active states, exits 0 or +20 / -10."""
        model = problem.model
        r = np.where(model.terminal, 0.0, -1.0)
        if problem.subtask == "Put":
            reps = np.asarray(problem.representatives)
            cols = self.space.decode(reps)
            pas, dst = cols[:, self.space.position("passenger")], cols[:, self.space.position("destination")]
            r = np.where(model.terminal, np.where(pas == dst, 20.0, -10.0), -1.0)
        return r

    def _build_problems(self, kind: str) -> list[LeafProblem]:
        from chirl._problems import taskgraph_problems

        if kind == "abstract":
            return taskgraph_problems(
                self.graph,
                self._leaf_features,
                hierarchy=self.hierarchy,
                solution=self.solution,
                true_reward=self._true_leaf_reward,
            )
        if kind == "full":
            return taskgraph_problems(
                self.graph,
                self._full_features,
                hierarchy=self.hierarchy,
                solution=self._full_solution(),
                true_reward=self._true_leaf_reward,
            )
        # flat: the flat model per context, ending where the context's subtask ends
        term: dict[Context | str, np.ndarray] = {}
        for ctx in self.hierarchy.contexts:
            term[ctx.label] = np.asarray(self.graph.subtask(_subtask_of(ctx)).terminal)
        return flat_problems(self.hierarchy, self.mdp, self.flat_features, terminal=term)

    def _full_solution(self) -> Any:
        from hmdp.solvers import solve_hierarchy

        if self._solution_full is None:
            self._solution_full = solve_hierarchy(self.graph, abstraction=False)
        return self._solution_full

    # -- expert
    def expert_trajectories(self, n: int, rng: int | np.random.Generator | None = 0) -> ExpertTrajectories:
        """``n`` episodes of the MAXQ solution executed by call and return from ``mdp.initial``."""
        from hmdp import ExecutionError
        from hmdp.execution import execute

        n = _check_count(n, "n")
        gen = _rng(rng)
        mdp = self.mdp
        act = {a: i for i, a in enumerate(mdp.actions)}
        st, ac, lab, stk = [], [], [], []
        reached = np.zeros(n, dtype=bool)
        for i in range(n):
            seed = int(gen.integers(2**31 - 1))
            s0 = int(gen.choice(mdp.n_states, p=mdp.initial))
            try:
                ep = execute(self.graph, self.solution.policy, s0, rng=seed, max_steps=self.max_steps)
            except ExecutionError as exc:  # pragma: no cover - the MAXQ expert always delivers
                ep = exc.episode  # type: ignore[attr-defined]  # the partial episode
            st.append(ep.state_indices)
            ac.append(np.array([act[a] for a in ep.actions], dtype=np.int64))
            stacks = tuple(tuple(s) for s in ep.stacks)
            stk.append(stacks)
            lab.append(tuple(self.hierarchy.context(list(s[1:])).label for s in stacks))
            reached[i] = bool(ep.terminated and mdp.terminal[ep.state_indices[-1]])
        return ExpertTrajectories(tuple(st), tuple(ac), tuple(lab), tuple(stk), reached)

    def demonstrations(self, trajectories: ExpertTrajectories, kind: str = "abstract") -> Demonstrations:
        """Leaf kinds: one segment per subtask call (macro pairs for child calls); flat: per-step labels."""
        if kind == "flat":
            return super().demonstrations(trajectories, kind)
        if trajectories.stacks is None:
            raise CHIRLError("taxi demonstrations on leaf models need the call stacks of the trajectories")
        names = self.mdp.actions
        items: list[tuple[Sequence[Any], Sequence[Any], Sequence[Sequence[str]]]] = [
            (st.tolist(), [names[int(a)] for a in ac], stacks)
            for st, ac, stacks in zip(
                trajectories.states, trajectories.actions, trajectories.stacks, strict=True
            )
        ]
        return Demonstrations.from_stacks(self.hierarchy, items, self.problems(kind))

    # -- evaluation
    def leaf_rewards(self, rewards: Mapping[Any, np.ndarray], kind: str) -> dict[str, np.ndarray]:
        """Learned rewards of ``kind`` as rewards on the leaf problems the planner uses.

        ``abstract`` and ``full`` pass through; a ``flat`` reward (over all flat states) becomes, on
        each leaf state of the abstract problem, the mean over the flat states of its abstract state
        that are active for the subtask (for an active leaf state) or terminal for it (for an exit).
        """
        table = self._rewards_by_label(rewards, kind)
        if kind != "flat":
            return table
        out = {}
        all_states = np.arange(self.mdp.n_states)
        for p in self.problems("abstract"):
            sol = p.solution
            proj = sol.projection
            ids = np.asarray(proj.project(all_states), dtype=np.int64)
            active = np.asarray(self.graph.subtask(sol.name).active, dtype=bool)
            r = table[p.context.label]

            def mean_over(mask: np.ndarray, ids: np.ndarray = ids, r: np.ndarray = r, size: int = proj.size):
                tot = np.bincount(ids[mask], weights=r[mask], minlength=size)
                return tot / np.maximum(np.bincount(ids[mask], minlength=size), 1)

            rows = _row_abstract_ids(sol)
            n = np.asarray(sol.states).shape[0]
            out[p.context.label] = np.concatenate([mean_over(active)[rows[:n]], mean_over(~active)[rows[n:]]])
        return out

    def plan(self, rewards: Mapping[Any, np.ndarray], kind: str = "abstract") -> Any:
        """Plan learned leaf rewards of ``kind`` into a :class:`chirl._planning.PlanResult`."""
        from chirl._planning import plan

        planned_kind = "full" if kind == "full" else "abstract"
        return plan(self.graph, self.problems(planned_kind), self.leaf_rewards(rewards, kind))

    def evaluate(
        self,
        rewards: Mapping[Context, np.ndarray] | Mapping[str, np.ndarray],
        kind: str = "abstract",
        *,
        episodes: int = 200,
        rng: int | np.random.Generator | None = 0,
    ) -> Evaluation:
        """Plan bottom-up with the learned rewards, execute by call and return, exact EVD on the flat task."""
        from chirl._planning import evaluate_policy
        from hmdp.execution import evaluate as exact_value

        res = self.plan(rewards, kind)
        ev = exact_value(self.graph, res.policy)
        values = np.nan_to_num(ev.values, nan=0.0)
        raw, rand, frac, norm, opt, val = _evd_fields(self.mdp, None, values=values)
        episodes = _check_count(episodes, "episodes", 0)
        if episodes == 0:
            return Evaluation(raw, rand, frac, norm, math.nan, math.nan, opt, val, 0, self.max_steps)
        rep = evaluate_policy(self.graph, res.policy, episodes=episodes, max_steps=self.max_steps, rng=rng)
        return Evaluation(
            raw, rand, frac, norm, rep.success_rate, rep.mean_return, opt, val, episodes, self.max_steps
        )


def _row_abstract_ids(sol: Any) -> np.ndarray:
    """Abstract id of each SMDP row of a subtask solution (active states, then exits)."""
    keys = getattr(sol, "exit_keys", None)
    if keys is None or callable(keys):
        keys = sol.exit_states
    exits = np.asarray(sol.projection.project(np.asarray(keys, dtype=np.int64)), dtype=np.int64)
    return np.concatenate([np.asarray(sol.states, dtype=np.int64), exits])


def _subtask_of(ctx: Context) -> str:
    """Return the bound subtask name of a Taxi-like context: the last component of its label."""
    return ctx.label.split("/")[-1]


# ---- registry ------------------------------------------------------------------------------------
TASKS: dict[str, type[IRLTask]] = {"goalnav": GoalNavTask, "jctnav": JctNavTask, "taxi": TaxiTask}


def make_task(name: str, **options: Any) -> IRLTask:
    """Build a task by name (``"taxi"``, ``"goalnav"``, ``"jctnav"``) with its keyword options."""
    cls = TASKS.get(name)
    if cls is None:
        raise CHIRLError(f"unknown task {name!r}; tasks: {', '.join(TASKS)}")
    return cls(**options)
