"""The IRL tasks: Taxi, GoalNav and JctNav as the learners see them, leak-free, with null rows.

One module per domain (:mod:`chirl.tasks.taxi`, :mod:`chirl.tasks.goalnav`,
:mod:`chirl.tasks.jctnav`) on the shared base (:mod:`chirl.tasks._base`: the task interface,
the absorbing learner model, the scores). A task bundles the context hierarchy, the leaf problems
of each pipeline (``abstract``, ``full``, ``flat``), the expert and its context-labelled
demonstrations, and the evaluation of a learned reward on the task (exact EVD, success rate).
:class:`TaskCache` keeps built tasks for a caller that runs many cells.
"""

from __future__ import annotations

from typing import Any

from chirl._errors import ConfigError
from chirl.tasks._base import (
    CONSTANTS,
    KINDS,
    MAX_STEPS,
    Evaluation,
    ExpertTrajectories,
    IRLTask,
    SharedModelTask,
    absorbing_model,
)
from chirl.tasks.goalnav import GoalNavTask
from chirl.tasks.jctnav import JctNavTask
from chirl.tasks.taxi import TaxiTask

__all__ = [
    "CONSTANTS",
    "KINDS",
    "MAX_STEPS",
    "OPTIONS",
    "TASKS",
    "Evaluation",
    "ExpertTrajectories",
    "GoalNavTask",
    "IRLTask",
    "JctNavTask",
    "SharedModelTask",
    "TaskCache",
    "TaxiTask",
    "absorbing_model",
    "make_task",
]

TASKS: dict[str, type[IRLTask]] = {"goalnav": GoalNavTask, "jctnav": JctNavTask, "taxi": TaxiTask}

#: options each task accepts by name (``map_seed`` is JctNav's ``seed``, the junction's place)
OPTIONS: dict[str, tuple[str, ...]] = {
    "taxi": ("size", "terminals", "slip", "gamma", "rules"),
    "goalnav": ("size", "slip", "gamma"),
    "jctnav": ("size", "slip", "gamma", "map_seed"),
}


def make_task(name: str, **options: Any) -> IRLTask:
    """Build a task by name (``"taxi"``, ``"goalnav"``, ``"jctnav"``) with its options (:data:`OPTIONS`)."""
    cls = TASKS.get(name)
    if cls is None:
        raise ConfigError(f"unknown task {name!r}; tasks: {', '.join(TASKS)}")
    opts = {k: v for k, v in options.items() if v is not None}
    bad = [k for k in opts if k not in OPTIONS[name]]
    if bad:
        raise ConfigError(
            f"task {name!r} has no option {', '.join(bad)}; options: {', '.join(OPTIONS[name])}"
        )
    if "map_seed" in opts:
        opts["seed"] = opts.pop("map_seed")
    return cls(**opts)


class TaskCache:
    """Built tasks by (name, options), owned by the caller (a sweep worker builds each task once)."""

    def __init__(self) -> None:
        self._tasks: dict[tuple[str, tuple[tuple[str, Any], ...]], IRLTask] = {}

    def get(self, name: str, **options: Any) -> IRLTask:
        """Return the task of ``name`` and ``options``, built on first use."""
        opts = {k: v for k, v in options.items() if v is not None}
        key = (name, tuple(sorted(opts.items())))
        task = self._tasks.get(key)
        if task is None:
            task = make_task(name, **opts)
            self._tasks[key] = task
        return task

    def __len__(self) -> int:
        return len(self._tasks)
