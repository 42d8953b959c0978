"""MAXQ task graphs: subtasks, parameterized subtasks, termination predicates, macro actions.

Define subtasks in Python (:class:`Subtask`, :class:`ParameterizedSubtask`), bind them to
a flat model with :class:`TaskGraph` (which validates them and evaluates every predicate
once over the full state space), export with :meth:`TaskGraph.to_networkx` /
:meth:`TaskGraph.to_dot`, check abstractions with :meth:`TaskGraph.check_abstractions`
and solve with :func:`hmdp.solvers.solve_hierarchy`.

References
----------
T. G. Dietterich, "Hierarchical Reinforcement Learning with the MAXQ Value Function
Decomposition", JAIR 13, 227-303, 2000.
"""

from hmdp._hpolicy import HierarchicalPolicy
from hmdp.taskgraph._graph import BoundSubtask, TaskGraph
from hmdp.taskgraph._subtask import Columns, ParameterizedSubtask, Subtask

__all__ = ["BoundSubtask", "Columns", "HierarchicalPolicy", "ParameterizedSubtask", "Subtask", "TaskGraph"]
