"""ContextHierarchy: contexts as root-to-leaf paths, labels, validation, task-graph construction."""

from __future__ import annotations

import pickle
from types import SimpleNamespace

import pytest

from chirl import Context, ContextError, ContextHierarchy
from tests._chirl_helpers import taxi_graph, taxi_hierarchy

TAXI_LABELS = [
    "Get",
    "Get/Nav(R)",
    "Get/Nav(G)",
    "Get/Nav(Y)",
    "Get/Nav(B)",
    "Put",
    "Put/Nav(R)",
    "Put/Nav(G)",
    "Put/Nav(Y)",
    "Put/Nav(B)",
]


def fake_taxi_graph():
    def sub(name, family, parameter, children):
        return SimpleNamespace(name=name, family=family, parameter=parameter, children=tuple(children))

    moves = ["south", "north", "east", "west"]
    navs = [sub(f"Nav({t})", "Nav", ("target", t), moves) for t in "RGYB"]
    get = sub("Get", "Get", None, ["pickup", *(n.name for n in navs)])
    put = sub("Put", "Put", None, ["dropoff", *(n.name for n in navs)])
    root = sub("Root", "Root", None, ["Get", "Put"])
    return SimpleNamespace(subtasks=(*navs, get, put, root), root=root)


def test_taxi_contexts_are_the_ten_paths():
    h = taxi_hierarchy()
    assert [c.label for c in h.contexts] == TAXI_LABELS
    assert h.n_contexts == 10 and len(h) == 10
    c = h.context(("Get", "Nav(R)"))
    assert c.path == ("Get", "Nav") and c.values == ("Get", "R")
    assert h.context("Put/Nav(B)") is h.contexts[9]
    assert h.context([("Put", "Put"), ("Nav", "B")]) == h.contexts[9]
    assert h.context("Put/Nav=B") == h.contexts[9]
    assert h.index("Get/Nav(Y)") == 3
    assert h.context(4).label == "Get/Nav(B)"
    assert h.roots == ("Get", "Put") and h.nodes[-1] == "Nav"
    assert "Get/Nav(G)" in h and "Nav(G)" not in h
    assert h.paths() == (("Get",), ("Get", "Nav"), ("Put",), ("Put", "Nav"))


def test_jctnav_two_level_hierarchy_only_leaves_end_paths():
    h = ContextHierarchy({"rule": ["RS", "LS"], "intention": ["ST", "TL", "TR"]}, [("rule", "intention")])
    assert [c.label for c in h] == [
        "rule(RS)/intention(ST)",
        "rule(RS)/intention(TL)",
        "rule(RS)/intention(TR)",
        "rule(LS)/intention(ST)",
        "rule(LS)/intention(TL)",
        "rule(LS)/intention(TR)",
    ]
    with pytest.raises(ContextError, match=r"'rule' does not end a path"):
        h.context("rule(RS)")


def test_goalnav_and_integer_values():
    h = ContextHierarchy({"destination": ["R", "G", "Y", "B"]})
    assert [c.label for c in h] == ["destination(R)", "destination(G)", "destination(Y)", "destination(B)"]
    h2 = ContextHierarchy([("level", 3)])
    assert h2.context("level(2)").values == (2,)
    assert h2.context([("level", 1)]).label == "level(1)"


def test_from_taskgraph_matches_explicit_taxi():
    h = ContextHierarchy.from_taskgraph(fake_taxi_graph())
    assert h == taxi_hierarchy()
    assert [c.label for c in h.contexts] == TAXI_LABELS


def test_from_taskgraph_on_real_taxi_graph():
    from hmdp.domains import taxi  # hmdp is a dependency of chirl: an import error must fail, not skip

    d = taxi.make()
    g = d.graph if d.graph is not None else taxi_graph(d.mdp, d.landmarks)
    h = ContextHierarchy.from_taskgraph(g)
    assert [c.label for c in h.contexts] == TAXI_LABELS
    assert h.values("Nav") == ("R", "G", "Y", "B") and h.edges == (("Get", "Nav"), ("Put", "Nav"))
    with_root = ContextHierarchy.from_taskgraph(g, include_root=True)
    assert with_root.roots == ("Root",) and with_root.n_contexts == 11


def test_serialisation_round_trips():
    h = taxi_hierarchy()
    assert ContextHierarchy.from_dict(h.to_dict()) == h
    h2 = pickle.loads(pickle.dumps(h))
    assert h2 == h and [c.label for c in h2] == TAXI_LABELS
    g = h.to_networkx()
    assert set(g.successors("<root>")) == {"Get", "Put"}
    assert set(g.successors("Get")) == {"Nav", "<leaf:Get>"}
    assert isinstance(h.contexts[0], Context)


@pytest.mark.parametrize(
    ("variables", "edges", "match"),
    [
        ({"a": [0, 1], "b": [0], "c": [1]}, [("a", "b"), ("b", "c"), ("c", "a")], r"cycle: a -> b -> c -> a"),
        ({"a": [0, 1], "b": [0]}, [("a", "z")], r"unknown variable 'z'; known: a, b"),
        ({"a": [0, 1]}, [("a", "a")], "self loop"),
        ({"a": []}, [], "'a' has no values"),
        ({"a": ["x", "x"]}, [], "duplicate value 'x'"),
        ({"a/b": [1]}, [], "variable name"),
        ({}, [], "at least one variable"),
    ],
)
def test_bad_hierarchies(variables, edges, match):
    with pytest.raises(ContextError, match=match):
        ContextHierarchy(variables, edges)


@pytest.mark.parametrize(
    ("label", "match"),
    [
        ("Get/Nav(Q)", r"unknown value 'Q' of variable 'Nav'; values: R, G, Y, B"),
        ("Nav(R)", r"'Nav' is not below the root"),
        ("Get/Put", r"no edge Get -> Put"),
        ("Fly", r"component 'Fly' names no variable"),
        ("Nav", r"'Nav' has 4 values"),
        ("", "is empty"),
        (17, "out of range"),
        ("Zed(1)", "unknown variable 'Zed'"),
    ],
)
def test_bad_labels(label, match):
    with pytest.raises(ContextError, match=match):
        taxi_hierarchy().context(label)


def test_context_error_is_a_value_error():
    with pytest.raises(ValueError):
        taxi_hierarchy().context("nope")


def six_call_path_graph():
    """Root -> A, B; A -> Nav(R), Nav(G); B -> Nav(Y), Nav(B): 6 call paths below the root."""
    from hmdp.domains import taxi
    from hmdp.taskgraph import ParameterizedSubtask, Subtask, TaskGraph

    d = taxi.make()
    loc = dict(d.landmarks)
    nav = ParameterizedSubtask(
        "Nav",
        parameter=("target", list(loc)),
        children=["north", "south", "east", "west"],
        terminates=lambda s, t: (s.row, s.col) == loc[t],
        abstraction=["row", "col"],
    )
    a = Subtask(
        "A", children=["pickup", nav.bind("R"), nav.bind("G")], terminates=lambda s: s.passenger == "taxi"
    )
    b = Subtask(
        "B", children=["dropoff", nav.bind("Y"), nav.bind("B")], terminates=lambda s: s.passenger != "taxi"
    )
    return TaskGraph(d.mdp, Subtask("Root", children=[a, b], terminates=lambda s: False))


def test_from_taskgraph_builds_only_the_call_paths():
    g = six_call_path_graph()
    assert len([p for p in g.paths() if len(p) > 1]) == 6
    h = ContextHierarchy.from_taskgraph(g)
    labels = ["A", "A/Nav(R)", "A/Nav(G)", "B", "B/Nav(Y)", "B/Nav(B)"]
    assert [c.label for c in h.contexts] == labels  # not the 10 of the families' cross product
    assert h.n_contexts == 6 and h.values("Nav") == ("R", "G", "Y", "B")
    assert "A/Nav(Y)" not in h
    with pytest.raises(ContextError, match=r"'A/Nav\(Y\)'.* is not one of this hierarchy's contexts"):
        h.context("A/Nav(Y)")
    with pytest.raises(ContextError, match="not one of this hierarchy's contexts"):
        h.context(("A", "Nav(B)"))
    # the restriction survives serialisation and pickling, and takes part in equality
    back = ContextHierarchy.from_dict(h.to_dict())
    assert back == h and [c.label for c in back.contexts] == labels
    assert pickle.loads(pickle.dumps(h)) == h
    full = ContextHierarchy(list(h.variables.items()), h.edges, ends=h.ends)
    assert full.n_contexts == 10 and full != h
    with_root = ContextHierarchy.from_taskgraph(g, include_root=True)
    assert [c.label for c in with_root.contexts] == ["Root", *(f"Root/{x}" for x in labels)]


def test_allowed_contexts_validation():
    h = taxi_hierarchy()
    # the full set is the same hierarchy as the default (Taxi's from_taskgraph keeps its serial form)
    same = ContextHierarchy(h.variables.items(), h.edges, ends=h.ends, allowed=TAXI_LABELS)
    assert same == h and "contexts" not in same.to_dict()
    few = ContextHierarchy(h.variables.items(), h.edges, ends=h.ends, allowed=["Put/Nav(B)", "Get"])
    assert [c.label for c in few.contexts] == ["Get", "Put/Nav(B)"]  # hierarchy order, not the list's
    assert few.context(1).label == "Put/Nav(B)"
    with pytest.raises(ContextError, match="allowed is empty"):
        ContextHierarchy(h.variables.items(), h.edges, ends=h.ends, allowed=[])
    with pytest.raises(ContextError, match="not a root-to-leaf path"):
        ContextHierarchy(h.variables.items(), h.edges, ends=h.ends, allowed=["Nav(R)"])
    with pytest.raises(ContextError, match="iterable of context labels"):
        ContextHierarchy(h.variables.items(), h.edges, ends=h.ends, allowed="Get")
