"""hmdp.taskgraph: definitions, binding, validation errors, export."""

from __future__ import annotations

import gymnasium
import networkx as nx
import numpy as np
import pytest

from hmdp import FactoredSpace, TabularMDP, TaskGraphError
from hmdp.domains import taxi
from hmdp.domains.taxi_graph import build as build_taxi
from hmdp.taskgraph import Columns, ParameterizedSubtask, Subtask, TaskGraph
from tests._execution_helpers import taxi_graph

GYM_LOC = {"R": (0, 0), "G": (0, 4), "Y": (4, 0), "B": (4, 3)}
MOVES = ["south", "north", "east", "west"]


@pytest.fixture(scope="module")
def taxi5():
    return taxi.make(5, 4)


def line_mdp(n: int = 4, terminal_end: bool = True) -> TabularMDP:
    """x in 0..n-1, y in {0, 1}; left / right move x, flip toggles y; reward -1 per step."""
    space = FactoredSpace([("x", n), ("y", 2)])

    def step(s, a):
        if a == "right":
            return [(1.0, (min(s.x + 1, n - 1), s.y), -1.0)]
        if a == "left":
            return [(1.0, (max(s.x - 1, 0), s.y), -1.0)]
        return [(1.0, (s.x, 1 - s.y), -1.0)]

    term = (lambda s: s.x == n - 1 and s.y == 1) if terminal_end else None
    return TabularMDP.from_step(space, ["left", "right", "flip"], step, 0.9, terminal=term)


# ---- structure -------------------------------------------------------------------------------------
def test_taxi_graph_structure(taxi5):
    g = taxi5.graph
    assert g.names == ("Nav(R)", "Nav(G)", "Nav(Y)", "Nav(B)", "Get", "Put", "Root")
    assert g.root.name == "Root" and g.subtasks[-1] is g.root
    assert g["Get"].children == ("pickup", "Nav(R)", "Nav(G)", "Nav(Y)", "Nav(B)")
    assert g["Put"].primitive_children == ("dropoff",)
    assert g["Nav(G)"].family == "Nav" and g["Nav(G)"].parameter == ("target", "G")
    assert g["Get"].abstraction == ("row", "col", "passenger")
    assert g["Root"].abstraction == ("row", "col", "passenger", "destination")
    assert g["Get"].primitives == ("south", "north", "east", "west", "pickup")
    assert g.paths()[:3] == [("Root",), ("Root", "Get"), ("Root", "Put")]
    assert len(g.paths()) == 11


def test_masks_match_predicates_and_per_state_form(taxi5):
    g = taxi5.graph
    mdp = taxi5.mdp
    cols = mdp.space.decode()
    for t, (r, c) in GYM_LOC.items():
        expect = ((cols[:, 0] == r) & (cols[:, 1] == c)) | mdp.terminal
        np.testing.assert_array_equal(g[f"Nav({t})"].terminal, expect)
    np.testing.assert_array_equal(g["Get"].terminal, (cols[:, 2] == 4) | mdp.terminal)
    np.testing.assert_array_equal(g["Root"].terminal, mdp.terminal)
    slow = taxi_graph(mdp, GYM_LOC)  # per-State predicates (the DESIGN.md example)
    for a, b in zip(g.subtasks, slow.subtasks, strict=True):
        assert a.name == b.name
        np.testing.assert_array_equal(a.terminal, b.terminal)
    s = mdp.space.make(0, 0, "G", "B")
    assert g["Nav(R)"].is_terminal(s) and g["Nav(G)"].is_active(s) and g["Get"].is_active(s.index)


def test_gymnasium_model_binds():
    mdp = TabularMDP.from_gymnasium(gymnasium.make("Taxi-v4"), 0.95)
    g = build_taxi(mdp, GYM_LOC)
    assert int(g["Put"].active.sum()) == 100 and g.reachable.sum() == 404


def test_bind_shares_objects_and_single_binding_child(taxi5):
    nav = ParameterizedSubtask(
        "Nav",
        parameter=("target", ["R", "G"]),
        children=MOVES,
        terminates=lambda s, t: (s.row, s.col) == GYM_LOC[t],
        abstraction=["row", "col"],
    )
    assert nav.bind("R") is nav.bind("R") and nav.bind("R").name == "Nav(R)"
    with pytest.raises(TaskGraphError, match="unknown value 'Q' for parameter 'target'"):
        nav.bind("Q")
    get = Subtask("Get", children=["pickup", nav.bind("G")], terminates=lambda s: s.passenger == "taxi")
    root = Subtask("Root", children=[get, "dropoff"], terminates=lambda s: False)
    g = TaskGraph(taxi5.mdp, root)
    assert g.names == ("Nav(G)", "Get", "Root")


def test_shared_subtask_and_names_as_children(taxi5):
    g = taxi5.graph
    G = g.to_networkx()
    assert isinstance(G, nx.DiGraph)
    assert set(G.predecessors("Nav(R)")) == {"Get", "Put"}
    assert G.nodes["pickup"]["kind"] == "primitive" and G.nodes["Get"]["kind"] == "subtask"
    assert nx.is_directed_acyclic_graph(G) and G.number_of_edges() == 2 + 5 + 5 + 16
    dot = g.to_dot()
    assert (
        dot.startswith("digraph taskgraph {") and '"Get" -> "Nav(R)";' in dot and '"Nav(B)" -> "west";' in dot
    )
    assert "Nav(R)  [row, col]" in g.describe()
    # a family given by name is all its bindings
    nav = ParameterizedSubtask(
        "Go",
        parameter=("t", ["R", "B"]),
        children=MOVES,
        terminates=lambda s, t: (s.row, s.col) == GYM_LOC[t],
    )
    # Hub only moves, so it never gets the passenger aboard: a non-terminating subtask by design here
    hub = Subtask("Hub", children=[nav], terminates=lambda s: s.passenger == "taxi", must_terminate=False)
    root = Subtask("Root", children=[hub, "pickup", "dropoff", "Go"], terminates=lambda s: False)
    g2 = TaskGraph(taxi5.mdp, root)
    assert g2["Root"].children == ("Hub", "pickup", "dropoff", "Go(R)", "Go(B)")


def test_columns_values_and_codes(taxi5):
    cols = Columns(taxi5.mdp.space)
    assert len(cols) == 500
    assert cols.passenger[17] == "taxi" and cols.code("passenger")[17] == 4 and cols["destination"][17] == "G"
    assert cols.row.dtype.kind == "i"
    with pytest.raises(AttributeError, match="unknown variable 'nope'"):
        _ = cols.nope


# ---- errors ----------------------------------------------------------------------------------------
def test_cycle_is_named(taxi5):
    a = Subtask("A", children=["north", "B"], terminates=lambda s: s.row == 0)
    b = Subtask("B", children=[a], terminates=lambda s: s.row == 4)
    with pytest.raises(TaskGraphError, match=r"subtask 'B' is part of a cycle: B -> A -> B"):
        TaskGraph(taxi5.mdp, b)


def test_unknown_child_name(taxi5):
    t = Subtask("Root", children=["north", "fly"], terminates=lambda s: False)
    with pytest.raises(
        TaskGraphError, match=r"subtask 'Root': unknown child 'fly'; primitive actions: south"
    ):
        TaskGraph(taxi5.mdp, t)


def test_empty_children_and_bad_children():
    with pytest.raises(TaskGraphError, match=r"subtask 'X': empty children"):
        Subtask("X", children=[], terminates=lambda s: True)
    with pytest.raises(TaskGraphError, match=r"subtask 'X': children must be a list"):
        Subtask("X", children="north", terminates=lambda s: True)
    with pytest.raises(TaskGraphError, match=r"subtask 'X': a child must be an action name"):
        Subtask("X", children=[3], terminates=lambda s: True)
    with pytest.raises(TaskGraphError, match=r"subtask 'X': terminates must be callable"):
        Subtask("X", children=["north"], terminates=True)


def test_unknown_abstraction_variable(taxi5):
    t = Subtask(
        "Get",
        children=["pickup", "north"],
        terminates=lambda s: s.passenger == "taxi",
        abstraction=["row", "z"],
    )
    root = Subtask("Root", children=[t, "dropoff"], terminates=lambda s: False)
    with pytest.raises(
        TaskGraphError, match=r"subtask 'Get': abstraction names unknown variable 'z'; known: row, col"
    ):
        TaskGraph(taxi5.mdp, root)


def test_abstraction_given_as_a_plain_string():
    # a str is a sequence of letters; it must not be read as the variables 'r', 'o', 'w'
    with pytest.raises(
        TaskGraphError,
        match=r"subtask 'Nav': abstraction must be a list of variable names \(or None\), not a plain "
        r"string; got 'row': pass \['row'\]",
    ):
        Subtask("Nav", children=MOVES, terminates=lambda s: False, abstraction="row")
    with pytest.raises(
        TaskGraphError, match=r"subtask 'Nav': abstraction must be a list .*not a plain string"
    ):
        ParameterizedSubtask(
            "Nav", parameter=("t", ["R"]), children=MOVES, terminates=lambda s, t: False, abstraction="row"
        )
    with pytest.raises(
        TaskGraphError, match=r"abstraction must be a list of variable names \(or None\); got 3"
    ):
        Subtask("Nav", children=MOVES, terminates=lambda s: False, abstraction=3)
    assert Subtask("Nav", children=MOVES, terminates=lambda s: False, abstraction=["row"]).abstraction == (
        "row",
    )


def test_predicate_raises_or_returns_non_bool(taxi5):
    boom = Subtask("Boom", children=["north"], terminates=lambda s: s.nope == 1)
    with pytest.raises(TaskGraphError, match=r"subtask 'Boom': termination predicate raised AttributeError"):
        TaskGraph(taxi5.mdp, boom)
    num = Subtask("Num", children=["north"], terminates=lambda s: 1)
    with pytest.raises(
        TaskGraphError, match=r"subtask 'Num': termination predicate must return a bool; got 1"
    ):
        TaskGraph(taxi5.mdp, num)
    vec = Subtask("Vec", children=["north"], terminates=lambda c: c.row == 0, vectorized=True)
    root = Subtask("Root", children=[vec, "south"], terminates=lambda s: False, must_terminate=False)
    assert TaskGraph(taxi5.mdp, root)  # it only moves: a root that never returns, accepted on request
    bad = Subtask("Vec", children=["north"], terminates=lambda c: (c.row == 0)[:10], vectorized=True)
    with pytest.raises(
        TaskGraphError,
        match=r"subtask 'Vec': vectorized termination predicate must return a bool "
        r"array of shape \(500,\); got ndarray of dtype bool and shape \(10,\)",
    ):
        TaskGraph(taxi5.mdp, bad)
    lst = Subtask("Vec", children=["north"], terminates=lambda c: list(c.row == 0), vectorized=True)
    with pytest.raises(TaskGraphError, match=r"subtask 'Vec': vectorized termination predicate must return"):
        TaskGraph(taxi5.mdp, lst)
    vboom = Subtask("Vec", children=["north"], terminates=lambda c: c.nope == 0, vectorized=True)
    with pytest.raises(TaskGraphError, match=r"subtask 'Vec': vectorized termination predicate raised"):
        TaskGraph(taxi5.mdp, vboom)


def test_pseudo_reward_errors(taxi5):
    t = Subtask("P", children=["north"], terminates=lambda s: s.row == 0, pseudo_reward=lambda s: "x")
    with pytest.raises(TaskGraphError, match=r"subtask 'P': pseudo_reward must return a number; got 'x'"):
        TaskGraph(taxi5.mdp, t)
    t = Subtask(
        "P", children=["north"], terminates=lambda s: s.row == 0, pseudo_reward=lambda s: float("nan")
    )
    with pytest.raises(TaskGraphError, match=r"subtask 'P': pseudo_reward is nan at state"):
        TaskGraph(taxi5.mdp, t)
    t = Subtask("P", children=["north"], terminates=lambda s: s.row == 0, pseudo_reward=lambda s: 1 / 0)
    with pytest.raises(TaskGraphError, match=r"subtask 'P': pseudo_reward raised ZeroDivisionError"):
        TaskGraph(taxi5.mdp, t)


def test_empty_terminal_set():
    mdp = line_mdp(terminal_end=False)
    t = Subtask("Never", children=["left", "right"], terminates=lambda s: False)
    with pytest.raises(TaskGraphError, match=r"subtask 'Never': its terminal set is empty"):
        TaskGraph(mdp, t)


def test_unreachable_terminal_set():
    mdp = line_mdp(terminal_end=False)
    # only flip: x never changes, so x == 3 can never be entered from an active state
    t = Subtask("Stuck", children=["flip"], terminates=lambda s: s.x == 3)
    with pytest.raises(
        TaskGraphError,
        match=r"subtask 'Stuck': its terminal set \(2 states\) cannot be entered from "
        r"any active state by its primitive actions \(flip\)",
    ):
        TaskGraph(mdp, t)


def _cannot_finish(mdp: TabularMDP, terminal: np.ndarray, actions: list[str]) -> np.ndarray:
    """Reference: states that cannot enter ``terminal`` by ``actions``, by a dense fixed point."""
    T = mdp.transitions.toarray().reshape(mdp.n_states, mdp.n_actions, mdp.n_states)
    idx = [mdp.actions.index(a) for a in actions]
    can = terminal.copy()
    while True:
        grow = can | (T[:, idx, :][:, :, can].sum(axis=2) > 0).any(axis=1)
        if (grow == can).all():
            return ~can
        can = grow


def test_termination_unreachable_from_some_states_is_an_error():
    mdp = line_mdp(terminal_end=False)
    # moving left reaches x == 0 and y == 1 only from y == 1: the y == 0 row is stuck for ever
    term = lambda s: s.x == 0 and s.y == 1  # noqa: E731
    ref = _cannot_finish(mdp, np.array([term(mdp.space.state(i)) for i in range(mdp.n_states)]), ["left"])
    assert np.flatnonzero(ref).tolist() == [0, 2, 4, 6]  # (x, y=0) for every x
    with pytest.raises(
        TaskGraphError,
        match=r"subtask 'Left': from active state 0 State\(x=0, y=0\) its terminal set cannot be reached "
        r"under any policy of its primitives \(left\); 4 such states where it may run.*"
        r"must_terminate=False",
    ):
        TaskGraph(mdp, Subtask("Left", children=["left"], terminates=term))
    # the opt-out builds it; the solve then gives never returning its value, -1 / (1 - gamma)
    from hmdp.solvers import solve_hierarchy

    g = TaskGraph(mdp, Subtask("Left", children=["left"], terminates=term, must_terminate=False))
    hs = solve_hierarchy(g, abstraction=False)
    assert hs.value(mdp.space.state(4)) == pytest.approx(-1 / (1 - 0.9))


def test_predicate_that_never_fires_is_an_error_at_build_time(taxi5):
    """The issue's case: Nav(t) whose target is off the grid only ends at the MDP's terminal states."""
    nav = ParameterizedSubtask(
        "Nav", parameter=("t", ["R", "X"]), children=MOVES,
        terminates=lambda s, t: (s.row, s.col) == {**GYM_LOC, "X": (9, 9)}[t],
    )  # fmt: skip
    root = Subtask("Root", children=[nav, "pickup", "dropoff"], terminates=lambda s: False)
    with pytest.raises(
        TaskGraphError, match=r"subtask 'Nav\(X\)': from active state 1 State\(row=0, col=0.*400 such states"
    ):
        TaskGraph(taxi5.mdp, root)
    off = ParameterizedSubtask(
        "Nav", parameter=("t", ["R", "X"]), children=MOVES, must_terminate=False,
        terminates=lambda s, t: (s.row, s.col) == {**GYM_LOC, "X": (9, 9)}[t],
    )  # fmt: skip
    g = TaskGraph(taxi5.mdp, Subtask("Root", children=[off, "pickup", "dropoff"], terminates=lambda s: False))
    assert not g["Nav(X)"].spec.must_terminate and not g["Nav(R)"].spec.must_terminate  # per family
    with pytest.raises(TaskGraphError, match=r"subtask 'Nav': must_terminate must be a bool; got 1"):
        Subtask("Nav", children=MOVES, terminates=lambda s: False, must_terminate=1)  # type: ignore[arg-type]


def test_no_callable_child():
    mdp = line_mdp()
    inner = Subtask("Inner", children=["right"], terminates=lambda s: s.y == 1 or s.x == 3)
    outer = Subtask("Outer", children=[inner], terminates=lambda s: s.x == 3)
    with pytest.raises(TaskGraphError, match=r"subtask 'Outer': no child can be called at active state"):
        TaskGraph(mdp, outer)


def test_names_used_twice_and_reserved(taxi5):
    a1 = Subtask("A", children=["north"], terminates=lambda s: s.row == 0)
    a2 = Subtask("A", children=["south"], terminates=lambda s: s.row == 4)
    root = Subtask("Root", children=[a1, a2], terminates=lambda s: False)
    with pytest.raises(TaskGraphError, match=r"subtask name 'A' is used by two different subtasks"):
        TaskGraph(taxi5.mdp, root)
    clash = Subtask("north", children=["south"], terminates=lambda s: s.row == 4)
    with pytest.raises(TaskGraphError, match=r"subtask 'north' has the name of a primitive action"):
        TaskGraph(taxi5.mdp, Subtask("Root", children=[clash], terminates=lambda s: False))
    twice = Subtask("Root", children=["north", "north"], terminates=lambda s: s.row == 0)
    with pytest.raises(TaskGraphError, match=r"subtask 'Root': child 'north' is listed twice"):
        TaskGraph(taxi5.mdp, twice)
    nav = ParameterizedSubtask(
        "Nav", parameter=("t", ["R"]), children=MOVES, terminates=lambda s, t: s.row == 0
    )
    with pytest.raises(TaskGraphError, match=r"root 'Nav' is a ParameterizedSubtask; give one binding"):
        TaskGraph(taxi5.mdp, nav)
    with pytest.raises(TaskGraphError, match=r"subtask name must be a non-empty string"):
        Subtask("A(1)", children=["north"], terminates=lambda s: True)
    with pytest.raises(TaskGraphError, match=r"unknown subtask 'Nope'"):
        taxi5.graph.subtask("Nope")


# ---- deep graphs and values of the wrong type ------------------------------------------------------
def _line_mdp() -> TabularMDP:
    """x in 0..3 moved by inc / dec, a flag y flipped by flip; terminal at x = 3, y = b."""
    space = FactoredSpace([("x", 4), ("y", ["a", "b"])])

    def step(s, a):
        if a == "inc":
            return [(1.0, s.replace(x=min(s.x + 1, 3)), -1.0)]
        if a == "dec":
            return [(1.0, s.replace(x=max(s.x - 1, 0)), -1.0)]
        return [(1.0, s.replace(y="b" if s.y == "a" else "a"), -0.5)]

    return TabularMDP.from_step(
        space, ["inc", "dec", "flip"], step, gamma=0.9, terminal=lambda s: s.x == 3 and s.y == "b"
    )


def _chain(levels: int) -> Subtask:
    t = Subtask("D0", ["inc", "dec"], lambda s: s.x == 3)
    for i in range(1, levels):
        t = Subtask(f"D{i}", [t], lambda s: s.x == 3)
    return t


def test_graphs_deeper_than_the_supported_depth_are_refused_at_build():
    from hmdp.solvers import solve_hierarchy, value_iteration
    from hmdp.taskgraph._graph import MAX_DEPTH

    mdp = _line_mdp()
    ok = TaskGraph(mdp, Subtask("R", [_chain(MAX_DEPTH - 1), "flip"], lambda s: False))
    hs = solve_hierarchy(ok)  # the deepest graph allowed solves (a recursion error before the limit)
    s = mdp.space.make(x=0, y="a")
    # flip first, then inc three times (the larger costs discounted): the flat optimum
    assert hs.value(s) == pytest.approx(-0.5 - 0.9 * (1 + 0.9 + 0.81))
    assert hs.value(s) == pytest.approx(value_iteration(mdp, tol=1e-10).values[s.index], abs=1e-8)
    deep = rf"is {MAX_DEPTH + 1} subtasks deep from 'R'; at most {MAX_DEPTH}"
    with pytest.raises(TaskGraphError, match=deep):
        TaskGraph(mdp, Subtask("R", [_chain(MAX_DEPTH), "flip"], lambda s: False))


@pytest.mark.parametrize("value", [lambda c: np.full(c.x.shape, "x"), lambda c: None])
def test_a_vectorized_pseudo_reward_of_the_wrong_type_names_the_subtask(value):
    mdp = _line_mdp()
    leaf = Subtask("L", ["inc", "dec"], lambda c: c.x == 3, pseudo_reward=value, vectorized=True)
    msg = "subtask 'L': vectorized pseudo_reward must return real numbers"
    with pytest.raises(TaskGraphError, match=msg):
        TaskGraph(mdp, Subtask("R", [leaf, "flip"], lambda s: False))


def test_reward_overrides_that_are_not_numbers_are_refused():
    from hmdp import ModelTypeError
    from hmdp.solvers import solve_hierarchy

    leaf = Subtask("L", ["inc", "dec"], lambda s: s.x == 3, abstraction=["x"])  # 4 abstract states
    g = TaskGraph(_line_mdp(), Subtask("R", [leaf, "flip"], lambda s: False))
    msg = r"rewards\['L'\] must be real numbers; got an array of dtype <U1"
    with pytest.raises(ModelTypeError, match=msg):
        solve_hierarchy(g, rewards={"L": ["a"] * 4})
    assert solve_hierarchy(g, rewards={"L": [-1.0, -1.0, -1.0, 0.0]}).converged


@pytest.mark.parametrize(
    ("values", "message"),
    [
        (["a)", "b"], r"parameter value 'a\)' would name its binding P\(a\)\)"),
        (["b,c"], r"parameter value 'b,c' would name its binding P\(b,c\)"),
        ([""], r"parameter value '' would name its binding P\(\)"),
        ([1, "1"], "print alike, so their bindings would share a name"),
    ],
)
def test_parameter_values_must_give_parseable_unique_binding_names(values, message):
    with pytest.raises(TaskGraphError, match=message):
        ParameterizedSubtask("P", ("t", values), ["inc"], lambda s, t: True)
