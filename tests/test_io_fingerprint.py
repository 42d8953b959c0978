"""hmdp.io: the fingerprint that ties a saved solution or policy to the model and graph it was saved for."""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hmdp import FileFormatError, ModelError, TabularMDP
from hmdp.domains import taxi, taxi_graph
from hmdp.io import load_policy, load_solution, save_policy, save_solution
from hmdp.solvers import solve_hierarchy
from hmdp.taskgraph import ParameterizedSubtask, Subtask, TaskGraph

N, K, SLIP = 5, 4, 0.2


def build(
    mdp: TabularMDP,
    landmarks: dict[str, tuple[int, int]] | None = None,
    *,
    nav_keep: tuple[str, ...] = ("row", "col"),
    wrong_dropoff: float = taxi_graph.WRONG_DROPOFF,
) -> TaskGraph:
    """Taxi's graph written out here (per-State predicates), with the options the tests vary.

    With the defaults it is the graph of :func:`hmdp.domains.taxi_graph.build`.
    """
    loc = dict(taxi.landmarks(N, K) if landmarks is None else landmarks)
    nav = ParameterizedSubtask(
        "Nav",
        parameter=("target", list(loc)),
        children=list(taxi_graph.MOVES),
        terminates=lambda s, t: (s.row, s.col) == loc[t],
        abstraction=list(nav_keep),
    )
    get = Subtask(
        "Get",
        children=["pickup", nav],
        terminates=lambda s: s.passenger == "taxi",
        abstraction=["row", "col", "passenger"],
    )
    put = Subtask(
        "Put",
        children=["dropoff", nav],
        terminates=lambda s: s.passenger != "taxi",
        abstraction=["row", "col", "destination"],
        pseudo_reward=lambda s: 0.0 if s.passenger == s.destination else wrong_dropoff,
    )
    return TaskGraph(mdp, Subtask("Root", children=[get, put], terminates=lambda s: False))


def fresh_graph(**mdp_options: Any) -> TaskGraph:
    """The reference graph rebuilt from scratch (optionally on a model with other options)."""
    options: dict[str, Any] = {"slip": SLIP, **mdp_options}
    return taxi_graph.build(taxi.make_mdp(N, K, **options), taxi.landmarks(N, K))


@pytest.fixture(scope="module")
def saved(tmp_path_factory: pytest.TempPathFactory) -> tuple[Any, Path, Path]:
    hs = solve_hierarchy(fresh_graph())
    folder = tmp_path_factory.mktemp("fingerprint")
    save_solution(hs, folder / "s.npz")
    save_policy(hs.policy, folder / "p.npz")
    return hs, folder / "s.npz", folder / "p.npz"


def refused(path: Path, graph: TaskGraph, *, policy: bool = False) -> str:
    """The message of the ModelError that loading ``path`` with ``graph`` raises."""
    with pytest.raises(ModelError) as info:
        (load_policy if policy else load_solution)(path, graph)
    assert not isinstance(info.value, FileFormatError)  # the file is fine; it is for another graph
    assert "was saved for another model or task graph" in str(info.value)
    return str(info.value)


def rewrite_header(path: Path, out: Path, edit: Any) -> Path:
    """Copy the archive ``path`` to ``out`` with its JSON header passed through ``edit``."""
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays["header"]))
    edit(meta)
    arrays["header"] = np.array(json.dumps(meta))
    np.savez_compressed(out, **arrays)  # type: ignore[arg-type]  # numpy's stub types **kwds as the allow_pickle flag
    return out


def test_same_graph_rebuilt_from_scratch_loads(saved) -> None:
    hs, sol_path, pol_path = saved
    with np.load(sol_path, allow_pickle=False) as z:
        fp = json.loads(str(z["header"]))["fingerprint"]
    assert fp["hash"] == "blake2b-128" and fp["model"]["gamma"] == 0.95
    assert set(fp["subtasks"]) == {t.name for t in hs.policy.graph.subtasks}
    assert fp["subtasks"]["Nav(R)"]["abstraction"] == ["row", "col"]
    g = fresh_graph()
    assert g is not hs.policy.graph
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a file with a fingerprint loads without a warning
        back = load_solution(sol_path, g)
        pol = load_policy(pol_path, g)
    np.testing.assert_array_equal(back.values, hs.values)
    for p, sol in hs.solutions.items():
        np.testing.assert_array_equal(back.solutions[p].values, sol.values)
    live = np.flatnonzero(g["Root"].active)
    assert back.policy is not None
    np.testing.assert_array_equal(back.policy.choices(("Root",), live), hs.policy.choices(("Root",), live))
    np.testing.assert_array_equal(pol.choices(("Root",), live), hs.policy.choices(("Root",), live))
    # written independently (per-State predicates, not hmdp.domains' vectorized ones): the same graph
    np.testing.assert_array_equal(load_solution(sol_path, build(g.mdp)).values, hs.values)


def test_model_rebuilt_from_its_file_loads(saved, tmp_path) -> None:
    hs, sol_path, _ = saved
    hs.policy.graph.mdp.save(tmp_path / "mdp.npz")
    g = taxi_graph.build(TabularMDP.load(tmp_path / "mdp.npz"), taxi.landmarks(N, K))
    np.testing.assert_array_equal(load_solution(sol_path, g).values, hs.values)


def test_other_slip_is_refused_as_dynamics(saved) -> None:
    _, sol_path, _ = saved
    msg = refused(sol_path, fresh_graph(slip=0.1))
    assert "the model's dynamics (transition probabilities)" in msg
    assert "Its values and policy would be stale" in msg
    assert "termination" not in msg and "abstraction" not in msg


def test_other_rewards_are_refused(saved) -> None:
    hs, sol_path, _ = saved
    mdp = hs.policy.graph.mdp
    g = taxi_graph.build(mdp.replace(rewards=mdp.rewards * 2.0), taxi.landmarks(N, K))
    msg = refused(sol_path, g)
    assert "the model's rewards" in msg and "dynamics" not in msg
    # other rules: other rewards (and dropoff outcomes)
    assert "the model's rewards" in refused(sol_path, fresh_graph(rules="dietterich"))


def test_other_discount_is_refused_with_both_values(saved) -> None:
    _, sol_path, _ = saved
    msg = refused(sol_path, fresh_graph(gamma=0.9))
    assert "the model's discount (saved 0.95, this graph 0.9)" in msg
    assert "dynamics" not in msg and "rewards" not in msg


def test_other_terminal_and_available_masks_are_refused(saved) -> None:
    hs, sol_path, pol_path = saved
    mdp = hs.policy.graph.mdp
    lm = taxi.landmarks(N, K)
    terminal = mdp.terminal.copy()
    terminal[np.flatnonzero(~terminal)[0]] = True
    g = taxi_graph.build(mdp.replace(terminal=terminal), lm)
    assert "the model's terminal states" in refused(sol_path, g)
    assert "subtask 'Root''s termination" in refused(pol_path, g, policy=True)
    available = mdp.available.copy()
    available[0, mdp.actions.index("pickup")] = False
    g = taxi_graph.build(mdp.replace(available=available), lm)
    assert "the model's available actions" in refused(sol_path, g)
    assert "the model's available actions" in refused(pol_path, g, policy=True)


def test_start_states_count_by_support(saved) -> None:
    hs, sol_path, _ = saved
    mdp = hs.policy.graph.mdp
    lm = taxi.landmarks(N, K)
    # the same start states with other probabilities: the solution does not depend on them
    w = np.where(mdp.initial > 0, np.arange(1.0, mdp.n_states + 1), 0.0)
    np.testing.assert_array_equal(
        load_solution(sol_path, taxi_graph.build(mdp.replace(initial=w / w.sum()), lm)).values, hs.values
    )
    # other start states: another scope for the abstraction check
    one = np.zeros(mdp.n_states)
    one[np.flatnonzero(mdp.initial)[0]] = 1.0
    msg = refused(sol_path, taxi_graph.build(mdp.replace(initial=one), lm))
    assert "the model's start states (where mdp.initial > 0)" in msg


def test_other_termination_predicate_is_refused_naming_the_subtasks(saved) -> None:
    hs, sol_path, pol_path = saved
    lm = taxi.landmarks(N, K)
    swapped = dict(lm, R=lm["G"], G=lm["R"])  # Nav(R) and Nav(G) end at each other's cell
    g = taxi_graph.build(hs.policy.graph.mdp, swapped)
    for msg in (refused(sol_path, g), refused(pol_path, g, policy=True)):
        assert "subtask 'Nav(R)''s termination (its terminal states); subtask 'Nav(G)''s termination" in msg
        assert "Nav(Y)" not in msg and "the model's" not in msg


def test_other_abstraction_is_refused_naming_the_variables(saved) -> None:
    hs, sol_path, _ = saved
    g = build(hs.policy.graph.mdp, nav_keep=("row", "col", "destination"))
    msg = refused(sol_path, g)
    assert (
        "subtask 'Nav(R)''s abstraction (saved keeps row, col; this graph keeps row, col, destination)" in msg
    )
    assert "termination" not in msg and "the model's" not in msg


def test_other_pseudo_rewards_are_refused(saved) -> None:
    hs, sol_path, _ = saved
    msg = refused(sol_path, build(hs.policy.graph.mdp, wrong_dropoff=-50.0))
    assert msg.count("subtask") == 1 and "subtask 'Put''s pseudo-rewards" in msg


def test_a_policy_loads_on_other_dynamics_and_rewards(saved) -> None:
    hs, sol_path, pol_path = saved
    # a policy maps states to children: it stays valid (if not optimal) on another model
    g = fresh_graph(slip=0.1, gamma=0.9)
    live = np.flatnonzero(g["Get"].active)
    for path in (pol_path, sol_path):
        pol = load_policy(path, g)
        np.testing.assert_array_equal(
            pol.choices(("Root", "Get"), live), hs.policy.choices(("Root", "Get"), live)
        )


def test_file_without_fingerprint_loads_with_a_warning(saved, tmp_path) -> None:
    hs, sol_path, pol_path = saved
    old_sol = rewrite_header(sol_path, tmp_path / "old_s.npz", lambda m: m.pop("fingerprint"))
    old_pol = rewrite_header(pol_path, tmp_path / "old_p.npz", lambda m: m.pop("fingerprint"))
    with np.load(old_sol, allow_pickle=False) as z:
        meta = json.loads(str(z["header"]))
    assert "fingerprint" not in meta and meta["version"] == 1  # as the current release writes them
    g = fresh_graph()
    with pytest.warns(UserWarning, match=r"old_s\.npz' has no model fingerprint .* could not be verified"):
        back = load_solution(old_sol, g)
    np.testing.assert_array_equal(back.values, hs.values)
    with pytest.warns(UserWarning, match=r"old_p\.npz' has no model fingerprint"):
        load_policy(old_pol, g)
    # only the signature is checked there: another slip still loads (with the warning)
    with pytest.warns(UserWarning, match="could not be verified"):
        load_solution(old_sol, fresh_graph(slip=0.1))
    # without a graph nothing is compared, so nothing to warn about
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_solution(old_sol)


def test_malformed_fingerprint_is_a_file_format_error(saved, tmp_path) -> None:
    _, sol_path, pol_path = saved
    g = fresh_graph()

    def other_hash(meta: dict[str, Any]) -> None:
        meta["fingerprint"]["hash"] = "md5"

    def no_rewards(meta: dict[str, Any]) -> None:
        del meta["fingerprint"]["model"]["rewards"]

    def no_subtask(meta: dict[str, Any]) -> None:
        del meta["fingerprint"]["subtasks"]["Put"]

    def not_an_object(meta: dict[str, Any]) -> None:
        meta["fingerprint"] = [1, 2]

    cases = [
        (other_hash, r"uses hash 'md5'; this hmdp reads 'blake2b-128'"),
        (no_rewards, r"missing entry 'rewards'"),
        (no_subtask, r"missing entry 'Put'"),
        (not_an_object, r"the fingerprint is not a JSON object"),
    ]
    for k, (edit, match) in enumerate(cases):
        for src, loader in ((sol_path, load_solution), (pol_path, load_policy)):
            bad = rewrite_header(src, tmp_path / f"bad{k}_{src.stem}.npz", edit)
            with pytest.raises(
                FileFormatError, match=rf"bad{k}_{src.stem}\.npz.: its fingerprint entries .*{match}"
            ):
                loader(bad, g)
