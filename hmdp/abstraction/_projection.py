"""Projections of a factored space onto a subset of its variables (max-node irrelevance)."""

from __future__ import annotations

from collections.abc import Hashable, Sequence

import numpy as np

from hmdp._errors import ModelTypeError, SpaceError
from hmdp._space import FactoredSpace, State

__all__ = ["Projection"]


class Projection:
    """Keep some variables of a :class:`~hmdp.FactoredSpace`, drop the others.

    The abstract space is the product of the kept variables' domains, in the order
    they have in the full space; its index is mixed radix, last kept variable fastest.

    Parameters
    ----------
    space : FactoredSpace
        The full space.
    keep : sequence of str, optional
        Names of the kept variables; all of them when omitted.

    Examples
    --------
    >>> from hmdp import FactoredSpace
    >>> space = FactoredSpace([("row", 5), ("col", 5), ("passenger", 5), ("destination", 4)])
    >>> nav = Projection(space, ["row", "col"])
    >>> nav.size, nav.dropped
    (25, ('passenger', 'destination'))
    >>> int(nav.project(np.array([17]))[0])  # state 17 is row 0, col 0
    0
    """

    def __init__(self, space: FactoredSpace, keep: Sequence[str] | None = None) -> None:
        if not isinstance(space, FactoredSpace):
            raise ModelTypeError(f"space must be a FactoredSpace; got {type(space).__name__}")
        if keep is None:
            kept = space.names
        else:
            if isinstance(keep, str):
                raise ModelTypeError(f"keep must be a sequence of variable names; got the string {keep!r}")
            names = list(keep)
            unknown = [n for n in names if n not in space.names]
            if unknown:
                raise SpaceError(
                    f"unknown variable(s) {', '.join(map(repr, unknown))}; known: {', '.join(space.names)}"
                )
            dupes = sorted({n for n in names if names.count(n) > 1})
            if dupes:
                raise SpaceError(f"variable(s) kept twice: {', '.join(dupes)}")
            kept = tuple(n for n in space.names if n in names)
        self.full: FactoredSpace = space
        self.kept: tuple[str, ...] = tuple(kept)
        self.dropped: tuple[str, ...] = tuple(n for n in space.names if n not in kept)
        self.positions: tuple[int, ...] = tuple(space.position(n) for n in self.kept)
        if self.kept:
            self.space: FactoredSpace = FactoredSpace([(n, space.variable(n).values) for n in self.kept])
            self.radix: np.ndarray = self.space.radix  # [k] abstract radix of each kept variable
        else:  # nothing kept: a single abstract state
            self.space = FactoredSpace([("any", 1)])
            self.radix = np.zeros(0, dtype=np.int64)
        self.size: int = int(np.prod([space.shape[p] for p in self.positions], dtype=np.int64))
        # runs of consecutive kept positions: (first, last, abstract radix of the last)
        runs: list[tuple[int, int, int]] = []
        for i, p in enumerate(self.positions):
            if runs and runs[-1][1] == p - 1:
                runs[-1] = (runs[-1][0], p, int(self.radix[i]))
            else:
                runs.append((p, p, int(self.radix[i])))
        self._runs: tuple[tuple[int, int, int], ...] = tuple(runs)

    def _run_size(self, first: int, last: int) -> int:
        return int(np.prod(self.full.shape[first : last + 1], dtype=np.int64))

    @property
    def is_identity(self) -> bool:
        """True when every variable is kept (the abstract index is the full index)."""
        return not self.dropped

    def project(self, indices: np.ndarray | Sequence[int] | None = None) -> np.ndarray:
        """Abstract indices of full states.

        Parameters
        ----------
        indices : int array, shape (n,), optional
            Full state indices; all states when omitted.

        Returns
        -------
        int64 array, shape (n,)
        """
        if self.is_identity:
            if indices is None:
                return np.arange(self.full.size, dtype=np.int64)
            return np.asarray(indices, dtype=np.int64)
        idx = np.arange(self.full.size, dtype=np.int64) if indices is None else np.asarray(indices, np.int64)
        out: np.ndarray | None = None
        for first, last, r in self._runs:
            # a run of consecutive kept variables is one mixed-radix digit block: one division
            part = idx // self.full.radix[last]
            if first > 0:
                part = part % self._run_size(first, last)
            if r != 1:
                part = part * r
            out = part if out is None else out + part
        return np.zeros(idx.shape, dtype=np.int64) if out is None else out

    def project_state(self, state: State | Sequence[Hashable] | int) -> State:
        """Return the abstract :class:`~hmdp.State` of one full state (State, tuple of values or index)."""
        if isinstance(state, (int, np.integer)) and not isinstance(state, bool):
            full = self.full.state(int(state))
        elif isinstance(state, State):
            full = state
        else:
            full = self.full.state(self.full.index(state))  # type: ignore[arg-type]  # tuple of values
        if not self.kept:
            return self.space.state(0)
        return self.space.make(*(full[p] for p in self.positions))

    def __repr__(self) -> str:
        return f"Projection(keep={list(self.kept)!r}, size={self.size})"
