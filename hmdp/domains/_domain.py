"""The :class:`Domain` bundle every domain builder returns."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hmdp._errors import ModelError
from hmdp._mdp import TabularMDP

__all__ = ["Domain"]


@dataclass(frozen=True, eq=False)
class Domain:
    """A benchmark domain: its flat model, its task graph and its state features.

    Built by the ``make`` function of a domain module (:func:`hmdp.domains.taxi.make`,
    :func:`hmdp.domains.goalnav.make`); not meant to be constructed by hand.

    Attributes
    ----------
    name : str
        Domain name, e.g. ``"taxi"`` or ``"goalnav"``.
    mdp : TabularMDP
        The flat model.
    graph : TaskGraph or None
        The MAXQ task graph over ``mdp`` where the domain has one (``None`` until built).
    features : float64 array, shape (S, d)
        One row of state features per state, columns named by ``feature_names``.
    feature_names : tuple of str, length d
    landmarks : mapping of str to (row, col)
        Named cells of a grid domain (Taxi's R, G, Y, B, ...), in landmark order.
    state_reward : float64 array, shape (S,), or None
        The true state reward ``R(s)``, received in ``s``, where the domain defines one
        (GoalNav: +5 in the goal cell of the state's destination). ``None`` when the
        reward is only defined per state-action pair (Taxi: ``mdp.rewards``).
    params : mapping of str to Any
        The arguments the domain was built with (``size``, ``terminals``, ``slip``, ...).
    """

    name: str
    mdp: TabularMDP
    features: np.ndarray  # [S, d] float64
    feature_names: tuple[str, ...]  # [d]
    graph: Any = None  # hmdp.taskgraph.TaskGraph | None
    landmarks: Mapping[str, tuple[int, int]] = field(default_factory=dict)
    state_reward: np.ndarray | None = None  # [S] float64
    params: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        S = self.mdp.n_states
        if self.features.shape[:1] != (S,) or self.features.ndim != 2:
            raise ModelError(
                f"domain {self.name!r}: features must have shape ({S}, d); got {self.features.shape}"
            )
        if len(self.feature_names) != self.features.shape[1]:
            raise ModelError(
                f"domain {self.name!r}: {len(self.feature_names)} feature names for "
                f"{self.features.shape[1]} feature columns"
            )
        if self.state_reward is not None and self.state_reward.shape != (S,):
            raise ModelError(
                f"domain {self.name!r}: state_reward must have shape ({S},); got {self.state_reward.shape}"
            )

    @property
    def space(self) -> Any:
        """The model's :class:`~hmdp.FactoredSpace` (shortcut for ``domain.mdp.space``)."""
        return self.mdp.space

    def __repr__(self) -> str:
        extra = ", ".join(f"{k}={v!r}" for k, v in self.params.items())
        return f"Domain({self.name!r}, {extra}, n_states={self.mdp.n_states}, n_actions={self.mdp.n_actions})"
