"""solve_hierarchy: hierarchical values against flat optima, executed values, contexts, overrides."""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from hmdp import ExecutionError, FactoredSpace, ModelError, ModelTypeError, TabularMDP, TaskGraphError
from hmdp.domains import goalnav, taxi
from hmdp.domains.taxi_graph import build as build_taxi
from hmdp.solvers import solve_hierarchy, value_iteration
from hmdp.taskgraph import ParameterizedSubtask, Subtask, TaskGraph
from tests.reference import optimal_values
from tests.strategies import mdps

GYM_LOC = {"R": (0, 0), "G": (0, 4), "Y": (4, 0), "B": (4, 3)}
MOVES = ["south", "north", "east", "west"]


def executed_values(graph: TaskGraph, policy, starts) -> np.ndarray:
    """Exact value of call-and-return execution, by a linear solve on the (call stack, state) chain.

    Independent of the solver: after every primitive step the frames are checked root first and
    the call returns from the highest terminated one (the root terminating ends the episode).
    """
    mdp = graph.mdp
    root = graph.root.name
    index: dict[tuple, int] = {}
    reward: list[float] = []
    todo: list[tuple] = []
    rows: list[int] = []
    cols: list[int] = []
    vals: list[float] = []

    def config(stack, s):
        key = (stack, int(s))
        if key not in index:
            index[key] = len(index)
            reward.append(0.0)
            todo.append(key)
        return index[key]

    for s0 in starts:
        config((root,), s0)
    while todo:
        stack, s = todo.pop()
        i = index[(stack, s)]
        child = policy.act(stack, s)
        if not graph.is_primitive(child):
            assert graph[child].is_active(s)
            rows.append(i)
            cols.append(config((*stack, child), s))
            vals.append(1.0)
            continue
        a = graph.primitive_index(child)
        reward[i] = mdp.rewards[s, a]
        succ, prob = mdp.successors(s, a)
        for s2, p in zip(succ, prob, strict=True):
            cut = next((k for k, name in enumerate(stack) if graph[name].terminal[s2]), None)
            if cut == 0:
                continue
            rows.append(i)
            cols.append(config(stack if cut is None else stack[:cut], s2))
            vals.append(mdp.gamma * p)
    n = len(index)
    P = sp.csr_matrix((vals, (rows, cols)), shape=(n, n))
    v = spla.spsolve(sp.csc_matrix(sp.eye(n) - P), np.asarray(reward))
    return np.atleast_1d(v)[[index[((root,), int(s))] for s in starts]]


# ---- Taxi --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module", params=[0.0, 0.2], ids=["deterministic", "slip0.2"])
def taxi5(request):
    d = taxi.make(5, 4, slip=request.param)
    flat = value_iteration(d.mdp, tol=1e-11)
    return d, flat


def test_taxi_flat_reference_agrees(taxi5):
    d, flat = taxi5
    np.testing.assert_allclose(flat.values, optimal_values(d.mdp), atol=1e-8)


def test_taxi_hierarchical_equals_flat_with_abstraction(taxi5):
    d, flat = taxi5
    hs = solve_hierarchy(d.graph)
    live = ~d.mdp.terminal  # every non-terminal state, reachable from mdp.initial or not
    assert live.sum() == 496 and (live & d.graph.reachable).sum() == 400
    np.testing.assert_allclose(hs.values[live], flat.values[live], atol=1e-6)
    assert hs.converged and hs.abstraction
    # the start distribution's value, and one state by hand
    s = d.mdp.space.make(2, 2, "Y", "G")
    assert hs.value(s) == pytest.approx(flat.values[s.index], abs=1e-6)
    assert hs.value(d.mdp.space.make(0, 0, "R", "R")) == 0.0  # terminal


def test_taxi_hierarchical_equals_flat_without_abstraction(taxi5):
    d, flat = taxi5
    hs = solve_hierarchy(d.graph, abstraction=False)
    live = ~d.mdp.terminal
    np.testing.assert_allclose(hs.values[live], flat.values[live], atol=1e-6)
    assert not hs.abstraction


@pytest.mark.parametrize(("size", "k", "slip"), [(10, 6, 0.2), (12, 4, 0.0)])
def test_larger_taxi_equals_flat(size, k, slip):
    # larger grids: long drives, where Put's pseudo-reward matters, and the solver's successor split
    d = taxi.make(size, k, slip=slip)
    hs = solve_hierarchy(d.graph)
    flat = value_iteration(d.mdp, tol=1e-11)
    live = ~d.mdp.terminal
    np.testing.assert_allclose(hs.values[live], flat.values[live], atol=1e-6)
    starts = np.flatnonzero(d.mdp.initial > 0)[::37]
    np.testing.assert_allclose(executed_values(d.graph, hs.policy, starts), hs.values[starts], atol=1e-8)


def test_taxi_states_outside_the_checked_scope_are_solved_on_full_states():
    # gymnasium's Taxi keeps non-terminal states with the passenger already at its destination and the
    # taxi elsewhere; no episode reaches them, and there the MDP's terminal set depends on the destination
    # that Nav and Get drop, so the abstraction is unsafe there. The solver solves them again on full
    # states: their values are the flat optimum, and the executed policy collects them.
    d = taxi.make(5, 4)
    flat = value_iteration(d.mdp, tol=1e-11)
    hs = solve_hierarchy(d.graph)
    cols = d.mdp.space.decode()
    expect = ~d.mdp.terminal & ~d.graph.reachable
    np.testing.assert_array_equal(hs.outside, expect)
    # the full-state pass runs on first use of an outside state's value, not for reachable ones
    start = np.flatnonzero(d.mdp.initial > 0)
    np.testing.assert_allclose(hs.values_at(start), flat.values[start], atol=1e-6)
    assert "outside" not in hs.timings
    assert expect.sum() == 96 and (cols[expect, 2] == cols[expect, 3]).all()  # passenger at destination
    s = d.mdp.space.make(0, 1, "R", "R")  # one step east of R: the ride ends on arrival, -1
    assert hs.value(s) == pytest.approx(-1.0, abs=1e-9) == flat.values[s.index]
    out = np.flatnonzero(expect)
    np.testing.assert_allclose(hs.values[out], flat.values[out], atol=1e-8)
    np.testing.assert_allclose(executed_values(d.graph, hs.policy, out), hs.values[out], atol=1e-8)
    # the abstract solutions alone would be wrong there (what the full-state pass repairs)
    root = hs.solution("Root")
    abstract = root.values[root.index(out)]
    assert np.abs(abstract - flat.values[out]).max() > 1.0
    assert set(hs.fallback) == set(hs.solutions) and hs.timings["outside"] > 0.0 and hs.converged
    eager = solve_hierarchy(d.graph, outside="solve")
    assert "outside" in eager.timings
    np.testing.assert_allclose(eager.values, hs.values, atol=1e-12)
    with pytest.raises(ModelError, match="outside must be 'lazy' or 'solve'"):
        solve_hierarchy(d.graph, outside="never")
    assert hs.policy.act(("Root", "Get"), s) == "Nav(R)"
    assert hs.policy.choices(("Root", "Get", "Nav(R)"), np.asarray([s.index]))[0] == 3  # west
    # without abstraction nothing is outside
    full = solve_hierarchy(d.graph, abstraction=False)
    assert not full.outside.any() and not full.fallback


def test_check_and_fibers_are_cached_per_graph():
    from hmdp import AbstractionError
    from hmdp.solvers import HierarchyCache

    d = taxi.make(5, 4, slip=0.2)
    cache = HierarchyCache()
    first = solve_hierarchy(d.graph, cache=cache)
    an = cache._analyses[(True, True)][0]
    again = solve_hierarchy(d.graph, rewards={"Nav(R)": -2 * np.ones(25)}, cache=cache)
    assert cache._analyses[(True, True)][0] is an  # reused, not recomputed
    base = solve_hierarchy(d.graph, cache=cache)
    np.testing.assert_allclose(base.values, first.values, atol=1e-12)
    assert not np.allclose(again.solution("Nav(R)").values, first.solution("Nav(R)").values)
    # an unsafe graph is not cached: it raises every time
    fickle = taxi.make(5, 4, fickle=True)
    unsafe = HierarchyCache()
    for _ in range(2):
        with pytest.raises(AbstractionError):
            solve_hierarchy(fickle.graph, cache=unsafe)
    assert not unsafe._analyses


def test_gymnasium_taxi_model():
    mdp = TabularMDP.from_gymnasium(gymnasium.make("Taxi-v4"), 0.95)
    g = build_taxi(mdp, GYM_LOC)
    hs = solve_hierarchy(g)
    flat = value_iteration(mdp, tol=1e-11)
    live = ~mdp.terminal
    np.testing.assert_allclose(hs.values[live], flat.values[live], atol=1e-6)


def test_taxi_executed_value_equals_solved_value(taxi5):
    d, _ = taxi5
    hs = solve_hierarchy(d.graph)
    starts = np.flatnonzero(d.mdp.initial > 0)
    np.testing.assert_allclose(executed_values(d.graph, hs.policy, starts), hs.values[starts], atol=1e-8)


def test_stored_values_beside_dietterich():
    d = taxi.make(5, 4)
    hs = solve_hierarchy(d.graph)
    # Dietterich (2000): 3,000 flat Q values (500 states x 6 actions), 632 for MAXQ with his five
    # abstraction conditions. Ours keep C(i, s, a) for every active abstract state and callable child.
    assert d.mdp.n_states * d.mdp.n_actions == 3000
    assert dict(hs.stored_values) == {
        "Nav(R)": 96,
        "Nav(G)": 96,
        "Nav(Y)": 96,
        "Nav(B)": 96,
        "Get": 484,
        "Put": 484,
        "Root": 496,
    }
    assert hs.n_stored == 1848
    full = solve_hierarchy(d.graph, abstraction=False)
    assert full.n_stored == 4 * 1908 + 1920 + 484 + 496


def test_solution_tables_are_consistent():
    d = taxi.make(5, 4, slip=0.2)
    hs = solve_hierarchy(d.graph)
    for path, sol in hs.solutions.items():
        assert path in sol.paths and sol.name == path[-1]
        ok = np.isfinite(sol.q)
        np.testing.assert_allclose(sol.q[ok], (sol.child_values + sol.c)[ok])
        np.testing.assert_allclose(sol.objective, sol.q[np.arange(sol.n_states), sol.policy], atol=1e-9)
        assert (sol.q.max(axis=1) <= sol.objective + 1e-6).all()  # the policy is greedy
        assert sol.smdp.n_states == sol.n_states + sol.exit_keys.size
        if sol.exit_kernel is not None:
            assert (np.asarray(sol.exit_kernel.sum(axis=1)).ravel() <= 1 + 1e-12).all()
    nav = hs.solution("Nav(R)")
    assert hs.solution(("Root", "Put", "Nav(R)")) is nav is hs.solution(("Root", "Get", "Nav(R)"))
    assert nav.n_states == 24 and nav.exit_keys.size == 1 and not nav.interrupted
    s = d.mdp.space.make(3, 3, "taxi", "G")
    assert nav.exit_states(s.index)[0] == d.mdp.space.make(0, 0, "taxi", "G").index
    assert nav.index([s.index])[0] == nav.lookup[nav.projection.project([s.index])[0]] >= 0


def test_policy_act_and_choices():
    d = taxi.make(5, 4)
    hs = solve_hierarchy(d.graph)
    p = hs.policy
    s = d.mdp.space.make(4, 4, "R", "B")
    assert p.act(("Root",), s) == "Get"
    assert p.act(("Root", "Get"), s) == "Nav(R)"
    assert p.act(("Root", "Get", "Nav(R)"), s) in MOVES
    s2 = d.mdp.space.make(0, 0, "R", "B")
    assert p.act(("Root", "Get"), s2) == "pickup"
    with pytest.raises(ExecutionError, match=r"subtask 'Nav\(R\)' is terminal at state"):
        p.act(("Root", "Get", "Nav(R)"), s2)
    with pytest.raises(ExecutionError, match="is not a child subtask of 'Get'"):
        p.act(("Root", "Get", "Put"), s)
    states = np.flatnonzero(d.graph["Get"].active)
    cols = p.choices(("Root", "Get"), states)
    kids = d.graph["Get"].children
    assert [kids[c] for c in cols[:20]] == [p.act(("Root", "Get"), int(x)) for x in states[:20]]
    assert p.probabilities(("Root",), s) == {"Get": 1.0}


def test_progress_and_bad_arguments():
    d = taxi.make(5, 4)
    hs = solve_hierarchy(d.graph, progress=True)
    assert set(hs.timings) == {"check", "build", "solve", "total"}  # nothing outside asked for yet
    with pytest.raises(TypeError, match="graph must be a TaskGraph"):
        solve_hierarchy(d.mdp)
    with pytest.raises(TaskGraphError, match="rewards: unknown subtask or call path"):
        solve_hierarchy(d.graph, rewards={("Root", "Nav(R)"): np.zeros(25)})
    with pytest.raises(ModelError, match=r"rewards\['Nav\(R\)'\] must have shape \(25,\)"):
        solve_hierarchy(d.graph, rewards={"Nav(R)": np.zeros(3)})


# ---- learned rewards (the CHIRL hook) ---------------------------------------------------------------
def test_reward_override_by_name_and_by_path():
    d = taxi.make(5, 4)
    base = solve_hierarchy(d.graph)
    same = solve_hierarchy(d.graph, rewards={f"Nav({t})": -np.ones(25) for t in "RGYB"})
    np.testing.assert_allclose(same.values, base.values, atol=1e-9)
    double = solve_hierarchy(d.graph, rewards={"Nav(R)": -2 * np.ones(25)})
    np.testing.assert_allclose(
        double.solution("Nav(R)").values, 2 * base.solution("Nav(R)").values, atol=1e-8
    )
    one_ctx = solve_hierarchy(d.graph, rewards={("Root", "Get", "Nav(R)"): -2 * np.ones(25)})
    under_get = one_ctx.solution(("Root", "Get", "Nav(R)"))
    under_put = one_ctx.solution(("Root", "Put", "Nav(R)"))
    assert under_get is not under_put
    np.testing.assert_allclose(under_put.values, base.solution("Nav(R)").values, atol=1e-9)
    np.testing.assert_allclose(under_get.values, 2 * base.solution("Nav(R)").values, atol=1e-8)
    # a goal reward on one cell: the leaf is solved with r(x) + sum W V, its exit holding rt
    r = np.zeros(25)
    rt = np.zeros(25)
    rt[0] = 5.0
    hs = solve_hierarchy(d.graph, rewards={"Nav(R)": r}, terminal_rewards={"Nav(R)": rt})
    nav = hs.solution("Nav(R)")
    np.testing.assert_allclose(nav.values, 0.0, atol=1e-12)
    np.testing.assert_allclose(
        nav.objective, 5.0 * np.asarray(nav.exit_kernel.sum(axis=1)).ravel(), atol=1e-9
    )


# ---- a three-level graph of our own: collect two coins in order, then return home -------------------
COINS = {"A": (0, 3), "B": (3, 1), "H": (0, 0)}


def coin_mdp(slip: float = 0.0, n: int = 4) -> TabularMDP:
    space = FactoredSpace([("row", n), ("col", n), ("a", ["floor", "bag"]), ("b", ["floor", "bag"])])
    delta = {"south": (1, 0), "north": (-1, 0), "east": (0, 1), "west": (0, -1)}
    side = {
        "south": ("east", "west"),
        "north": ("east", "west"),
        "east": ("south", "north"),
        "west": ("south", "north"),
    }

    def move(s, m):
        r, c = s.row + delta[m][0], s.col + delta[m][1]
        return (r, c) if 0 <= r < n and 0 <= c < n else None

    def step(s, a):
        if a in delta:
            to = move(s, a)
            if to is None:
                return [(1.0, s, -1.0)]
            out = [(1.0 - slip, (*to, s.a, s.b), -1.0)]
            for m in side[a]:
                t2 = move(s, m) or (s.row, s.col)
                out.append((slip / 2, (*t2, s.a, s.b), -1.0))
            return [o for o in out if o[0] > 0]
        if a == "pick_a" and (s.row, s.col) == COINS["A"] and s.a == "floor":
            return [(1.0, s.replace(a="bag"), -1.0)]
        if a == "pick_b" and (s.row, s.col) == COINS["B"] and s.b == "floor" and s.a == "bag":
            return [(1.0, s.replace(b="bag"), -1.0)]
        return [(1.0, s, -10.0)]

    def done(s):
        return s.a == "bag" and s.b == "bag" and (s.row, s.col) == COINS["H"]

    return TabularMDP.from_step(space, [*MOVES, "pick_a", "pick_b"], step, 0.95, terminal=done)


def go_ends(s, t) -> bool:
    # Go(A), Go(B) are only called before the coins are both in the bag; saying so keeps their (row, col)
    # abstraction safe (with both in the bag, stepping home would end the episode, which they cannot see)
    return (s.row, s.col) == COINS[t] or (t != "H" and s.a == "bag" and s.b == "bag")


def coin_graph(mdp: TabularMDP, *, go_pseudo_reward: Any = None) -> TaskGraph:
    """Root -> CollectA, CollectB, Return; each -> Go(to) -> moves (``go_pseudo_reward`` on Go)."""
    go = ParameterizedSubtask(
        "Go",
        parameter=("to", ["A", "B", "H"]),
        children=MOVES,
        terminates=go_ends,
        abstraction=["row", "col"],
        pseudo_reward=go_pseudo_reward,
    )
    get_a = Subtask(
        "CollectA",
        children=["pick_a", go.bind("A")],
        terminates=lambda s: s.a == "bag",
        abstraction=["row", "col", "a"],
    )
    get_b = Subtask(
        "CollectB",
        children=["pick_b", go.bind("B")],
        terminates=lambda s: s.b == "bag" or s.a == "floor",
        abstraction=["row", "col", "b"],
    )
    home = Subtask(
        "Return",
        children=[go.bind("H")],
        terminates=lambda s: (s.row, s.col) == COINS["H"],
        abstraction=["row", "col"],
    )
    root = Subtask("Root", children=[get_a, get_b, home], terminates=lambda s: False)
    return TaskGraph(mdp, root)


@pytest.mark.parametrize("slip", [0.0, 0.2])
@pytest.mark.parametrize("abstraction", [True, False])
def test_three_level_graph_equals_flat(slip, abstraction):
    mdp = coin_mdp(slip)
    g = coin_graph(mdp)
    assert g.check_abstractions() == []
    hs = solve_hierarchy(g, abstraction=abstraction)
    flat = optimal_values(mdp)
    live = ~mdp.terminal  # every non-terminal state, with abstraction too
    np.testing.assert_allclose(hs.values[live], flat[live], atol=1e-6)
    assert max(len(p) for p in hs.solutions) == 3  # Root / Collect / Go
    starts = np.flatnonzero(mdp.initial > 0)[::7]
    np.testing.assert_allclose(executed_values(g, hs.policy, starts), hs.values[starts], atol=1e-8)


def test_pseudo_reward_shapes_only_its_own_subtask():
    mdp = coin_mdp(0.2)
    g = coin_graph(mdp)
    base = solve_hierarchy(g)
    shaped = solve_hierarchy(
        coin_graph(mdp, go_pseudo_reward=lambda s, t: 100.0 if (s.row, s.col) == COINS[t] else 0.0)
    )
    np.testing.assert_allclose(shaped.values, base.values, atol=1e-8)  # not passed up
    sol = shaped.solution("Go(A)")
    reach = np.asarray(sol.exit_kernel.sum(axis=1)).ravel()
    np.testing.assert_allclose(sol.objective - sol.values, 100.0 * reach, atol=1e-8)


def test_goalnav_graph_equals_flat():
    d = goalnav.make()
    hs = solve_hierarchy(d.graph)
    live = ~d.mdp.terminal
    np.testing.assert_allclose(hs.values[live], optimal_values(d.mdp)[live], atol=1e-6)
    assert hs.n_stored == 4 * 96 + 96


# ---- calling contexts: a caller's termination interrupts the child ----------------------------------
def line(n: int = 6) -> TabularMDP:
    space = FactoredSpace([("x", n), ("y", 2)])

    def step(s, a):
        if a == "right":
            return [(0.8, (min(s.x + 1, n - 1), s.y), -1.0), (0.2, (s.x, s.y), -1.0)]
        if a == "left":
            return [(1.0, (max(s.x - 1, 0), s.y), 2.0 if s.x == 0 else -1.0)]
        return [(1.0, (s.x, 1 - s.y), -0.5)]

    return TabularMDP.from_step(space, ["left", "right", "flip"], step, 0.9, terminal=lambda s: s.x == n - 1)


def test_interrupted_child_is_solved_in_context():
    mdp = line()
    # C runs right to the end; under P it is cut short at x == 3 when y == 1 (P's own termination)
    child = Subtask("C", children=["right"], terminates=lambda s: False)
    mid = Subtask("P", children=[child, "flip", "left"], terminates=lambda s: s.x == 3 and s.y == 1)
    root = Subtask("Root", children=[mid, child], terminates=lambda s: False)
    g = TaskGraph(mdp, root)
    hs = solve_hierarchy(g, abstraction=False)
    inner = hs.solution(("Root", "P", "C"))
    outer = hs.solution(("Root", "C"))
    assert inner.interrupted and not outer.interrupted and inner is not outer
    starts = np.flatnonzero(~mdp.terminal)
    np.testing.assert_allclose(executed_values(g, hs.policy, starts), hs.values[starts], atol=1e-9)
    # P's objective is the optimum of the flat model truncated at P's terminal set (P can call every primitive
    # that C can, so C never beats it, and C's modelled effect must stop where the executor stops it)
    truncated = optimal_values(mdp.replace(terminal=g["P"].terminal))
    cut = mdp.space.index((3, 1))
    assert inner.index([cut])[0] == -1 and outer.index([cut])[0] >= 0  # the context's extra terminal state
    psol = hs.solution(("Root", "P"))
    live = np.flatnonzero(g["P"].active)
    np.testing.assert_allclose(psol.objective[psol.index(live)], truncated[live], atol=1e-7)


# ---- property: random graphs where hierarchical = flat is provable -----------------------------------
@st.composite
def graphs(draw):
    """Root -> every primitive + A; A -> every primitive + B (random terminal set); B -> some primitives.

    The root and A can mimic any flat policy, and a macro's value is the value of some policy, so the root's
    value is the flat optimum and A's the optimum of the model truncated at A's terminal set, whatever B
    does, provided the solver models every call (including A's termination interrupting B) exactly.
    """
    mdp = draw(mdps(min_states=2, max_states=7, max_actions=3, terminal=True, unavailable=False, gamma=0.9))
    S, acts = mdp.n_states, list(mdp.actions)
    ta = np.array(draw(st.lists(st.booleans(), min_size=S, max_size=S)))
    tb = np.array(draw(st.lists(st.booleans(), min_size=S, max_size=S)))
    kids = draw(st.lists(st.sampled_from(acts), min_size=1, max_size=len(acts), unique=True))
    pr = draw(st.lists(st.floats(-3, 3), min_size=S, max_size=S))
    b = Subtask(
        "B",
        children=kids,
        terminates=lambda c: tb[c.index],
        vectorized=True,
        pseudo_reward=lambda c: np.asarray(pr)[c.index],
    )
    a = Subtask("A", children=[*acts, b], terminates=lambda c: ta[c.index], vectorized=True)
    root = Subtask(
        "Root", children=[*acts, a], terminates=lambda c: np.zeros(len(c), dtype=bool), vectorized=True
    )
    try:
        g = TaskGraph(mdp, root)
    except TaskGraphError:
        assume(False)
    return g


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(graphs())
def test_random_graphs_hierarchical_equals_flat(g):
    mdp = g.mdp
    hs = solve_hierarchy(g, abstraction=True)
    live = ~mdp.terminal
    flat = optimal_values(mdp)
    scale = 1 + np.abs(flat).max()
    np.testing.assert_allclose(hs.values[live], flat[live], atol=1e-6 * scale)
    sol = hs.solution(("Root", "A"))
    act = np.flatnonzero(g["A"].active)
    truncated = optimal_values(mdp.replace(terminal=g["A"].terminal))
    np.testing.assert_allclose(sol.objective[sol.index(act)], truncated[act], atol=1e-6 * scale)
    starts = np.flatnonzero(live)
    np.testing.assert_allclose(executed_values(g, hs.policy, starts), hs.values[starts], atol=1e-6 * scale)


# ---- command line ------------------------------------------------------------------------------------
def test_cli_solves_taxi_hierarchically(capsys):
    import json

    from hmdp.cli import main

    assert (
        main(["solve", "taxi", "--size", "6", "--terminals", "3", "--slip", "0.2", "--json", "--no-progress"])
        == 0
    )
    r = json.loads(capsys.readouterr().out)
    d = taxi.make(6, 3, slip=0.2)
    flat = value_iteration(d.mdp, tol=1e-11)
    assert r["solver"] == "solve_hierarchy" and r["abstraction"] is True and r["converged"] is True
    assert r["mean_initial_value"] == pytest.approx(float(d.mdp.initial @ flat.values), abs=1e-6)
    assert r["stored_values"] == sum(r["stored_values_per_subtask"].values()) < r["flat_q_values"]
    for s in r["samples"]:
        assert s["value"] == pytest.approx(flat.values[s["index"]], abs=1e-6) and s["stack"][0] == "Root"
    assert main(["solve", "taxi", "--fickle", "--json", "--no-progress", "--samples", "0"]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["abstraction"] is False and "unsafe abstraction" in err
    assert main(["solve", "goalnav", "--hierarchical", "--no-progress"]) == 0
    assert "hierarchical (MAXQ) solve" in capsys.readouterr().out


def test_cli_graph(capsys):
    from hmdp.cli import main

    assert main(["graph", "taxi"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("Root  [row, col, passenger, destination]") and "Nav(B)  [row, col]" in out
    assert main(["graph", "taxi", "--terminals", "5", "--dot"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("digraph taskgraph {") and '"Put" -> "Nav(A)";' in out


def test_learned_rewards_whose_leaves_never_exit():
    # a learned leaf reward of +1 a step (the CHIRL loop can produce such): every Nav policy wanders forever,
    # its exit kernel is empty, and the callers' macro rows have no successors at all
    d = taxi.make(5, 4)
    g = 0.95
    hs = solve_hierarchy(d.graph, rewards={f"Nav({t})": np.ones(25) for t in "RGYB"})
    nav = hs.solution("Nav(R)")
    np.testing.assert_allclose(nav.values, 1 / (1 - g), atol=1e-9)
    assert nav.exit_kernel.nnz == 0
    s = d.mdp.space.make(2, 2, "Y", "G")  # Get runs here and calls a Nav: 20, forever
    assert hs.value(s) == pytest.approx(1 / (1 - g), abs=1e-9)
    assert hs.policy.act(("Root", "Get"), s).startswith("Nav(")
    s2 = d.mdp.space.make(2, 2, "taxi", "G")  # Put likewise
    assert hs.value(s2) == pytest.approx(1 / (1 - g), abs=1e-9)


def test_graphs_and_solutions_pickle():
    import pickle

    for d in (taxi.make(5, 4, slip=0.2), goalnav.make()):
        g = pickle.loads(pickle.dumps(d.graph))
        assert g.names == d.graph.names
        np.testing.assert_array_equal(g["Root"].terminal, d.graph["Root"].terminal)
        hs = solve_hierarchy(d.graph)
        again = pickle.loads(pickle.dumps(hs))
        np.testing.assert_array_equal(again.values, hs.values)
        np.testing.assert_allclose(solve_hierarchy(g).values, hs.values, atol=1e-12)
        s = int(np.flatnonzero(d.mdp.initial > 0)[0])
        assert again.policy.act((g.root.name,), s) == hs.policy.act((g.root.name,), s)


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        ({"max_iter": 0}, ModelError, "max_iter must be >= 1; got 0"),
        ({"tol": -1e-9}, ModelError, "tol must be finite and >= 0"),
        ({"tol": float("nan")}, ModelError, "tol must be finite and >= 0"),
        ({"max_iter": 2.5}, ModelTypeError, "max_iter must be an int"),
    ],
)
def test_solve_hierarchy_checks_tol_and_max_iter_as_the_flat_solvers_do(kwargs, error, message):
    d = taxi.make(size=5, terminals=4)
    with pytest.raises(error, match=message):
        solve_hierarchy(d.graph, **kwargs)
