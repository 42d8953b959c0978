"""Caller-owned memory for a sequence of soft solves on one model (IRL epochs).

An IRL learner solves the same model again and again with rewards that change a little each
epoch. :class:`SolverCache` carries two things from one solve to the next:

- whether the last ``method="auto"`` solve needed Newton steps after its value-iteration
  sweeps (then the next one skips the sweeps);
- the most recent factorization of ``I - P_pi`` (from the soft solve's last Newton step or
  from the occupancy solve that followed it), which the next auto solve uses as the Jacobian
  of chord steps (one triangular solve instead of a factorization per step), and on which,
  when sparse, an exact occupancy solve refines (a few triangular solves) before it factors
  afresh.

The cache changes the cost of a solve, never its guarantee: every solve still stops on the
two-sided bound, which holds from any start. It is owned by the caller (one per model and
sequence of solves), so a solve without one is a pure function of its arguments, and a
learner that saves :meth:`SolverCache.state_dict` with its checkpoint resumes exactly.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from hmdp._errors import ModelError, ModelTypeError
from hmdp.solvers._common import PolicyFactor, Prepared, policy_factor

__all__ = ["SolverCache"]


class SolverCache:
    """Memory shared by repeated ``soft_value_iteration(method="auto")`` and ``occupancy`` calls.

    Pass the same instance as ``cache=`` to every solve of one model in a sequence (one
    instance per model; a learner keeps one per context). See :mod:`hmdp.solvers._cache`.

    Attributes
    ----------
    newton : bool
        The last auto solve went on to Newton steps (the next one starts with them); cleared
        when an auto solve converges at its first bound check.
    """

    def __init__(self) -> None:
        self.newton = False
        self._factor: PolicyFactor | None = None
        self._pending: np.ndarray | None = None  # a loaded policy, factored on first use

    def __repr__(self) -> str:
        held = "factor" if self._factor is not None else "policy" if self._pending is not None else "nothing"
        return f"SolverCache(newton={self.newton}, holds {held})"

    def factor(self, prep: Prepared, what: str) -> PolicyFactor | None:
        """Return the kept factor for this model, or ``None``; raise if it is of another model."""
        if self._pending is not None:
            pol, self._pending = self._pending, None
            if pol.shape != (prep.n_states, prep.n_actions):
                raise ModelError(
                    f"SolverCache: the loaded policy has shape {pol.shape}, the model "
                    f"({prep.n_states}, {prep.n_actions}); load the state of this model's cache"
                )
            self._factor = policy_factor(prep, pol, what=what)
        f = self._factor
        if f is not None and f.prep is not prep:
            raise ModelError(
                "SolverCache: it holds a factor of another model; use one cache per model "
                f"(this model has {prep.n_states} states, the cached one {f.prep.n_states})"
            )
        return f

    def keep(self, factor: PolicyFactor) -> None:
        """Remember ``factor`` as the most recent one."""
        self._factor = factor
        self._pending = None

    def state_dict(self) -> dict[str, np.ndarray]:
        """Arrays that rebuild the cache: ``newton`` (bool, shape ()) and ``policy`` [S, A] (or [0, 0])."""
        pol = self._pending if self._factor is None else self._factor.probs
        return {
            "newton": np.array(self.newton),
            "policy": np.zeros((0, 0)) if pol is None else np.array(pol, dtype=np.float64),
        }

    def load_state_dict(self, state: Any) -> None:
        """Restore from :meth:`state_dict` (arrays or tensors); the factor is rebuilt on first use."""
        try:
            newton = bool(np.asarray(state["newton"]))
            pol = np.array(state["policy"], dtype=np.float64)
        except (KeyError, TypeError, ValueError) as e:
            raise ModelTypeError(f"SolverCache state needs 'newton' and 'policy' arrays: {e}") from None
        if pol.ndim != 2:
            raise ModelError(f"SolverCache state: 'policy' must be 2-D; got shape {pol.shape}")
        self.newton = newton
        self._factor = None
        self._pending = pol if pol.size else None


def check_cache(cache: Any) -> SolverCache | None:
    """``cache`` if it is a :class:`SolverCache` or ``None``; else a clear type error."""
    if cache is None or isinstance(cache, SolverCache):
        return cache
    raise ModelTypeError(f"cache must be a hmdp.solvers.SolverCache or None; got {type(cache).__name__}")
