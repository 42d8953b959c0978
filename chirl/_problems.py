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

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from hmdp import SMDP, TabularMDP
from chirl._errors import ContextError
from chirl._hierarchy import Context, ContextHierarchy

__all__ = ["LeafProblem", "flat_problems", "problems_by_context"]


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

    def __post_init__(self) -> None:
        S = self.model.n_states
        if not isinstance(self.model, SMDP):
            raise TypeError(f"LeafProblem.model must be an hmdp.SMDP; got {type(self.model).__name__}")
        if self.features.ndim != 2 or self.features.shape[0] != S:
            raise ValueError(
                f"context {self.context.label!r}: features must have shape ({S}, d); got {self.features.shape}"
            )
        if len(self.actions) != self.model.n_actions:
            raise ValueError(
                f"context {self.context.label!r}: {len(self.actions)} action names for "
                f"{self.model.n_actions} actions"
            )
        if self.state_map is not None:
            sm = self.state_map
            if sm.ndim != 1 or (sm.size and (sm.max() >= S or sm.min() < -1)):
                raise ValueError(f"context {self.context.label!r}: state_map must map into [-1, {S})")
        for name, arr in (("true_reward", self.true_reward), ("initial", self.initial)):
            if arr is not None and arr.shape != (S,):
                raise ValueError(f"context {self.context.label!r}: {name} must have shape ({S},); got {arr.shape}")

    @property
    def n_states(self) -> int:
        """Number of leaf states."""
        return self.model.n_states

    @property
    def n_actions(self) -> int:
        """Number of leaf actions."""
        return self.model.n_actions

    def action_index(self, action: str | int) -> int:
        """Index of a leaf action given by name or index; raises ``KeyError`` when unknown."""
        if isinstance(action, (int, np.integer)) and not isinstance(action, bool):
            if 0 <= int(action) < len(self.actions):
                return int(action)
            raise KeyError(action)
        return self.actions.index(action)  # ValueError when unknown

    def start_distribution(self) -> np.ndarray:
        """``initial``, or uniform over the non-terminal leaf states."""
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
            raise TypeError(f"expected LeafProblem; got {type(p).__name__}")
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
    """
    base = mdp.to_smdp()
    feats = np.ascontiguousarray(features, dtype=np.float64)
    ident = np.arange(mdp.n_states, dtype=np.int64)
    out = []

    def lookup(table: Mapping[Context | str, np.ndarray] | None, ctx: Context) -> np.ndarray | None:
        if table is None:
            return None
        for key, val in table.items():
            if hierarchy.context(key) == ctx:
                return np.asarray(val)
        return None

    for c in contexts if contexts is not None else hierarchy.contexts:
        ctx = hierarchy.context(c)
        term = lookup(terminal, ctx)
        model = base
        if term is not None:
            mask = base.terminal | np.asarray(term, dtype=bool)
            model = SMDP.from_arrays(
                base.weight_matrix(), base.rewards, terminal=mask, available=base.available
            )
        tr = lookup(true_rewards, ctx)
        ini = lookup(initial, ctx)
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
