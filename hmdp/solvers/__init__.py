"""Solvers on the weight form: numba-compiled sparse kernels for flat (S)MDPs.

Every solver accepts a :class:`hmdp.TabularMDP` (converted with ``to_smdp()``,
``W = gamma * T``) or an :class:`hmdp.SMDP` (a subtask with macro actions: rows
summing to less than 1, terminal states held at ``terminal_values``).

- :func:`value_iteration` (Jacobi or Gauss-Seidel, guaranteed ``||V - V*|| <= tol``)
- :func:`policy_iteration` (Howard, exact evaluation; or modified policy iteration)
- :func:`policy_evaluation` (exact sparse solve or iterative)
- :func:`soft_value_iteration` (log-sum-exp, temperature, reward override, finite horizon)
- :func:`occupancy` (discounted expected visits from a possibly signed start vector)
- :class:`SolverCache` (memory carried between the solves of one model in a sequence)
- :func:`solve_hierarchy` (MAXQ on a task graph) and :class:`HierarchyCache` (what its repeated
  solves of one graph share)
- :func:`threads` / :func:`max_threads` (the numba threads the kernels run on, for a block of solves)

The maths and the stopping rules are in the module docstrings of
``hmdp.solvers._common`` (bounds), ``_flat``, ``_soft`` and ``_occupancy``.
"""

from typing import TYPE_CHECKING, Any

from hmdp.solvers._cache import SolverCache
from hmdp.solvers._common import max_threads, threads
from hmdp.solvers._flat import policy_evaluation, policy_iteration, value_iteration
from hmdp.solvers._occupancy import occupancy
from hmdp.solvers._results import PolicyIterationResult, SoftValueIterationResult, ValueIterationResult
from hmdp.solvers._soft import soft_value_iteration

if TYPE_CHECKING:
    from hmdp.solvers._hierarchy import (
        HierarchyCache,
        HierarchySolution,
        SolvedPolicy,
        SubtaskSolution,
        solve_hierarchy,
    )

_LAZY = frozenset(
    {"HierarchyCache", "HierarchySolution", "SolvedPolicy", "SubtaskSolution", "solve_hierarchy"}
)


def __getattr__(name: str) -> Any:
    """Import the hierarchical solver on first use (keeps ``hmdp solve --flat`` imports short)."""
    if name in _LAZY:
        from hmdp.solvers import _hierarchy

        value = getattr(_hierarchy, name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'hmdp.solvers' has no attribute {name!r}")


__all__ = [
    "HierarchyCache",
    "HierarchySolution",
    "PolicyIterationResult",
    "SoftValueIterationResult",
    "SolvedPolicy",
    "SolverCache",
    "SubtaskSolution",
    "ValueIterationResult",
    "max_threads",
    "occupancy",
    "policy_evaluation",
    "policy_iteration",
    "soft_value_iteration",
    "solve_hierarchy",
    "threads",
    "value_iteration",
]
