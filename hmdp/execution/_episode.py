"""What an executed episode records: per-step data and per-level call records."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from hmdp._errors import ModelError
from hmdp._space import State

__all__ = ["Call", "Decision", "Episode"]


@dataclass(frozen=True, eq=False)
class Decision:
    """One choice of a call frame: at ``state``, subtask ``Call.subtask`` chose ``child``.

    For a primitive child the child "returns" after its one step; for a macro child
    when the state becomes terminal for it or for any subtask above it (MAXQ).
    """

    step: int  # primitive step at which the choice was made: state == episode.states[step]
    state: State  # the full state at the choice
    abstract_state: State  # its projection onto the subtask's abstraction (the full state without one)
    child: str  # the chosen child: a primitive action name or a bound subtask name ("Nav(R)")
    is_macro: bool  # True when the child is a subtask (pushed), False for a primitive action
    end_step: int  # step at which the child returned: step + 1 for a primitive
    end_state: State  # the state where the child returned (the next state for a primitive)


@dataclass(frozen=True, eq=False)
class Call:
    """One call frame: a subtask's activation, from its call to its return.

    These are the per-level records the IRL layer reads as labelled demonstrations:
    each decision is an (abstract state, chosen child) pair in the context ``path``.
    """

    index: int  # position in Episode.calls (calls are numbered in the order they start)
    subtask: str  # bound subtask name
    path: tuple[str, ...]  # call stack from the root down to and including this subtask (its context)
    parent: int | None  # index of the calling frame in Episode.calls; None for the root
    start: int  # primitive step at which it was called
    end: int  # primitive step at which it returned (or the episode stopped)
    decisions: tuple[Decision, ...]  # its choices in order
    ended_by: str | None  # the subtask whose termination ended this call (itself or an ancestor);
    #                       None when the episode stopped first (truncation, env termination)

    @property
    def depth(self) -> int:
        """0 for the root, 1 for its children, ..."""
        return len(self.path) - 1

    @property
    def completed(self) -> bool:
        """True when the call returned because its own termination held."""
        return self.ended_by == self.subtask


@dataclass(frozen=True, eq=False)
class Episode:
    """One episode of call-and-return execution.

    ``states`` has one more entry than ``actions``: ``states[t]`` is the state in which
    ``actions[t]`` was taken under the call stack ``stacks[t]`` and paid ``rewards[t]``;
    ``states[-1]`` is where the episode stopped.
    """

    states: tuple[State, ...]  # [T + 1]
    actions: tuple[str, ...]  # [T] primitive action names
    rewards: np.ndarray  # [T] float64: rewards received
    stacks: tuple[tuple[str, ...], ...]  # [T] subtask names from the root to the caller of actions[t]
    call_ids: tuple[tuple[int, ...], ...]  # [T] indices into calls of the frames in stacks[t], root first
    calls: tuple[Call, ...]  # every call frame, in the order they started; calls[0] is the root
    terminated: bool  # the root returned (its termination or the MDP's terminal state), or the env terminated
    truncated: bool  # the gymnasium env truncated the episode

    def __post_init__(self) -> None:
        T = len(self.actions)
        lengths = (len(self.states) - 1, len(self.rewards), len(self.stacks), len(self.call_ids))
        if any(n != T for n in lengths):
            raise ModelError(f"inconsistent episode: {T} actions but lengths {lengths}")

    def __len__(self) -> int:
        return len(self.actions)

    @property
    def length(self) -> int:
        """Number of primitive steps T."""
        return len(self.actions)

    @property
    def state_indices(self) -> np.ndarray:
        """Indices of ``states``, int64 ``[T + 1]``."""
        return np.fromiter((s.index for s in self.states), dtype=np.int64, count=len(self.states))

    @property
    def total_reward(self) -> float:
        """Undiscounted sum of rewards."""
        return float(np.sum(self.rewards))

    def discounted_return(self, gamma: float) -> float:
        """``sum_t gamma^t rewards[t]``."""
        return float(np.sum(self.rewards * gamma ** np.arange(len(self.rewards))))

    def calls_of(self, subtask: str) -> tuple[Call, ...]:
        """Return the calls of one subtask (by bound name), in order."""
        return tuple(c for c in self.calls if c.subtask == subtask)

    def decisions(self) -> Iterator[tuple[Call, Decision]]:
        """Every decision of every frame, with its frame, in call order."""
        for c in self.calls:
            for d in c.decisions:
                yield c, d
