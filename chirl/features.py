"""State features for reward networks: a generic one-hot encoder over a factored state space.

A user's own domain does not have to start by writing a feature function: :class:`OneHotFeatures`
encodes any :class:`hmdp.FactoredSpace` the way the CHIRL paper's appendix encodes Taxi, one-hot
per state variable with one extra value, ``IGNORE``, for a variable that a subtask's state
abstraction drops (in Get the destination is ``IGNORE``: ``(x, y, pl, IGNORE)``). Every leaf of a
task graph then shares one feature layout, whatever it keeps, so modules along the context DAG
read the same columns.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from chirl._errors import ConfigError

__all__ = ["IGNORE", "OneHotFeatures"]

IGNORE = "IGNORE"  #: the feature value of a variable a leaf abstracts away (seed paper, appendix)


class OneHotFeatures:
    """One-hot per state variable, plus an ``IGNORE`` column per variable.

    Parameters
    ----------
    space : hmdp.FactoredSpace
        The state space.
    variables : sequence of str, optional
        The variables to encode, in order (default all of ``space``).

    Examples
    --------
    >>> from hmdp.domains import taxi
    >>> enc = OneHotFeatures(taxi.space(5, 4))
    >>> enc(np.array([17]), keep=["row", "col", "passenger"]).shape   # 6 + 6 + 6 + 5 columns
    (1, 23)
    """

    def __init__(self, space: object, variables: Sequence[str] | None = None) -> None:
        names = tuple(getattr(space, "names", ()))
        if not names:
            raise ConfigError(f"OneHotFeatures needs an hmdp.FactoredSpace; got {type(space).__name__}")
        chosen = names if variables is None else tuple(variables)
        unknown = [v for v in chosen if v not in names]
        if unknown:
            raise ConfigError(
                f"unknown state variable(s) {', '.join(unknown)}; variables: {', '.join(names)}"
            )
        self.space = space
        self.variables = chosen
        self._positions = [names.index(v) for v in chosen]
        self._sizes = [int(space.variable(v).size) for v in chosen]  # type: ignore[attr-defined]
        self.n_features = int(sum(self._sizes) + len(self._sizes))

    @property
    def names(self) -> tuple[str, ...]:
        """Column names: ``variable=value`` for each value, then ``variable=IGNORE``."""
        out: list[str] = []
        for v in self.variables:
            var = self.space.variable(v)  # type: ignore[attr-defined]
            out.extend(f"{v}={x}" for x in var.values)
            out.append(f"{v}={IGNORE}")
        return tuple(out)

    def __call__(self, states: np.ndarray, keep: Sequence[str] | None = None) -> np.ndarray:
        """Encode flat state indices.

        Parameters
        ----------
        states : int array, shape (n,)
            Flat state indices of the space.
        keep : sequence of str, optional
            The variables a leaf keeps (None: all); the others are set to ``IGNORE``.

        Returns
        -------
        float64 array, shape (n, n_features)
        """
        codes = self.space.decode(np.asarray(states, dtype=np.int64))  # type: ignore[attr-defined]
        if isinstance(keep, str):
            raise ConfigError(f"keep must be a sequence of variable names, not the string {keep!r}")
        kept = set(self.variables if keep is None else keep)
        unknown = kept - set(self.space.names)  # type: ignore[attr-defined]
        if unknown:
            raise ConfigError(f"keep names unknown state variable(s) {', '.join(sorted(map(str, unknown)))}")
        n = codes.shape[0]
        out = np.zeros((n, self.n_features))
        col = 0
        for v, j, size in zip(self.variables, self._positions, self._sizes, strict=True):
            if v in kept:
                out[np.arange(n), col + codes[:, j]] = 1.0
            else:
                out[:, col + size] = 1.0
            col += size + 1
        return out

    def __repr__(self) -> str:
        return f"OneHotFeatures({', '.join(self.variables)}; {self.n_features} columns)"
