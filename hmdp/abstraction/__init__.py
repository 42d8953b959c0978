"""State abstraction for MAXQ subtasks: projections and their safety checks.

- :class:`Projection`: keep named variables of a :class:`~hmdp.FactoredSpace`
  (max-node irrelevance), full state -> abstract state.
- :func:`check_abstractions`: test the safe-abstraction conditions of every subtask of a
  :class:`~hmdp.taskgraph.TaskGraph` on the model (also ``graph.check_abstractions()``);
  each violation names the subtask, the dropped variable and an example state.

The conditions and the treatment of calling contexts are in the docstring of
``hmdp.abstraction._check``; the abstract SMDP of a subtask (active abstract states,
primitive steps, macro steps) is built by :func:`hmdp.solvers.solve_hierarchy` and
exposed on each :class:`~hmdp.solvers.SubtaskSolution` (``.smdp``, ``.index``).
"""

from hmdp.abstraction._check import AbstractionViolation, check_abstractions
from hmdp.abstraction._projection import Projection

__all__ = ["AbstractionViolation", "Projection", "check_abstractions"]
