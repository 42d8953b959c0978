"""Taxi as an IRL task (the CHIRL paper, section 4.3.3 and appendix): ten contexts, the MAXQ call paths.

The paper's rules (:func:`hmdp.domains.taxi.make` with ``rules="dietterich"``): -1 per action,
-10 for a pickup or putdown anywhere but the right place (the passenger stays where it is), +20
on delivery; moves as GoalNav's (``slip=0.2``: 0.8 / 0.1 / 0.1); the taxi, passenger and
destination drawn at random (gymnasium's start distribution).

Pipelines (leaf-problem kinds):

``"abstract"`` (CHIRL, HIRL)
    the MAXQ task graph Root -> Get, Put; Get -> pickup, Nav(t); Put -> dropoff, Nav(t); one leaf
    per call path, on the subtask's abstract states (Get: row, col, passenger; Put: row, col,
    destination; Nav: row, col). Our leaves count active states plus exits: Get 100 + 4 exits, Put
    100 + 4 exits, Nav 24 + 1, against the paper's 125, 100 and 25 (it counts Get's whole
    5 x 5 x 5 product, where 25 states, the passenger aboard, are Get's exits; and Nav's target
    cell, an exit). A subtask exit ends the call, and its learned reward is its value: the
    termination predicates are knowledge the task graph gives CHIRL and HIRL, and the
    ``constant-hierarchical`` null row shows what it achieves alone (Put ends only on a delivery).
``"full"`` (CHIRL without abstraction)
    the same leaves on full states (Nav 500, Get 412, Put 104 rows: the active states and exits).
``"flat"`` (MaxEnt, DeepMaxEntIRL)
    one reward on the flat 500-state MDP from whole demonstrations, the delivery states absorbing
    with learned rewards (:mod:`chirl.tasks._base`). The paper appends the context label to a flat
    learner's input; Taxi's label changes inside an episode, so a flat learner is given the label
    the state determines, the top-level subtask (Get while the passenger waits, Put once aboard),
    as two extra input columns, computed from the state at planning time. The Nav(t) level is
    not given: which landmark a Nav call heads for is the expert's choice, not a function of the
    state.

Features: the 4-tuple ``(row, col, passenger, destination)`` one-hot per variable with an extra
``IGNORE`` value for variables the leaf abstracts away, as the paper's appendix says
(:class:`chirl.features.OneHotFeatures`).

True leaf rewards (a state reward received in ``s``; the paper gives none): Nav(t): -1 on every
cell but the target, 0 at the target; Get: -1 while the passenger waits, 0 once aboard; Put: -1
while the passenger is aboard, +20 at the delivered exits and -10 at any other exit. Planned
through the task graph they give EVD 0.14 at slip 0.2 (0 without slip): Get's -1 is paid once
per macro call, so at one state in 100 a longer Nav call looks cheaper than the expert's. EVD is
measured on the flat task under its true state-action reward; normalised EVD divides by the sum
of |R*(s, a)| over available pairs.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from chirl._demos import Demonstrations
from chirl._errors import ConfigError
from chirl._hierarchy import Context, ContextHierarchy
from chirl._planning import optimal_policy
from chirl._problems import LeafProblem
from chirl.features import OneHotFeatures
from chirl.tasks._base import (
    MAX_STEPS,
    Evaluation,
    ExpertTrajectories,
    IRLTask,
    absorbing_model,
    check_count,
    rng_of,
)
from hmdp.execution import rollouts

__all__ = ["FLAT_LABELS", "TaxiTask"]

#: the context label a flat learner is given: the top-level subtask, a function of the state
FLAT_LABELS: tuple[str, ...] = ("Get", "Put")


class TaxiTask(IRLTask):
    """Taxi under the paper's rules (module docstring).

    Parameters
    ----------
    size : int
        Grid side (5: gymnasium's Taxi map).
    terminals : int
        Number of landmarks.
    slip : float
        Probability of a perpendicular move (0.2, the paper's).
    gamma : float
        Discount.
    rules : {"dietterich", "gymnasium"}
        The reward rules (the paper's by default).
    max_steps : int
        Step cap of an episode (200, as gymnasium).
    """

    name = "taxi"

    def __init__(
        self,
        size: int = 5,
        terminals: int = 4,
        *,
        slip: float = 0.2,
        gamma: float = 0.95,
        rules: str = "dietterich",
        max_steps: int = MAX_STEPS,
    ) -> None:
        super().__init__()
        from hmdp.domains import taxi
        from hmdp.solvers import HierarchyCache, solve_hierarchy

        self.domain = taxi.make(size=size, terminals=terminals, slip=slip, gamma=gamma, rules=rules)
        self.graph = self.domain.graph
        # every solve of the graph (the expert's, each evaluation's plan) shares its analysis and
        # models' structure: an evaluation per epoch re-solves it with the learned rewards
        self.hierarchy_cache = HierarchyCache()
        self.hierarchy = ContextHierarchy.from_taskgraph(self.graph)
        self.flat_hierarchy = ContextHierarchy({"task": ["taxi"]})
        self.max_steps = check_count(max_steps, "max_steps")
        self.solution = solve_hierarchy(self.graph, abstraction=True, cache=self.hierarchy_cache)
        self._solution_full: Any = None
        self.space = self.mdp.space
        self.encoder = OneHotFeatures(self.space)
        self.feature_names = self.encoder.names

    @property
    def mdp(self) -> Any:
        """The flat Taxi model (true state-action reward, deliveries terminal)."""
        return self.domain.mdp

    # -- leaf problems
    def flat_features(self) -> np.ndarray:
        """Return the flat learners' input: the variables one-hot, then the Get / Put label, (S, d + 2)."""
        states = np.arange(self.mdp.n_states)
        pas = self.space.decode(states)[:, self.space.position("passenger")]
        aboard = pas == self.space.variable("passenger").size - 1
        label = np.stack([~aboard, aboard], axis=1).astype(np.float64)
        return np.concatenate([self.encoder(states), label], axis=1)

    def _true_leaf_reward(self, problem: LeafProblem) -> np.ndarray:
        model = problem.model
        r = np.where(model.terminal, 0.0, -1.0)
        if problem.subtask == "Put":
            cols = self.space.decode(np.asarray(problem.representatives))
            pas, dst = cols[:, self.space.position("passenger")], cols[:, self.space.position("destination")]
            r = np.where(model.terminal, np.where(pas == dst, 20.0, -10.0), -1.0)
        return r

    def _build_problems(self, kind: str) -> list[LeafProblem]:
        from chirl._problems import taskgraph_problems

        if kind == "flat":
            ctx = self.flat_hierarchy.contexts[0]
            return [
                LeafProblem(
                    context=ctx,
                    model=absorbing_model(self.mdp),
                    features=np.ascontiguousarray(self.flat_features()),
                    actions=tuple(self.mdp.actions),
                    state_map=np.arange(self.mdp.n_states, dtype=np.int64),
                    initial=self.mdp.initial,
                )
            ]
        full = kind == "full"
        return taskgraph_problems(
            self.graph,
            (lambda sub, states: self.encoder(states))
            if full
            else (lambda sub, states: self.encoder(states, keep=tuple(sub.abstraction))),
            hierarchy=self.hierarchy,
            solution=self._full_solution() if full else self.solution,
            true_reward=self._true_leaf_reward,
        )

    def _full_solution(self) -> Any:
        from hmdp.solvers import solve_hierarchy

        if self._solution_full is None:
            self._solution_full = solve_hierarchy(self.graph, abstraction=False, cache=self.hierarchy_cache)
        return self._solution_full

    # -- expert
    def expert_trajectories(self, n: int, rng: int | np.random.Generator | None = 0) -> ExpertTrajectories:
        """``n`` episodes of the MAXQ solution executed by call and return from ``mdp.initial``."""
        from hmdp import ExecutionError
        from hmdp.execution import execute

        n = check_count(n, "n")
        gen = rng_of(rng)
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
        """Leaf kinds: one segment per subtask call (macro pairs for child calls); flat: whole episodes."""
        if kind == "flat":
            label = self.flat_hierarchy.contexts[0].label
            items: list[tuple[Sequence[Any], Sequence[Any], Sequence[Any]]] = [
                (s.tolist(), a.tolist(), (label,) * a.shape[0])
                for s, a in zip(trajectories.states, trajectories.actions, strict=True)
            ]
            return Demonstrations.from_arrays(self.flat_hierarchy, items, self.problems("flat"))
        if trajectories.stacks is None:
            raise ConfigError("taxi demonstrations on leaf models need the call stacks of the trajectories")
        names = self.mdp.actions
        stacked: list[tuple[Sequence[Any], Sequence[Any], Sequence[Sequence[str]]]] = [
            (s.tolist(), [names[int(x)] for x in a], stacks)
            for s, a, stacks in zip(
                trajectories.states, trajectories.actions, trajectories.stacks, strict=True
            )
        ]
        return Demonstrations.from_stacks(self.hierarchy, stacked, self.problems(kind))

    # -- evaluation
    def plan(self, rewards: Mapping[Any, np.ndarray], kind: str = "abstract") -> Any:
        """Plan learned leaf rewards (``abstract`` or ``full``) into a :class:`chirl._planning.PlanResult`."""
        from chirl._planning import plan

        if kind == "flat":
            raise ConfigError(
                "taxi: flat rewards are planned on the flat MDP (flat_policy), not the task graph"
            )
        return plan(
            self.graph, self.problems(kind), self.rewards_by_label(rewards, kind), cache=self.hierarchy_cache
        )

    def flat_policy(self, rewards: Mapping[Any, np.ndarray]) -> np.ndarray:
        """Return the flat learners' policy: optimal for the learned flat reward, ties split, (S, A)."""
        table = self.rewards_by_label(rewards, "flat")
        (p,) = self.problems("flat")
        return optimal_policy(p.model, table[p.context.label])

    def evaluate(
        self,
        rewards: Mapping[Context, np.ndarray] | Mapping[str, np.ndarray],
        kind: str = "abstract",
        *,
        episodes: int = 200,
        rng: int | np.random.Generator | None = 0,
    ) -> Evaluation:
        """Hierarchical kinds: plan bottom-up, execute by call and return; flat: plan on the flat MDP.

        EVD is exact on the flat task under its true reward; the success rate counts deliveries
        within the step cap over ``episodes`` episodes from ``mdp.initial``.
        """
        if kind == "flat":
            return self.score_flat(self.flat_policy(rewards), episodes=episodes, rng=rng)
        from chirl._planning import evaluate_policy
        from chirl.metrics import evd
        from hmdp.execution import evaluate as exact_value

        res = self.plan(rewards, kind)
        values = np.nan_to_num(exact_value(self.graph, res.policy).values, nan=0.0)
        e = evd(self.mdp, values=values)
        episodes = check_count(episodes, "episodes", 0)
        if episodes == 0:
            return self._evaluation(e, math.nan, math.nan, 0)
        rep = evaluate_policy(self.graph, res.policy, episodes=episodes, max_steps=self.max_steps, rng=rng)
        return self._evaluation(e, rep.success_rate, rep.mean_return, episodes)

    def evaluate_random(
        self, *, episodes: int = 200, rng: int | np.random.Generator | None = 0
    ) -> Evaluation:
        """Score the uniform random policy over the six primitive actions on the flat task."""
        from chirl.metrics import random_policy

        return self.score_flat(random_policy(self.mdp), episodes=episodes, rng=rng)

    def score_flat(
        self, policy: np.ndarray, *, episodes: int = 200, rng: int | np.random.Generator | None = 0
    ) -> Evaluation:
        """Score a flat policy (S, A): exact EVD, and deliveries of episodes from ``mdp.initial``."""
        from chirl.metrics import evd

        e = evd(self.mdp, policy=policy)
        episodes = check_count(episodes, "episodes", 0)
        if episodes == 0:
            return self._evaluation(e, math.nan, math.nan, 0)
        gen = rng_of(rng)
        starts = gen.choice(self.mdp.n_states, size=episodes, p=self.mdp.initial)
        ro = rollouts(self.mdp, policy, starts, rng=gen, max_steps=self.max_steps)
        R = np.asarray(self.mdp.rewards)
        rets = np.array([R[s[:-1], a].sum() for s, a in zip(ro.states, ro.actions, strict=True)])
        return self._evaluation(e, float(np.mean(ro.ended)), float(rets.mean()), episodes)

    def _evaluation(self, e: Any, success: float, mean_return: float, episodes: int) -> Evaluation:
        return Evaluation(
            e.raw,
            e.random,
            e.fraction,
            e.normalized,
            success,
            mean_return,
            e.optimal_value,
            e.policy_value,
            episodes,
            self.max_steps,
        )
