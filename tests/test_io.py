"""hmdp.io: save and load hierarchical solutions and policies (npz + JSON, no pickle)."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest

from hmdp import ExecutionError, ModelError, ModelTypeError
from hmdp.domains import taxi
from hmdp.execution import TabularPolicy, evaluate, execute
from hmdp.io import SavedSolution, load_policy, load_solution, save_policy, save_solution
from hmdp.solvers import solve_hierarchy
from hmdp.taskgraph import HierarchicalPolicy, TaskGraph
from tests._execution_helpers import MixturePolicy, taxi_graph


@pytest.fixture(scope="module")
def solved() -> tuple[Any, TaskGraph, Any]:
    d = taxi.make(size=5, terminals=4, slip=0.2)
    g = taxi_graph(d.mdp, dict(d.landmarks))
    return d, g, solve_hierarchy(g)


def test_solution_round_trip(solved, tmp_path) -> None:
    _, g, hs = solved
    path = tmp_path / "taxi_solution.npz"
    save_solution(hs, path)
    with np.load(path, allow_pickle=False) as z:  # plain arrays and a JSON header: no pickle needed
        header = json.loads(str(z["header"]))
        assert header["format"] == "hmdp.HierarchicalSolution" and header["version"] == 1
        assert all(z[k].dtype != object for k in z.files)
    back = load_solution(path, g)
    assert isinstance(back, SavedSolution)
    np.testing.assert_array_equal(back.values, hs.values)
    assert back.value((0, 0, "Y", "B")) == hs.value((0, 0, "Y", "B"))
    assert back.value(17) == hs.value(17)
    assert back.stored_values == {k: int(v) for k, v in hs.stored_values.items()}
    assert back.n_stored == hs.n_stored
    assert set(back.solutions) == set(hs.solutions)
    for p, sol in hs.solutions.items():
        b = back.solutions[p]
        assert b.name == sol.name and b.children == tuple(sol.children) and b.path == p
        assert b.abstraction == tuple(sol.projection.kept)
        assert b.invariant == tuple(sol.invariant)
        names = (
            "states",
            "values",
            "objective",
            "q",
            "c",
            "policy",
            "child_values",
            "representatives",
            "exit_keys",
        )
        for name in names:
            np.testing.assert_array_equal(
                getattr(b, name), np.asarray(getattr(sol, name)), err_msg=f"{p} {name}"
            )
    assert back.solution("Nav(R)").name == "Nav(R)"
    assert set(back.timings) == set(hs.timings)


def test_loaded_policy_acts_like_the_original(solved, tmp_path) -> None:
    _, g, hs = solved
    save_solution(hs, tmp_path / "s.npz")
    pol = load_solution(tmp_path / "s.npz", g).policy
    assert isinstance(pol, TabularPolicy) and isinstance(pol, HierarchicalPolicy) and pol.deterministic
    for path in g.paths():
        live = np.flatnonzero(g[path[-1]].active)
        np.testing.assert_array_equal(pol.choices(path, live), hs.policy.choices(path, live))
        for s in live[:: max(1, live.size // 20)]:
            assert pol.act(path, int(s)) == hs.policy.act(path, int(s))
    for seed in range(5):
        a, b = execute(g, hs.policy, rng=seed), execute(g, pol, rng=seed)
        assert a.actions == b.actions and a.stacks == b.stacks
    np.testing.assert_allclose(
        evaluate(g, pol).values, evaluate(g, hs.policy).values, atol=1e-12, equal_nan=True
    )
    # load_policy reads the policy stored inside a solution file too
    pol2 = load_policy(tmp_path / "s.npz", g)
    live = np.flatnonzero(g["Root"].active)
    np.testing.assert_array_equal(pol2.choices(("Root",), live), pol.choices(("Root",), live))


def test_stochastic_policy_round_trip(solved, tmp_path) -> None:
    _, g, hs = solved
    noisy = MixturePolicy(g, hs.policy, eps=0.1)
    save_policy(noisy, tmp_path / "noisy.npz")
    back = load_policy(tmp_path / "noisy.npz", g)
    assert not back.deterministic
    for path in g.paths():
        for s in np.flatnonzero(g[path[-1]].active)[::37]:
            ref = noisy.probabilities(path, int(s))
            got = back.probabilities(path, int(s))
            assert set(got) == {k for k, v in ref.items() if v > 0}
            for k, v in got.items():
                assert v == pytest.approx(ref[k], abs=1e-15)
    ev_ref = evaluate(g, noisy)
    assert evaluate(g, back).value == pytest.approx(ev_ref.value, abs=1e-10)


def test_load_checks_the_graph(solved, tmp_path) -> None:
    d, g, hs = solved
    save_policy(hs.policy, tmp_path / "p.npz")
    other = taxi_graph(d.mdp, dict(d.landmarks), put_children=("nav", "dropoff"))
    with pytest.raises(ModelError, match=r"subtask 'Put': saved with children \['dropoff'"):
        load_policy(tmp_path / "p.npz", other)
    bigger = taxi.make(size=6, terminals=4)
    with pytest.raises(ModelError, match="saved for a model with 500 states"):
        load_policy(tmp_path / "p.npz", taxi_graph(bigger.mdp, dict(bigger.landmarks)))
    with pytest.raises(ModelError, match=r"not 'hmdp.HierarchicalSolution'"):
        load_solution(tmp_path / "p.npz")
    d.mdp.save(tmp_path / "mdp.npz")
    with pytest.raises(ModelError, match=r"holds 'hmdp.TabularMDP'"):
        load_policy(tmp_path / "mdp.npz", g)
    with pytest.raises(ModelTypeError, match="needs the TaskGraph"):
        load_policy(tmp_path / "p.npz", d.mdp)
    with pytest.raises(ModelTypeError, match="solve_hierarchy result"):
        save_solution(d.mdp, tmp_path / "x.npz")
    # a solution loads without its graph (tables only)
    save_solution(hs, tmp_path / "s.npz")
    assert load_solution(tmp_path / "s.npz").policy is None


def test_tabular_policy_validation_and_errors(solved) -> None:
    d, g, hs = solved
    tab = TabularPolicy.from_policy(hs.policy)
    S = d.mdp.n_states
    with pytest.raises(ModelTypeError, match="exactly one of"):
        TabularPolicy(g)
    with pytest.raises(ModelError, match="must be ints of shape"):
        TabularPolicy(g, choices={("Root",): np.zeros(3, dtype=int)})
    with pytest.raises(ModelError, match=r"must lie in \[-1, 2\)"):
        TabularPolicy(g, choices={("Root",): np.full(S, 5)})
    with pytest.raises(ModelError, match="does not end with a subtask"):
        TabularPolicy(g, choices={("Root", "Nope"): np.zeros(S, dtype=int)})
    with pytest.raises(ModelError, match="rows summing to 1"):
        TabularPolicy(g, probabilities={("Root",): np.full((S, 2), 0.7)})
    terminal = int(np.flatnonzero(g["Get"].terminal)[0])
    with pytest.raises(ExecutionError, match="'Get' is terminal"):
        tab.act(("Root", "Get"), terminal)
    only_root = TabularPolicy(g, choices={("Root",): tab.tables[("Root",)]})
    with pytest.raises(ExecutionError, match="no table for caller 'Get'"):
        only_root.act(("Root", "Get"), 0)
    # a context not tabulated falls back to the first one of the same caller
    nav_paths = [p for p in tab.tables if p[-1] == "Nav(R)"]
    assert nav_paths[0] == ("Root", "Get", "Nav(R)")
    partial = TabularPolicy(g, choices={nav_paths[0]: tab.tables[nav_paths[0]]})
    live = np.flatnonzero(g["Nav(R)"].active)
    np.testing.assert_array_equal(
        partial.choices(("Root", "Put", "Nav(R)"), live), tab.choices(("Root", "Get", "Nav(R)"), live)
    )
