"""The MAXQ task graph of GoalNav: ``Root -> Nav(t)`` for every landmark ``t``.

``Nav(t)`` runs while the destination is ``t`` and ends at the goal (the MDP's terminal
states); it keeps ``row, col`` only: on its active states the destination is the
constant ``t``, so the abstraction is safe (condition 2 of ``hmdp.abstraction``: a dropped
variable constant on the active states). The root therefore calls the one ``Nav`` of the
state's destination, and the hierarchical solution is the flat optimum.
"""

from __future__ import annotations

import numpy as np

from hmdp._errors import ModelError
from hmdp._mdp import TabularMDP
from hmdp._space import FactoredSpace
from hmdp.taskgraph import Columns, ParameterizedSubtask, Subtask, TaskGraph

__all__ = ["MOVES", "build"]

MOVES: tuple[str, ...] = ("south", "north", "east", "west")


# Predicates are small module-level classes (not closures) so that graphs and domains pickle.
class _OtherDestination:
    def __init__(self, space: FactoredSpace) -> None:
        self.space = space

    def __call__(self, cols: Columns, target: object) -> np.ndarray:
        return cols.code("destination") != self.space.code("destination", target)  # type: ignore[arg-type]


class _Never:
    def __call__(self, cols: Columns) -> np.ndarray:
        return np.zeros(len(cols), dtype=bool)


def build(mdp: TabularMDP) -> TaskGraph:
    """Bind GoalNav's task graph to a GoalNav model (variables ``row, col, destination``).

    Parameters
    ----------
    mdp : TabularMDP
        From :func:`hmdp.domains.goalnav.make_mdp`.

    Returns
    -------
    TaskGraph
        Root -> Nav(t) for every destination t; Nav(t) -> the four moves.
    """
    names = mdp.space.names
    if names[:2] != ("row", "col") or "destination" not in names:
        raise ModelError(f"not a GoalNav model: expected variables row, col, destination; got {names}")
    targets = list(mdp.space.variable("destination").values)

    other_destination = _OtherDestination(mdp.space)
    never = _Never()

    nav = ParameterizedSubtask(
        "Nav",
        parameter=("target", targets),
        children=list(MOVES),
        terminates=other_destination,
        abstraction=["row", "col"],
        vectorized=True,
    )
    root = Subtask("Root", children=[nav], terminates=never, vectorized=True)
    return TaskGraph(mdp, root)
