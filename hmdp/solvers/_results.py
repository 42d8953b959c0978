"""Result types of the flat solvers (frozen dataclasses; shapes in the field comments)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["PolicyIterationResult", "SoftValueIterationResult", "ValueIterationResult"]


@dataclass(frozen=True, eq=False)
class ValueIterationResult:
    """Output of :func:`hmdp.solvers.value_iteration`.

    ``q`` is the one-step look-ahead of ``values``: ``R(s, a) + sum_s' W(s, a, s') values(s')``,
    ``-inf`` for unavailable actions and the fixed value at terminal states (every
    action). ``policy`` is its argmax (at terminal states: an arbitrary available action).
    """

    values: np.ndarray  # [S] float64: estimate of V*, ||values - V*||_inf <= error_bound
    q: np.ndarray  # [S, A] float64: one-step look-ahead of values; -inf where unavailable
    policy: np.ndarray  # [S] int64: greedy action for values
    iterations: int  # sweeps run (one Jacobi or Gauss-Seidel sweep each)
    converged: bool  # error_bound <= tol (always False with tol = 0, or when values overflowed)
    residual: float  # ||V_k - V_{k-1}||_inf of the last sweep
    error_bound: float  # guaranteed bound on ||values - V*||_inf (inf when none is available)
    method: str  # "jacobi" or "gauss-seidel"


@dataclass(frozen=True, eq=False)
class PolicyIterationResult:
    """Output of :func:`hmdp.solvers.policy_iteration`."""

    values: np.ndarray  # [S] float64: value of the final policy (exact) or the MPI estimate
    q: np.ndarray  # [S, A] float64: one-step look-ahead of values; -inf where unavailable
    policy: np.ndarray  # [S] int64: final (greedy) policy
    iterations: int  # policy improvement steps (each one full Bellman sweep)
    evaluation_sweeps: int  # partial evaluation sweeps (modified policy iteration; 0 for exact)
    converged: bool  # exact: the policy stopped changing; modified: error_bound <= tol; False on overflow
    error_bound: float  # guaranteed bound on ||values - V*||_inf
    evaluation: str  # "exact" or "modified"


@dataclass(frozen=True, eq=False)
class SoftValueIterationResult:
    """Output of :func:`hmdp.solvers.soft_value_iteration`.

    Infinite horizon (``horizon is None``): ``values`` [S], ``q`` [S, A], ``policy`` [S, A].
    Finite horizon ``H``: ``values`` [H, S], ``q`` [H, S, A], ``policy`` [H, S, A], indexed by
    the time step ``t = 0 .. H-1`` (imitation's ``mce_partition_fh`` layout).
    """

    values: np.ndarray  # [S] or [H, S] float64: soft values t log sum_a exp(q / t)
    q: np.ndarray  # [S, A] or [H, S, A] float64: soft Q; -inf where unavailable
    policy: np.ndarray  # [S, A] or [H, S, A] float64: softmax of q / t over available actions; rows sum to 1
    iterations: int  # sweeps run (H for a finite horizon)
    converged: bool  # error_bound <= tol (finite horizon: True unless the values overflowed)
    residual: float  # ||V_k - V_{k-1}||_inf of the last sweep (0 for a finite horizon)
    error_bound: float  # guaranteed bound on ||values - V_soft*||_inf (0 for a finite horizon)
    temperature: float  # t
    horizon: int | None  # H, or None for the infinite-horizon fixed point
