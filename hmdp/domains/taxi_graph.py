"""The MAXQ task graph of Taxi (Dietterich 2000, figure 3), for any size and number of landmarks.

::

    Root -> Get, Put
    Get  -> pickup,  Nav(t) for every landmark t      keeps row, col, passenger
    Put  -> dropoff, Nav(t) for every landmark t      keeps row, col, destination
    Nav(t) -> south, north, east, west                keeps row, col; ends at landmark t

Get ends when the passenger is in the taxi, Put when it is not; the Root ends at the
MDP's terminal states (the delivery). Every subtask also ends there.

Put has a pseudo-reward, :data:`WRONG_DROPOFF` (-100), at the exits where the passenger
got out somewhere other than its destination. gymnasium's Taxi lets a ``dropoff`` at any
landmark end the ride there for -1; without the pseudo-reward a recursively optimal Put
(which counts only the reward until it ends) prefers that cheap exit to a long drive on
larger grids, and the Root then loops Get / Put forever. The pseudo-reward shapes Put's
own policy only (MAXQ: it is not passed up), and with it the hierarchical solution equals
the flat optimum on every reachable state. Predicates are
vectorized (numpy over the decoded state columns), so a 50 x 50 grid with 16 landmarks
(680,000 states) binds in well under a second.

Fickle Taxi (the ``fickle`` state variable, :func:`hmdp.domains.taxi.make` with
``fickle=True``) gets the same graph, Put keeping ``fickle`` too. Its Nav abstraction is
*unsafe* under Put: with the passenger aboard, a move may change the destination,
which Nav drops; :meth:`~hmdp.taskgraph.TaskGraph.check_abstractions` reports it and
:func:`~hmdp.solvers.solve_hierarchy` refuses to solve with abstraction (use
``abstraction=False``, or ``check=False`` for Dietterich's approximate solution).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from hmdp._errors import ModelError
from hmdp._mdp import TabularMDP
from hmdp.taskgraph import Columns, ParameterizedSubtask, Subtask, TaskGraph

__all__ = ["MOVES", "WRONG_DROPOFF", "build"]

MOVES: tuple[str, ...] = ("south", "north", "east", "west")
#: Put's pseudo-reward for letting the passenger out anywhere but at the destination
WRONG_DROPOFF = -100.0
_VARIABLES = ("row", "col", "passenger", "destination")


# Predicates are small module-level classes (not closures) so that graphs and domains pickle.
class _AtTarget:
    def __init__(self, loc: dict[str, tuple[int, int]]) -> None:
        self.loc = loc

    def __call__(self, cols: Columns, target: str) -> np.ndarray:
        r, c = self.loc[target]
        return (cols.code("row") == r) & (cols.code("col") == c)


class _Aboard:
    def __init__(self, taxi_code: int, aboard: bool) -> None:
        self.taxi_code, self.aboard = taxi_code, aboard

    def __call__(self, cols: Columns) -> np.ndarray:
        inside = cols.code("passenger") == self.taxi_code
        return inside if self.aboard else ~inside


class _Never:
    def __call__(self, cols: Columns) -> np.ndarray:
        return np.zeros(len(cols), dtype=bool)


class _WrongLandmark:
    def __call__(self, cols: Columns) -> np.ndarray:
        # Put's exits: the delivery (passenger code == destination code) or a dropoff elsewhere
        return np.where(cols.code("passenger") == cols.code("destination"), 0.0, WRONG_DROPOFF)


def build(mdp: TabularMDP, landmarks: Mapping[str, tuple[int, int]]) -> TaskGraph:
    """Bind Taxi's task graph to a Taxi model.

    Parameters
    ----------
    mdp : TabularMDP
        A Taxi model (:func:`hmdp.domains.taxi.make_mdp`, or ``TabularMDP.from_gymnasium`` of
        gymnasium's Taxi): variables ``row, col, passenger, destination`` (and ``fickle``),
        actions ``south, north, east, west, pickup, dropoff``.
    landmarks : mapping of str to (row, col)
        Landmark name -> cell, in the order of the ``destination`` values.

    Returns
    -------
    TaskGraph
        Root -> Get, Put; Get -> pickup, Nav(t); Put -> dropoff, Nav(t); Nav(t) -> moves.
    """
    names = mdp.space.names
    missing = [v for v in _VARIABLES if v not in names]
    if missing:
        raise ModelError(f"not a Taxi model: state variables {', '.join(missing)} are missing; got {names}")
    fickle = "fickle" in names
    loc = {str(k): (int(r), int(c)) for k, (r, c) in landmarks.items()}
    taxi_code = mdp.space.code("passenger", "taxi")
    at_target = _AtTarget(loc)
    aboard = _Aboard(taxi_code, True)
    not_aboard = _Aboard(taxi_code, False)
    never = _Never()
    wrong_landmark = _WrongLandmark()

    nav = ParameterizedSubtask(
        "Nav",
        parameter=("target", list(loc)),
        children=list(MOVES),
        terminates=at_target,
        abstraction=["row", "col"],
        vectorized=True,
    )
    get = Subtask(
        "Get",
        children=["pickup", nav],
        terminates=aboard,
        abstraction=["row", "col", "passenger"],
        vectorized=True,
    )
    put_keep = ["row", "col", "destination", "fickle"] if fickle else ["row", "col", "destination"]
    put = Subtask(
        "Put",
        children=["dropoff", nav],
        terminates=not_aboard,
        abstraction=put_keep,
        pseudo_reward=wrong_landmark,
        vectorized=True,
    )
    root = Subtask("Root", children=[get, put], terminates=never, vectorized=True)
    return TaskGraph(mdp, root)
