"""hmdp: hierarchical MDPs (MAXQ task graphs) with numba-compiled sparse solvers.

The planning half of the hmdp + chirl toolkit; it never imports torch or chirl.
"""

from hmdp._errors import (
    AbstractionError,
    ConvergenceError,
    ConvergenceWarning,
    ExecutionError,
    FileFormatError,
    HMDPError,
    ModelError,
    ModelTypeError,
    SpaceError,
    TaskGraphError,
    ValueOverflowWarning,
)
from hmdp._mdp import TabularMDP
from hmdp._smdp import SMDP
from hmdp._space import FactoredSpace, MemoryLimitError, State, Variable

__version__ = "0.1.0"

__all__ = [
    "SMDP",
    "AbstractionError",
    "ConvergenceError",
    "ConvergenceWarning",
    "ExecutionError",
    "FactoredSpace",
    "FileFormatError",
    "HMDPError",
    "MemoryLimitError",
    "ModelError",
    "ModelTypeError",
    "SpaceError",
    "State",
    "TabularMDP",
    "TaskGraphError",
    "ValueOverflowWarning",
    "Variable",
    "__version__",
]
