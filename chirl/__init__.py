"""chirl: Context-Hierarchy Inverse Reinforcement Learning on top of :mod:`hmdp`.

The learner of "Context-Hierarchy Inverse Reinforcement Learning" (the seed paper):
a :class:`ContextHierarchy` of context variables, a :class:`ModularReward` network
with one module per variable composed along each context's path, context-labelled
:class:`Demonstrations` split onto the leaf (S)MDP of each context, and the
:class:`CHIRL` learner (MaxEnt IRL with soft value iteration and occupancy from
:mod:`hmdp.solvers`) over per-context *leaf problems* (:func:`taskgraph_problems`,
:func:`flat_problems`). :func:`plan` turns learned leaf rewards into a hierarchical
policy executed by call and return (:func:`evaluate_policy`). Metrics live in
:mod:`chirl.metrics`; baselines in :mod:`chirl.baselines`; the benchmark tasks in
:mod:`chirl.tasks`; one training run in :mod:`chirl.training`; sweeps and tuning in
:mod:`chirl.bench`. Every error is a :class:`CHIRLError` (and the builtin ``ValueError`` or
``TypeError`` that fits). The MaxEnt gradient itself (``chirl._maxent``) is internal.
"""

from chirl._demos import Demonstrations, Segment
from chirl._errors import (
    CheckpointError,
    CHIRLError,
    CHIRLTypeError,
    ConfigError,
    ContextError,
    DemonstrationError,
)
from chirl._hierarchy import Context, ContextHierarchy
from chirl._infer import ContextPosterior, infer_contexts
from chirl._learner import CHIRL, EpochRecord, TrainingResult
from chirl._planning import ExecutionReport, LearnedPolicy, PlanResult, evaluate_policy, plan
from chirl._problems import LeafProblem, flat_problems, taskgraph_problems
from chirl._reward import BatchedMLP, MLPFactory, ModularReward, ModuleFactory, RewardModel

__all__ = [
    "CHIRL",
    "BatchedMLP",
    "CHIRLError",
    "CHIRLTypeError",
    "CheckpointError",
    "ConfigError",
    "Context",
    "ContextError",
    "ContextHierarchy",
    "ContextPosterior",
    "DemonstrationError",
    "Demonstrations",
    "EpochRecord",
    "ExecutionReport",
    "LeafProblem",
    "LearnedPolicy",
    "MLPFactory",
    "ModularReward",
    "ModuleFactory",
    "PlanResult",
    "RewardModel",
    "Segment",
    "TrainingResult",
    "evaluate_policy",
    "flat_problems",
    "infer_contexts",
    "plan",
    "taskgraph_problems",
]
