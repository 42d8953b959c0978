"""What every IRL task shares: results, the learner's absorbing model, policies of learned rewards.

Three rules keep an experiment measuring the learner rather than the task (docs/chirl.md,
section 7):

1. Contexts that differ in the true reward share one model: the dynamics and the episode ends
   never tell the learner which context it is in.
2. An episode end is an *absorbing state* in the model a learner plans on: it loops on itself
   under every action, collecting its own learned reward each step (Kostrikov et al. 2019,
   "Discriminator-Actor-Critic", section 4.2). Then a constant reward ``c`` gives every state the
   same soft value ``(c + log A) / (1 - gamma)``, every action the same Q, and so the uniform
   policy: a reward that learns nothing cannot favour ending early or late (the absorbing-state
   bias), and scores exactly the random policy's EVD (tested per domain and per pipeline).
3. The policy of a learned reward is its optimal policy with ties split evenly
   (:func:`optimal_policy`), so a constant reward plans into the uniform policy, not into
   "always the first action".

Subtask exits of a MAXQ task graph are the exception to rule 2: a call returns there, which is
knowledge the task graph gives CHIRL and HIRL; the ``constant-hierarchical`` null row shows what
that knowledge alone achieves.
"""

from __future__ import annotations

import abc
import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import scipy.sparse as sp

from chirl._checks import check_count, rng_of
from chirl._demos import Demonstrations
from chirl._errors import ConfigError
from chirl._hierarchy import Context, ContextHierarchy
from chirl._planning import TIE_TOLERANCE, optimal_policy
from chirl._problems import LeafProblem
from hmdp import SMDP, TabularMDP
from hmdp.execution import rollouts

__all__ = [
    "CONSTANTS",
    "KINDS",
    "MAX_STEPS",
    "TIE_TOLERANCE",
    "Evaluation",
    "ExpertTrajectories",
    "IRLTask",
    "SharedModelTask",
    "absorbing_model",
    "check_count",
    "optimal_policy",
    "rng_of",
]

#: the constant rewards a ``constant-*`` null row tries (the best EVD is reported)
CONSTANTS: tuple[float, ...] = (-1.0, 0.0, 1.0)


@dataclass(frozen=True)
class Evaluation:
    """A learned policy measured on the task (see :meth:`chirl.tasks.IRLTask.evaluate`)."""

    evd: float  # sum_s nu0(s) [V*(s) - V^pi(s)] under the true reward, task reward units (exact)
    evd_random: float  # the same for the uniform random policy over primitive actions
    evd_fraction: float  # evd / evd_random (scale-free)
    evd_normalized: float  # evd / sum |R*| (states for a state reward, available pairs for (s, a))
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


def absorbing_model(mdp: TabularMDP, terminal: np.ndarray | None = None) -> SMDP:
    """Build the model a learner plans on: ``mdp``'s dynamics, each episode end an absorbing state.

    Parameters
    ----------
    mdp : TabularMDP
        Flat dynamics; its rewards are ignored (the learner supplies a state reward).
    terminal : bool array, shape (S,), optional
        The episode ends (default ``mdp.terminal``).

    Returns
    -------
    SMDP
        ``W(s, a, s') = gamma T(s, a, s')`` on the other states; an absorbing state has
        ``W(s, a, s) = gamma`` for every action and is *not* terminal, so its value is
        ``(R(s) + log A) / (1 - gamma)`` under soft value iteration: it holds a learned reward
        of its own, paid every step after the episode ends. No state is terminal.
    """
    S, A = mdp.n_states, mdp.n_actions
    term = np.asarray(mdp.terminal if terminal is None else terminal, dtype=bool)
    if term.shape != (S,):
        raise ConfigError(f"terminal must have shape ({S},); got {term.shape}")
    avail = np.asarray(mdp.available, dtype=bool).copy()
    avail[term] = True
    keep = np.repeat(~term, A).astype(np.float64)  # [S*A] rows that keep the model's dynamics
    W = sp.diags(keep) @ (mdp.transitions * mdp.gamma)
    rows = np.flatnonzero(keep == 0)
    loops = sp.csr_matrix(
        (np.full(rows.size, mdp.gamma), (rows, rows // A)), shape=(S * A, S), dtype=np.float64
    )
    nt = ~term
    if (nt & ~avail.any(axis=1)).any():
        s = int(np.flatnonzero(nt & ~avail.any(axis=1))[0])
        raise ConfigError(f"state {s} is neither an episode end nor has an available action")
    return SMDP.from_arrays(sp.csr_matrix(W + loops), np.zeros((S, A)), available=avail)


# ---- the task interface ----------------------------------------------------------------------
KINDS: tuple[str, ...] = ("abstract", "full", "flat")
MAX_STEPS = 200  # gymnasium's Taxi step cap, used for every task


class IRLTask(abc.ABC):
    """A benchmark domain as the IRL learners see it.

    Attributes
    ----------
    name : str
        ``"taxi"``, ``"goalnav"`` or ``"jctnav"``.
    domain : hmdp.domains.Domain
        The underlying hmdp domain.
    hierarchy : ContextHierarchy
        The contexts of the hierarchical learners (CHIRL, HIRL).
    max_steps : int
        Step cap of an episode (200, as gymnasium's Taxi).
    hyperparameters : dict
        The paper's ``lr``, ``l1``, ``l2`` and ``epochs`` for the benchmark (its appendix table).
    """

    name: str
    domain: Any
    hierarchy: ContextHierarchy
    max_steps: int = MAX_STEPS
    hyperparameters: ClassVar[dict[str, float]] = {"lr": 1e-2, "l1": 1e-3, "l2": 0.8, "epochs": 500}

    def __init__(self) -> None:
        self._problems: dict[str, list[LeafProblem]] = {}

    @property
    @abc.abstractmethod
    def mdp(self) -> TabularMDP:
        """The task the policies are scored on (episode ends terminal, the true reward)."""

    def problems(self, kind: str = "abstract") -> list[LeafProblem]:
        """Leaf problems of one kind (cached).

        Parameters
        ----------
        kind : {"abstract", "full", "flat"}
            ``abstract``: CHIRL's and HIRL's leaves (subtask abstract states); ``full``: the same
            leaves on full states (CHIRL without abstraction); ``flat``: the flat learners'.
        """
        if kind not in KINDS:
            raise ConfigError(f"unknown kind of leaf problems {kind!r}; kinds: {', '.join(KINDS)}")
        if kind not in self._problems:
            self._problems[kind] = self._build_problems(kind)
        return self._problems[kind]

    def hierarchy_of(self, kind: str) -> ContextHierarchy:
        """Return the context hierarchy that keys the leaf problems of ``kind`` (``flat_hierarchy``)."""
        return getattr(self, "flat_hierarchy", self.hierarchy) if kind == "flat" else self.hierarchy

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
        return Demonstrations.from_arrays(self.hierarchy_of(kind), items, probs)

    def true_rewards(self, kind: str = "abstract") -> dict[str, np.ndarray]:
        """Return the true state reward of each context on its leaf states, by context label."""
        return {
            p.context.label: np.asarray(p.true_reward)
            for p in self.problems(kind)
            if p.true_reward is not None
        }

    def constant_rewards(self, kind: str, value: float) -> dict[str, np.ndarray]:
        """Return a constant reward ``value`` on every leaf state of every context of ``kind``."""
        return {p.context.label: np.full(p.n_states, float(value)) for p in self.problems(kind)}

    @abc.abstractmethod
    def evaluate(
        self,
        rewards: Mapping[Context, np.ndarray] | Mapping[str, np.ndarray],
        kind: str = "abstract",
        *,
        episodes: int = 200,
        rng: int | np.random.Generator | None = 0,
    ) -> Evaluation:
        """Plan learned rewards (on the leaf problems of ``kind``) and score the policy on the task.

        Parameters
        ----------
        rewards : mapping context (or label) -> float array (S_kappa,)
            Learned leaf rewards, e.g. :meth:`chirl.CHIRL.rewards`.
        kind : {"abstract", "full", "flat"}
            The kind of leaf problems the rewards live on.
        episodes : int
            Episodes executed for the success rate.
        rng : int or Generator
            Seeds the episodes.
        """

    @abc.abstractmethod
    def evaluate_random(
        self, *, episodes: int = 200, rng: int | np.random.Generator | None = 0
    ) -> Evaluation:
        """Score the uniform random policy over primitive actions on the task (the ``random`` null row)."""

    def evaluate_expert(
        self, *, episodes: int = 200, rng: int | np.random.Generator | None = 0
    ) -> Evaluation:
        """:meth:`evaluate` with the true leaf rewards (a sanity check: EVD about 0, success about 1)."""
        return self.evaluate(self.true_rewards("abstract"), "abstract", episodes=episodes, rng=rng)

    def rewards_by_label(
        self, rewards: Mapping[Context, np.ndarray] | Mapping[str, np.ndarray], kind: str
    ) -> dict[str, np.ndarray]:
        """Validate learned rewards against the leaf problems of ``kind``; keyed by context label."""
        probs = {p.context.label: p for p in self.problems(kind)}
        hier = self.hierarchy_of(kind)
        out: dict[str, np.ndarray] = {}
        for key, r in rewards.items():
            label = hier.context(key).label
            p = probs.get(label)
            if p is None:
                raise ConfigError(f"{self.name}: no {kind} leaf problem for context {label!r}")
            arr = np.asarray(r, dtype=np.float64)
            if arr.shape != (p.n_states,):
                raise ConfigError(
                    f"{self.name}: reward of context {label!r} must have shape ({p.n_states},) on the {kind} "
                    f"leaf; got {arr.shape}"
                )
            out[label] = arr
        missing = [lab for lab in probs if lab not in out]
        if missing:
            raise ConfigError(f"{self.name}: no learned reward for context(s) {', '.join(missing)}")
        return out

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.domain!r}, {self.hierarchy.n_contexts} contexts)"


class SharedModelTask(IRLTask):
    """A task whose contexts share one flat model and differ only in the true state reward.

    GoalNav and JctNav: the contexts are given at the start of an episode (the destination, the
    rule and intention) and fixed through it. Every kind of leaf problem is the shared model as
    an :func:`absorbing_model`, one per context; the flat learners (MaxEnt, DeepMaxEntIRL) read the
    context as input columns appended to the features (their reward models do that), CHIRL and
    HIRL through their context modules. A context's label is known at planning time because it is
    the instruction of the episode. Scores: the mean over contexts of the exact EVD from the
    context's own start distribution, and the success rate of episodes (contexts in turn) that end
    in one of the context's success states within the step cap.

    Subclasses set ``_model`` (TabularMDP: the dynamics, episode ends terminal), ``_features``
    (S, d), ``_contexts`` (hierarchy contexts in order), ``_reward`` (K, S) true state rewards,
    ``_initial`` (K, S) and ``_success`` (K, S) bool, and implement :meth:`_expert_policies`.
    """

    _model: TabularMDP
    _features: np.ndarray
    _contexts: list[Context]
    _reward: np.ndarray
    _initial: np.ndarray
    _success: np.ndarray

    @property
    def mdp(self) -> TabularMDP:
        """The shared model (episode ends terminal)."""
        return self._model

    def _build_problems(self, kind: str) -> list[LeafProblem]:
        other = next((self._problems[k] for k in KINDS if k in self._problems), None)
        if other is not None:  # every kind is the same list here
            return other
        model = absorbing_model(self._model)
        feats = np.ascontiguousarray(self._features, dtype=np.float64)
        ident = np.arange(self._model.n_states, dtype=np.int64)
        # the true reward in the absorbing parametrisation: an end's reward is paid every step
        # after it, so (1 - gamma) R*(s) there gives it the task's value R*(s)
        end = self._model.terminal
        true = np.where(end[None, :], (1.0 - self._model.gamma) * self._reward, self._reward)
        return [
            LeafProblem(
                context=ctx,
                model=model,
                features=feats,
                actions=tuple(self._model.actions),
                state_map=ident,
                true_reward=true[k],
                initial=self._initial[k],
            )
            for k, ctx in enumerate(self._contexts)
        ]

    @abc.abstractmethod
    def _expert_policies(self) -> np.ndarray:
        """Deterministic expert policy of each context, int array (K, S)."""

    def expert_trajectories(self, n: int, rng: int | np.random.Generator | None = 0) -> ExpertTrajectories:
        """``n`` expert episodes, the contexts in turn, each from its context's start distribution."""
        n = check_count(n, "n")
        gen = rng_of(rng)
        which = np.arange(n, dtype=np.int64) % len(self._contexts)
        starts = np.array([gen.choice(self._model.n_states, p=self._initial[k]) for k in which])
        ro = rollouts(self._model, self._expert_policies(), starts, which, gen, max_steps=self.max_steps)
        labels = tuple(
            (self._contexts[int(k)].label,) * a.shape[0] for k, a in zip(which, ro.actions, strict=True)
        )
        reached = np.array([bool(self._success[k, s[-1]]) for k, s in zip(which, ro.states, strict=True)])
        return ExpertTrajectories(ro.states, ro.actions, labels, None, reached)

    def policies(
        self, rewards: Mapping[Context, np.ndarray] | Mapping[str, np.ndarray], kind: str = "abstract"
    ) -> np.ndarray:
        """Return the policy of each context's learned reward (ties split evenly), float array (K, S, A)."""
        table = self.rewards_by_label(rewards, kind)
        return np.stack([optimal_policy(p.model, table[p.context.label]) for p in self.problems(kind)])

    def evaluate(
        self,
        rewards: Mapping[Context, np.ndarray] | Mapping[str, np.ndarray],
        kind: str = "abstract",
        *,
        episodes: int = 200,
        rng: int | np.random.Generator | None = 0,
    ) -> Evaluation:
        """Mean exact EVD over the contexts (each from its start) and the success rate of episodes."""
        return self.score(self.policies(rewards, kind), episodes=episodes, rng=rng)

    def evaluate_random(
        self, *, episodes: int = 200, rng: int | np.random.Generator | None = 0
    ) -> Evaluation:
        """Score the uniform random policy over primitive actions."""
        from chirl.metrics import random_policy

        pi = random_policy(self._model)
        return self.score(np.broadcast_to(pi, (len(self._contexts), *pi.shape)), episodes=episodes, rng=rng)

    def score(
        self, policies: np.ndarray, *, episodes: int = 200, rng: int | np.random.Generator | None = 0
    ) -> Evaluation:
        """Score per-context flat policies (K, S, A) on the shared model.

        EVD of context ``k``: ``nu_k (V*_k - V^pi_k)`` under its true state reward (a terminal state's
        value its reward), exact; the reported EVDs are means over the contexts.
        """
        from chirl.metrics import evd

        K = len(self._contexts)
        pols = np.asarray(policies, dtype=np.float64)
        if pols.shape != (K, self._model.n_states, self._model.n_actions):
            raise ConfigError(f"policies must have shape {(K, *self._model.rewards.shape)}; got {pols.shape}")
        fields = np.array(
            [
                [
                    (e := evd(self._model, self._reward[k], policy=pols[k], initial=self._initial[k])).raw,
                    e.random,
                    e.normalized,
                    e.optimal_value,
                    e.policy_value,
                ]
                for k in range(K)
            ]
        )
        raw, rand, norm, opt, val = fields.mean(axis=0)
        frac = float(raw / rand) if rand > 0 else math.nan
        episodes = check_count(episodes, "episodes", 0)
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
        gen = rng_of(rng)
        which = np.arange(episodes, dtype=np.int64) % K
        starts = np.array([gen.choice(self._model.n_states, p=self._initial[k]) for k in which])
        ro = rollouts(self._model, pols, starts, which, gen, max_steps=self.max_steps)
        ok = np.array([bool(self._success[k, s[-1]]) for k, s in zip(which, ro.states, strict=True)])
        rets = np.array([float(self._reward[k][s].sum()) for k, s in zip(which, ro.states, strict=True)])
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
