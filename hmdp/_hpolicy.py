"""The :class:`HierarchicalPolicy` interface: what the subtask on top of a call stack chooses.

A hierarchical policy maps a call stack (the subtask names from the root to the
caller, e.g. ``("Root", "Get")``) and a full flat state to the caller's chosen child
(a primitive action name or a subtask name). The MAXQ solution of
:func:`hmdp.solvers.solve_hierarchy` looks only at the caller (and at the calling
context where a caller's termination can interrupt the child); a policy learned by
CHIRL may depend on the whole context path (``Nav(R)`` under ``Get`` or under ``Put``).
"""

from __future__ import annotations

import abc
import itertools
from collections.abc import Hashable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from hmdp._errors import ExecutionError

if TYPE_CHECKING:
    from hmdp._space import State
    from hmdp.taskgraph._graph import TaskGraph

__all__ = ["HierarchicalPolicy", "StateLike"]

StateLike = "State | Sequence[Hashable] | int | np.integer"


class HierarchicalPolicy(abc.ABC):
    """Base class of hierarchical policies over a :class:`~hmdp.taskgraph.TaskGraph`.

    Subclasses implement :meth:`act` (deterministic policies) or :meth:`probabilities`
    (stochastic ones, setting ``deterministic = False``); :meth:`choices` has a loop
    fallback and is worth overriding with a vectorized version.
    """

    #: True when :meth:`act` is a function of (stack, state); False for stochastic policies
    deterministic: bool = True

    def __init__(self, graph: TaskGraph) -> None:
        self.graph = graph

    def _state_index(self, state: Any) -> int:
        return self.graph.mdp.state_index(state)

    def _check_stack(self, stack: Sequence[str]) -> tuple[str, ...]:
        st = tuple(stack)
        if not st:
            raise ExecutionError("the call stack is empty: it must hold at least the root subtask")
        if st[0] != self.graph.root.name:
            raise ExecutionError(
                f"the call stack must start at the root {self.graph.root.name!r}; got {st!r}"
            )
        for parent, child in itertools.pairwise(st):
            if child not in self.graph.subtask(parent).subtask_children:
                raise ExecutionError(f"call stack {st!r}: {child!r} is not a child subtask of {parent!r}")
        return st

    @abc.abstractmethod
    def act(self, stack: Sequence[str], state: State | Sequence[Hashable] | int) -> str:
        """Return the child (primitive action or subtask name) the caller ``stack[-1]`` picks at ``state``."""

    def probabilities(
        self, stack: Sequence[str], state: State | Sequence[Hashable] | int
    ) -> Mapping[str, float]:
        """Return the caller's distribution over its children at ``state`` (deterministic: one child)."""
        return {self.act(stack, state): 1.0}

    def choices(self, stack: Sequence[str], states: np.ndarray) -> np.ndarray:
        """Chosen child columns for many full states at once (deterministic policies).

        Parameters
        ----------
        stack : tuple of str
            Root first, ending with the caller.
        states : int array, shape (n,)
            Full flat state indices, each active for the caller.

        Returns
        -------
        int64 array, shape (n,)
            Position of the chosen child in ``graph[stack[-1]].children``.
        """
        kids = self.graph.subtask(tuple(stack)[-1]).children
        col = {k: i for i, k in enumerate(kids)}
        return np.asarray([col[self.act(stack, int(s))] for s in np.asarray(states)], dtype=np.int64)
