"""chirl: Context-Hierarchy Inverse Reinforcement Learning on top of :mod:`hmdp`.

The learner of "Context-Hierarchy Inverse Reinforcement Learning" (the seed paper):
a :class:`ContextHierarchy` of context variables, a :class:`ModularReward` network
with one module per variable composed along each context's path, context-labelled
:class:`Demonstrations` split onto the leaf (S)MDP of each context, and the
:class:`CHIRL` learner (MaxEnt IRL with soft value iteration and occupancy from
:mod:`hmdp.solvers`). Metrics live in :mod:`chirl.metrics`.
"""

from chirl._demos import Demonstrations, Segment
from chirl._errors import CHIRLError, ContextError, DemonstrationError
from chirl._hierarchy import Context, ContextHierarchy
from chirl._learner import CHIRL, EpochRecord, TrainingResult
from chirl._maxent import DemoStatistics, MaxEntStep, demo_statistics, maxent_step
from chirl._problems import LeafProblem, flat_problems
from chirl._reward import BatchedMLP, MLPFactory, ModularReward, ModuleFactory, RewardModel

__all__ = [
    "CHIRL",
    "BatchedMLP",
    "CHIRLError",
    "Context",
    "ContextError",
    "ContextHierarchy",
    "DemoStatistics",
    "DemonstrationError",
    "Demonstrations",
    "EpochRecord",
    "LeafProblem",
    "MLPFactory",
    "MaxEntStep",
    "ModularReward",
    "ModuleFactory",
    "RewardModel",
    "Segment",
    "TrainingResult",
    "demo_statistics",
    "flat_problems",
    "maxent_step",
]
