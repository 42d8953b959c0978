"""Task graphs and hand-written policies shared by the execution, io and plotting tests."""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from hmdp import TabularMDP
from hmdp.taskgraph import HierarchicalPolicy, ParameterizedSubtask, Subtask, TaskGraph


def taxi_graph(
    mdp: TabularMDP,
    landmarks: Mapping[str, tuple[int, int]] | Iterable[tuple[str, tuple[int, int]]],
    *,
    put_children: Sequence[str] = ("dropoff", "nav"),
) -> TaskGraph:
    """Dietterich's Taxi graph with per-State predicates, written here independently of hmdp.domains.

    Root -> Get, Put; Get -> pickup, Nav(t); Put -> ``put_children`` ("nav" standing for Nav(t));
    Nav(t) -> the four moves. No pseudo-reward. The tests' one hand-written copy of the graph
    (the per-State reference for :func:`hmdp.domains.taxi_graph.build` and the chirl tests).
    """
    loc = dict(landmarks)
    nav = ParameterizedSubtask(
        "Nav",
        parameter=("target", list(loc)),
        children=["north", "south", "east", "west"],
        terminates=lambda s, t: (s.row, s.col) == loc[t],
        abstraction=["row", "col"],
    )
    get = Subtask(
        "Get",
        children=["pickup", nav],
        terminates=lambda s: s.passenger == "taxi",
        abstraction=["row", "col", "passenger"],
    )
    kids = [nav if k == "nav" else k for k in put_children]
    put = Subtask(
        "Put",
        children=kids,
        terminates=lambda s: s.passenger != "taxi",
        abstraction=["row", "col", "destination"],
    )
    return TaskGraph(mdp, Subtask("Root", children=[get, put], terminates=lambda s: False))


class TablePolicy(HierarchicalPolicy):
    """A deterministic policy from a dict (stack or caller name) -> function(State) -> child name."""

    deterministic = True

    def __init__(self, graph: TaskGraph, table: dict[Any, Any]) -> None:
        super().__init__(graph)
        self.table = table

    def act(self, stack: Sequence[str], state: Any) -> str:
        f = self.table.get(tuple(stack), self.table.get(stack[-1]))
        return f(self.graph.mdp.space.state(self.graph.mdp.state_index(state)))


def callable_children(graph: TaskGraph, caller: str, s: int) -> list[str]:
    """Children of ``caller`` that may be chosen at full state ``s``."""
    return [c for c in graph[caller].children if graph.is_primitive(c) or not graph[c].terminal[s]]


class MixturePolicy(HierarchicalPolicy):
    """Stochastic: with probability eps a uniformly random callable child, else the base policy's choice."""

    deterministic = False

    def __init__(self, graph: TaskGraph, base: HierarchicalPolicy, eps: float) -> None:
        super().__init__(graph)
        self.base = base
        self.eps = eps

    def probabilities(self, stack: Sequence[str], state: Any) -> dict[str, float]:
        kids = callable_children(self.graph, stack[-1], self.graph.mdp.state_index(state))
        out = {c: self.eps / len(kids) for c in kids}
        best = self.base.act(stack, state)
        out[best] = out.get(best, 0.0) + 1.0 - self.eps
        return out

    def act(self, stack: Sequence[str], state: Any) -> str:
        p = self.probabilities(stack, state)
        return max(p, key=lambda k: p[k])
