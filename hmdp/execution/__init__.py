"""Call-and-return execution of hierarchical policies, its exact value, and flat rollouts.

- :func:`execute`: run a :class:`~hmdp.taskgraph.HierarchicalPolicy` on a task graph by
  subroutine call and return (MAXQ semantics), on the model or on a gymnasium environment;
  returns an :class:`Episode` with per-step call stacks and one :class:`Call` record per
  call frame (its :class:`Decision` s: abstract state, chosen child, where the child returned).
- :class:`TabularPolicy`: any hierarchical policy tabulated per call path over full states
  (vectorized lookups; what :mod:`hmdp.io` saves).
- :func:`evaluate`: the exact expected return of that execution on the flat MDP, from the
  reachable (state, call stack) Markov chain (:class:`ExecutedValue`), so EVD needs no
  Monte Carlo.
- :func:`rollouts`: episodes of flat policies on the model, vectorized over episodes
  (:class:`Rollouts`); :func:`sample_successors`: the inverse-CDF successor draw from CSR rows
  that every simulator of a model uses.

The semantics are in the module docstrings of ``hmdp.execution._execute``, ``_value`` and ``_rollout``.
"""

from hmdp.execution._episode import Call, Decision, Episode
from hmdp.execution._execute import execute
from hmdp.execution._rollout import Rollouts, rollouts, sample_successors
from hmdp.execution._tabular import TabularPolicy
from hmdp.execution._value import ExecutedValue, evaluate

__all__ = [
    "Call",
    "Decision",
    "Episode",
    "ExecutedValue",
    "Rollouts",
    "TabularPolicy",
    "evaluate",
    "execute",
    "rollouts",
    "sample_successors",
]
