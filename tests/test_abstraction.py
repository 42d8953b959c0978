"""hmdp.abstraction: projections and the safe-abstraction check (every violation kind)."""

from __future__ import annotations

import numpy as np
import pytest

from hmdp import AbstractionError, FactoredSpace, SpaceError, TabularMDP
from hmdp.abstraction import AbstractionViolation, Projection, check_abstractions
from hmdp.domains import taxi
from hmdp.solvers import solve_hierarchy
from hmdp.taskgraph import Subtask, TaskGraph


def test_projection_indices_and_states():
    space = FactoredSpace(
        [
            ("row", 5),
            ("col", 5),
            ("passenger", ["R", "G", "Y", "B", "taxi"]),
            ("destination", ["R", "G", "Y", "B"]),
        ]
    )
    p = Projection(space, ["destination", "row"])  # order follows the space
    assert p.kept == ("row", "destination") and p.dropped == ("col", "passenger") and p.size == 20
    codes = space.decode()
    np.testing.assert_array_equal(p.project(), codes[:, 0] * 4 + codes[:, 3])
    np.testing.assert_array_equal(p.project(np.array([17, 499])), [1, 19])
    st = p.project_state(space.make(3, 1, "taxi", "Y"))
    assert (st.row, st.destination) == (3, "Y") and p.space.index(st) == 14
    assert Projection(space).is_identity and Projection(space).size == 500
    assert Projection(space, []).size == 1
    with pytest.raises(SpaceError, match=r"unknown variable\(s\) 'z'; known: row, col"):
        Projection(space, ["z"])


@pytest.mark.parametrize("slip", [0.0, 0.2])
def test_taxi_abstractions_are_safe(slip):
    d = taxi.make(5, 4, slip=slip)
    assert d.graph.check_abstractions() == []
    assert check_abstractions(taxi.make(7, 5, slip=slip).graph) == []


def test_fickle_taxi_nav_under_put_is_unsafe():
    d = taxi.make(5, 4, fickle=True)
    found = d.graph.check_abstractions()
    navs = {v.subtask for v in found}
    assert navs == {"Nav(R)", "Nav(G)", "Nav(Y)", "Nav(B)"}  # Get, Put and Root pass
    dest = [v for v in found if v.subtask == "Nav(R)" and v.variable == "destination"]
    assert dest and dest[0].condition == "unchanged-or-constant"
    assert dest[0].state.passenger == "taxi"  # the destination changes under Put, with the passenger aboard
    assert "Nav(R)" in str(dest[0]) and "'destination'" in str(dest[0])
    with pytest.raises(AbstractionError, match=r"subtask 'Nav\(R\)': drops variable 'destination'"):
        solve_hierarchy(d.graph)
    hs = solve_hierarchy(d.graph, abstraction=False)  # full states: no conditions needed
    assert np.isfinite(hs.values).all()
    assert solve_hierarchy(d.graph, check=False).n_stored > 0  # Dietterich's approximate solution


# ---- one small model per violation kind -------------------------------------------------------------
def toy(step_extra=None, terminal=None) -> TabularMDP:
    """x in 0..3, y in {0, 1}, z in {0, 1}; right / left move x, flip toggles y; reward -1."""
    space = FactoredSpace([("x", 4), ("y", 2), ("z", 2)])

    def step(s, a):
        if step_extra is not None:
            out = step_extra(s, a)
            if out is not None:
                return out
        if a == "right":
            return [(1.0, (min(s.x + 1, 3), s.y, s.z), -1.0)]
        if a == "left":
            return [(1.0, (max(s.x - 1, 0), s.y, s.z), -1.0)]
        return [(1.0, (s.x, 1 - s.y, s.z), -1.0)]

    return TabularMDP.from_step(space, ["left", "right", "flip"], step, 0.9, terminal=terminal)


def one(graph) -> AbstractionViolation:
    found = graph.check_abstractions()
    assert len(found) >= 1, "expected a violation"
    return found[0]


def test_reward_violation():
    mdp = toy(lambda s, a: [(1.0, (min(s.x + 1, 3), s.y, s.z), -1.0 - s.y)] if a == "right" else None)
    g = TaskGraph(mdp, Subtask("S", children=["right"], terminates=lambda s: s.x == 3, abstraction=["x"]))
    v = one(g)
    assert (v.subtask, v.variable, v.condition) == ("S", "y", "reward")
    assert v.state.y == 1 and "the reward of 'right' depends on dropped variable 'y'" in v.message
    with pytest.raises(AbstractionError, match=r"subtask 'S': the reward of 'right'"):
        solve_hierarchy(g)


def test_transition_violation():
    mdp = toy(lambda s, a: [(1.0, (min(s.x + 1 + s.y, 3), s.y, s.z), -1.0)] if a == "right" else None)
    g = TaskGraph(mdp, Subtask("S", children=["right"], terminates=lambda s: s.x == 3, abstraction=["x"]))
    v = one(g)
    assert (v.variable, v.condition) == ("y", "transition")


def test_unchanged_or_constant_violation():
    g = TaskGraph(
        toy(), Subtask("S", children=["right", "flip"], terminates=lambda s: s.x == 3, abstraction=["x"])
    )
    v = one(g)
    assert (v.variable, v.condition) == (
        "y",
        "unchanged-or-constant",
    ) and "action 'flip' changes it" in v.message
    # constant on the active states is fine: S runs only where y == 0 and flip ends it
    ok = TaskGraph(
        toy(),
        Subtask(
            "S", children=["right", "flip"], terminates=lambda s: s.x == 3 or s.y == 1, abstraction=["x", "z"]
        ),
    )
    assert ok.check_abstractions() == []


def test_termination_violation():
    g = TaskGraph(
        toy(),
        Subtask(
            "S",
            children=["right"],
            terminates=lambda s: s.x == 3 or (s.x == 2 and s.y == 1),
            abstraction=["x"],
        ),
    )
    v = one(g)
    assert (v.variable, v.condition) == ("y", "termination")
    # the MDP's terminal states count too
    g2 = TaskGraph(
        toy(terminal=lambda s: s.x == 2 and s.z == 1),
        Subtask("S", children=["right"], terminates=lambda s: s.x == 3, abstraction=["x", "y"]),
    )
    v2 = one(g2)
    assert (v2.variable, v2.condition) == ("z", "termination")


def test_pseudo_reward_violation():
    g = TaskGraph(
        toy(),
        Subtask(
            "S",
            children=["right"],
            terminates=lambda s: s.x == 3,
            abstraction=["x"],
            pseudo_reward=lambda s: float(s.y),
        ),
    )
    v = one(g)
    assert (v.variable, v.condition) == ("y", "pseudo-reward")


def test_children_violation():
    child = Subtask("C", children=["right"], terminates=lambda s: s.x == 3 or s.y == 1, abstraction=["x"])
    parent = Subtask("P", children=[child, "left"], terminates=lambda s: s.x == 3, abstraction=["x"])
    g = TaskGraph(toy(), parent)
    found = g.check_abstractions()
    assert [(v.subtask, v.variable, v.condition) for v in found] == [("P", "y", "children")]
    assert "whether child 'C' can be called depends on dropped variable 'y'" in found[0].message


def test_child_abstraction_violation():
    child = Subtask("C", children=["right"], terminates=lambda s: s.x == 3, abstraction=["x", "y"])
    parent = Subtask("P", children=[child, "left"], terminates=lambda s: s.x == 3, abstraction=["x", "z"])
    g = TaskGraph(toy(), parent)
    v = one(g)
    assert (v.subtask, v.variable, v.condition) == ("P", "y", "child-abstraction")
    assert "its child 'C' keeps it" in v.message


def test_caller_termination_must_be_expressible():
    # C alone is safe (it keeps x; its moves ignore y and z). Its caller P also ends at x == 2 when y == 1,
    # so a call of C from P ends there too: in that context C's termination depends on the dropped y.
    child = Subtask("C", children=["right"], terminates=lambda s: s.x == 3, abstraction=["x"])
    alone = TaskGraph(toy(), child)
    assert alone.check_abstractions() == []
    parent = Subtask("P", children=[child, "flip"], terminates=lambda s: s.x == 3 or (s.x == 2 and s.y == 1))
    g = TaskGraph(toy(), parent)
    found = g.check_abstractions()
    assert [(v.subtask, v.variable, v.condition) for v in found] == [("C", "y", "termination")]
    with pytest.raises(AbstractionError, match=r"subtask 'C'"):
        solve_hierarchy(g)
    hs = solve_hierarchy(g, abstraction=False)
    assert hs.solution(("P", "C")).interrupted


def test_projection_matches_codes_for_every_subset():
    import itertools

    space = FactoredSpace([("a", 3), ("b", 4), ("c", 5), ("d", 2), ("e", 3)])
    codes = space.decode()
    for r in range(6):
        for keep in itertools.combinations(space.names, r):
            ref = np.zeros(space.size, dtype=np.int64)
            for name in keep:
                q = space.names.index(name)
                ref = ref * space.shape[q] + codes[:, q]
            np.testing.assert_array_equal(Projection(space, list(keep)).project(), ref)


def test_the_abstraction_check_does_not_import_the_task_graph():
    """One direction only: the task graph uses the abstraction package, not the other way round."""
    import subprocess
    import sys

    code = "import sys, hmdp.abstraction._check; print('hmdp.taskgraph._graph' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_row_ranges_and_reachable_from_against_plain_python():
    from hmdp._csr import reachable_from, row_ranges

    starts, lens = np.array([3, 0, 7, 2]), np.array([2, 0, 3, 1])
    want = [i for s, n in zip(starts, lens, strict=True) for i in range(s, s + n)]
    assert row_ranges(starts, lens).tolist() == want
    assert row_ranges(np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)).size == 0
    src, dst = np.array([0, 1, 3, 4]), np.array([1, 2, 4, 0])
    got = reachable_from(6, src, dst, np.array([3]))
    assert got.tolist() == [True, True, True, True, True, False]  # 3 -> 4 -> 0 -> 1 -> 2; 5 never


def test_changed_variables_from_the_code_table_and_from_the_radix_match_plain_python():
    from hmdp.abstraction._kernels import changed_variables

    space = FactoredSpace([("x", 3), ("y", 4), ("z", 2)])
    S, A = space.size, 2
    rng = np.random.default_rng(1)
    succ = [
        [sorted(rng.choice(S, size=int(rng.integers(0, 4)), replace=False)) for _ in range(A)]
        for _ in range(S)
    ]
    indptr = np.concatenate([[0], np.cumsum([len(row) for rows in succ for row in rows])]).astype(np.int64)
    indices = np.array([j for rows in succ for row in rows for j in row], dtype=np.int32)
    codes = np.array(list(np.ndindex(3, 4, 2)), dtype=np.int32)  # state s = 8 x + 2 y + z
    radix, shape = space.radix.astype(np.int64), np.asarray(space.shape, dtype=np.int64)
    states = np.arange(S, dtype=np.int64)
    for a in range(A):
        want = [
            sum(1 << v for v in range(3) if any(codes[s, v] != codes[j, v] for j in succ[s][a]))
            for s in range(S)
        ]
        for table in (codes, np.empty((0, 3), dtype=np.int32)):  # the code table, then codes from the radix
            out = np.zeros(S, dtype=np.int64)
            changed_variables(indptr, indices, A, a, states, table, radix, shape, out)
            assert out.tolist() == want
