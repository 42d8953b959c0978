"""hmdp.execution: call-and-return execution, per-level records, exact value of executed policies."""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np
import pytest

from hmdp import ExecutionError, FactoredSpace, ModelTypeError, TabularMDP
from hmdp.domains import taxi
from hmdp.execution import Call, Episode, evaluate, execute
from hmdp.solvers import policy_evaluation, solve_hierarchy, value_iteration
from hmdp.taskgraph import HierarchicalPolicy, Subtask, TaskGraph
from tests._execution_helpers import MixturePolicy, TablePolicy, taxi_graph

# ---- fixtures ------------------------------------------------------------------------------------


def solved_taxi(slip: float) -> tuple[Any, TaskGraph, Any, np.ndarray]:
    """5x5 Taxi: the domain, the hand-written graph, its hierarchical solution, the flat optimal values."""
    d = taxi.make(size=5, terminals=4, slip=slip)
    g = taxi_graph(d.mdp, dict(d.landmarks))
    hs = solve_hierarchy(g)
    flat = value_iteration(d.mdp, tol=1e-11).values
    return d, g, hs, flat


@pytest.fixture(scope="module")
def det() -> tuple[Any, TaskGraph, Any, np.ndarray]:
    return solved_taxi(0.0)


@pytest.fixture(scope="module")
def rainy() -> tuple[Any, TaskGraph, Any, np.ndarray]:
    return solved_taxi(0.2)


def corridor() -> tuple[TabularMDP, TaskGraph]:
    """States 0..5 on a line, actions left/right (-1 a step), 5 terminal.

    Root -> [Mid, Leaf]; Mid (ends at s >= 3) -> [Leaf]; Leaf (ends at 5) -> [right, left].
    """
    S = 6
    space = FactoredSpace([("x", S)])

    def step(s, a):
        x = s.x + (1 if a == "right" else -1)
        return [(1.0, (min(max(x, 0), S - 1),), -1.0)]

    mdp = TabularMDP.from_step(
        space, ["left", "right"], step, 0.9, terminal=lambda s: s.x == S - 1, initial=np.eye(S)[0]
    )
    leaf = Subtask("Leaf", children=["right", "left"], terminates=lambda s: s.x == S - 1)
    mid = Subtask("Mid", children=[leaf], terminates=lambda s: s.x >= 3)
    root = Subtask("Root", children=[mid, leaf], terminates=lambda s: False)
    return mdp, TaskGraph(mdp, root)


def corridor_policy(g: TaskGraph) -> TablePolicy:
    return TablePolicy(
        g,
        {
            "Root": lambda s: "Mid" if s.x < 3 else "Leaf",
            "Mid": lambda s: "Leaf",
            "Leaf": lambda s: "right",
        },
    )


# ---- call and return semantics --------------------------------------------------------------------


def test_ancestor_termination_returns_root_first() -> None:
    _, g = corridor()
    ep = execute(g, corridor_policy(g), 0)
    assert isinstance(ep, Episode)
    assert [s.x for s in ep.states] == [0, 1, 2, 3, 4, 5]
    assert ep.actions == ("right",) * 5
    np.testing.assert_array_equal(ep.rewards, -np.ones(5))
    # Mid ends at x = 3 while Leaf is running: both pop, Root calls Leaf afresh
    assert ep.stacks == (("Root", "Mid", "Leaf"),) * 3 + (("Root", "Leaf"),) * 2
    assert ep.terminated and not ep.truncated
    names = [(c.subtask, c.start, c.end, c.ended_by) for c in ep.calls]
    assert names == [
        ("Root", 0, 5, "Root"),
        ("Mid", 0, 3, "Mid"),
        ("Leaf", 0, 3, "Mid"),
        ("Leaf", 3, 5, "Root"),
    ]
    root, mid, leaf1, leaf2 = ep.calls
    assert [(d.child, d.step, d.end_step, d.end_state.x) for d in root.decisions] == [
        ("Mid", 0, 3, 3),
        ("Leaf", 3, 5, 5),
    ]
    assert [(d.child, d.end_state.x) for d in mid.decisions] == [("Leaf", 3)]
    assert not leaf1.completed and leaf2.completed is False and mid.completed
    assert [c.parent for c in ep.calls] == [None, 0, 1, 0]
    assert ep.call_ids == ((0, 1, 2),) * 3 + ((0, 3),) * 2
    assert leaf2.path == ("Root", "Leaf") and leaf1.depth == 2
    # exact value: five steps of -1
    ref = -sum(0.9**k for k in range(5))
    assert ep.discounted_return(0.9) == pytest.approx(ref, abs=1e-12)
    ev = evaluate(g, corridor_policy(g), start="all")
    assert ev.values[0] == pytest.approx(ref, abs=1e-12)
    for x in range(5):
        assert ev.values[x] == pytest.approx(-sum(0.9**k for k in range(5 - x)), abs=1e-12)
    assert ev.values[5] == 0.0
    # nodes: (x, Root) for x = 0..4 from the starts; (1, Root>Mid>Leaf), (2, ...) inside; (4, Root>Leaf)
    assert ev.node_value(4, ("Root", "Leaf")) == pytest.approx(-1.0)
    assert ev.n_nodes == 5 + 2 + 1


def test_execution_errors() -> None:
    mdp, g = corridor()
    bad = TablePolicy(g, {"Root": lambda s: "Mid", "Mid": lambda s: "Leaf", "Leaf": lambda s: "right"})
    with pytest.raises(ExecutionError, match=r"'Root' called 'Mid' at State\(x=3\).*not callable"):
        execute(g, bad, 0)
    with pytest.raises(ExecutionError, match=r"not callable"):
        evaluate(g, bad)
    unknown = TablePolicy(g, {"Root": lambda s: "Leaf", "Leaf": lambda s: "up"})
    with pytest.raises(ExecutionError, match=r"'Leaf' has no child 'up'.*children: right, left"):
        execute(g, unknown, 0)
    with pytest.raises(ExecutionError, match="returned 3; expected a child name"):
        execute(g, TablePolicy(g, {"Root": lambda s: 3}), 0)
    loop = TablePolicy(g, {"Root": lambda s: "Leaf", "Leaf": lambda s: "left"})
    with pytest.raises(ExecutionError, match=r"max_steps=50.*Root > Leaf") as info:
        execute(g, loop, 2, max_steps=50)
    partial = info.value.episode  # type: ignore[attr-defined]
    assert partial.length == 50 and [s.x for s in partial.states[:4]] == [2, 1, 0, 0]
    assert all(c.ended_by is None for c in partial.calls)
    with pytest.raises(ModelTypeError, match=r"needs a hmdp.taskgraph.TaskGraph"):
        execute(mdp, loop, 0)
    with pytest.raises(ModelTypeError, match="HierarchicalPolicy"):
        execute(g, object(), 0)


def test_rng_must_be_a_generator_an_int_or_none(det) -> None:
    from hmdp import HMDPError, ModelError

    _, g, hs, _ = det
    for bad in ("x", 1.5, True, [1, 2], np.random.SeedSequence(0)):
        with pytest.raises(
            ModelTypeError, match=r"rng must be a numpy Generator, an int seed or None; got"
        ) as info:
            execute(g, hs.policy, rng=bad)
        assert isinstance(info.value, TypeError) and isinstance(info.value, HMDPError)
    with pytest.raises(ModelError, match=r"rng must be an int seed >= 0.*got -1"):
        execute(g, hs.policy, rng=-1)
    a = execute(g, hs.policy, rng=np.int64(5))  # the accepted kinds all run, and agree
    b = execute(g, hs.policy, rng=5)
    assert a.states == b.states
    assert execute(g, hs.policy, rng=None).length >= 0
    assert execute(g, hs.policy, rng=np.random.default_rng(5)).states == a.states


def test_undiscounted_policy_that_never_ends_is_refused() -> None:
    mdp, _ = corridor()
    mdp1 = mdp.replace(gamma=1.0)
    leaf = Subtask("Leaf", children=["right", "left"], terminates=lambda s: s.x == 5)
    g = TaskGraph(mdp1, Subtask("Root", children=[leaf], terminates=lambda s: False))
    good = TablePolicy(g, {"Root": lambda s: "Leaf", "Leaf": lambda s: "right"})
    assert evaluate(g, good, start=0).value == pytest.approx(-5.0, abs=1e-12)
    loop = TablePolicy(g, {"Root": lambda s: "Leaf", "Leaf": lambda s: "left" if s.x < 2 else "right"})
    assert evaluate(g, loop, start=3).value == pytest.approx(-2.0, abs=1e-12)  # never visits the loop
    with pytest.raises(ExecutionError, match=r"never ends from state State\(x=0\) under stack Root \(2 such"):
        evaluate(g, loop, start=0)


def test_episode_starting_in_a_root_terminal_state_is_empty() -> None:
    _, g = corridor()
    ep = execute(g, corridor_policy(g), 5)
    assert ep.length == 0 and ep.terminated and [s.x for s in ep.states] == [5] and ep.calls == ()


def test_unavailable_primitive_raises() -> None:
    space = FactoredSpace([("x", 3)])
    P = np.zeros((2, 3, 3))
    P[0, :, 2] = 1.0
    P[1] = np.eye(3)
    avail = np.array([[True, True], [False, True], [True, True]])
    mdp = TabularMDP.from_arrays(
        P,
        -np.ones((3, 2)),
        0.9,
        terminal=np.array([0, 0, 1], bool),
        space=space,
        available=avail,
        actions=["go", "wait"],
    )
    # state 1 can only wait (never terminates): this graph tests the executor, not the builder
    root = Subtask("Root", children=["go", "wait"], terminates=lambda s: False, must_terminate=False)
    g = TaskGraph(mdp, root)
    pol = TablePolicy(g, {"Root": lambda s: "go"})
    with pytest.raises(ExecutionError, match=r"action 'go' at State\(x=1\).*not available"):
        execute(g, pol, 1)
    with pytest.raises(ExecutionError, match="not available"):
        evaluate(g, pol, start=1)


# ---- Taxi: records, exact values ------------------------------------------------------------------


def test_taxi_episode_records(det) -> None:
    d, g, hs, flat = det
    ep = execute(g, hs.policy, rng=3)
    assert ep.terminated and ep.states[-1].passenger == ep.states[-1].destination
    assert ep.discounted_return(0.95) == pytest.approx(flat[ep.states[0].index], abs=1e-9)
    space = d.mdp.space
    for t, (st, stack, ids) in enumerate(zip(ep.states, ep.stacks, ep.call_ids, strict=False)):
        assert stack == ep.calls[ids[-1]].path  # the innermost frame's context
        assert stack[0] == "Root" and len(stack) >= 2
        if len(stack) == 3:
            assert stack[2].startswith("Nav(") and ep.actions[t] in ("north", "south", "east", "west")
        assert st.space == space
    for call in ep.calls:
        proj = g[call.subtask].projection
        for dec in call.decisions:
            assert dec.state == ep.states[dec.step]
            assert dec.end_state == ep.states[dec.end_step]
            assert dec.abstract_state == proj.project_state(dec.state)
            assert dec.abstract_state.space.names == g[call.subtask].abstraction
            assert dec.is_macro == (not g.is_primitive(dec.child))
            if not dec.is_macro:
                assert dec.end_step == dec.step + 1
        # decisions tile the call's time span
        steps = [(dec.step, dec.end_step) for dec in call.decisions]
        assert steps[0][0] == call.start and steps[-1][1] == call.end
        assert all(a[1] == b[0] for a, b in itertools.pairwise(steps))
        if call.parent is not None:
            assert call.path[:-1] == ep.calls[call.parent].path
    # Get then Put under the root; Nav(passenger's landmark) under Get
    root = ep.calls[0]
    assert [dd.child for dd in root.decisions][-1] == "Put"
    navs_under_get = [c for c in ep.calls if c.path[:2] == ("Root", "Get") and len(c.path) == 3]
    for c in navs_under_get:
        assert c.completed and c.subtask == f"Nav({ep.states[0].passenger})"


def test_same_seed_same_episode(rainy) -> None:
    _, g, hs, _ = rainy
    a = execute(g, hs.policy, rng=11)
    b = execute(g, hs.policy, rng=11)
    assert a.actions == b.actions and a.states == b.states and a.stacks == b.stacks
    c = execute(g, hs.policy, rng=np.random.default_rng(11))
    assert c.actions == a.actions
    others = {execute(g, hs.policy, rng=k).states for k in range(5)}
    assert len(others) > 1
    # a stochastic policy's choices are drawn with the same seed too
    noisy = MixturePolicy(g, hs.policy, eps=0.5)
    e1, e2 = execute(g, noisy, rng=4), execute(g, noisy, rng=4)
    assert e1.stacks == e2.stacks and e1.actions == e2.actions
    assert len({execute(g, noisy, rng=k).stacks for k in range(6)}) > 1


@pytest.mark.parametrize("which", ["det", "rainy"])
def test_exact_executed_value_equals_solver_and_flat(which, request) -> None:
    d, g, hs, flat = request.getfixturevalue(which)
    ev = evaluate(g, hs.policy, start="all")
    live = ~d.mdp.terminal
    # the executed value is the flat optimum at every non-terminal state (reachable or not) ...
    np.testing.assert_allclose(ev.values[live], flat[live], atol=1e-6, rtol=0)
    # ... and the solver's own value wherever an episode from mdp.initial can go
    reach = live & g.reachable
    np.testing.assert_allclose(ev.values[reach], hs.values[reach], atol=1e-8, rtol=0)
    assert ev.value == pytest.approx(float(d.mdp.initial @ flat), abs=1e-6)
    ev0 = evaluate(g, hs.policy)  # from mdp.initial only: a smaller chain, same values there
    start = d.mdp.initial > 0
    np.testing.assert_allclose(ev0.values[start], ev.values[start], atol=1e-10)
    assert np.isnan(ev0.values[~start]).all()
    assert ev0.n_nodes <= ev.n_nodes
    one = evaluate(g, hs.policy, start=d.mdp.space.state(17))
    assert one.value == pytest.approx(ev.values[17], abs=1e-10)


def test_exact_value_matches_monte_carlo(rainy) -> None:
    _, g, hs, _ = rainy
    ev = evaluate(g, hs.policy)
    n = 600
    returns = np.array([execute(g, hs.policy, rng=k).discounted_return(0.95) for k in range(n)])
    se = returns.std(ddof=1) / np.sqrt(n)
    assert abs(returns.mean() - ev.value) <= 4 * se, (returns.mean(), ev.value, se)


def test_stochastic_policy_exact_value(rainy) -> None:
    _, g, hs, _ = rainy
    pol = MixturePolicy(g, hs.policy, eps=0.3)
    ev = evaluate(g, pol)
    assert ev.value < evaluate(g, hs.policy).value
    n = 300
    returns = np.array([execute(g, pol, rng=k, max_steps=5000).discounted_return(0.95) for k in range(n)])
    se = returns.std(ddof=1) / np.sqrt(n)
    assert abs(returns.mean() - ev.value) <= 4 * se, (returns.mean(), ev.value, se)


def test_one_level_hierarchy_equals_flat_policy_evaluation() -> None:
    """Root with primitive children only: the chain is the flat chain; compare with policy_evaluation."""
    d = taxi.make(size=5, terminals=4, slip=0.2)
    g = TaskGraph(d.mdp, Subtask("Root", children=list(d.mdp.actions), terminates=lambda s: False))
    rng = np.random.default_rng(0)
    probs = rng.dirichlet(np.ones(6), size=d.mdp.n_states)

    class Flat(HierarchicalPolicy):
        deterministic = False

        def __init__(self) -> None:
            self.graph = g

        def probabilities(self, stack, state):
            s = d.mdp.state_index(state)
            return dict(zip(d.mdp.actions, probs[s], strict=True))

        def act(self, stack, state):
            raise NotImplementedError

    ev = evaluate(g, Flat(), start="all")
    ref = policy_evaluation(d.mdp, probs)
    live = ~d.mdp.terminal
    np.testing.assert_allclose(ev.values[live], ref[live], atol=1e-8)
    assert ev.n_nodes == int(live.sum())
    det_pi = rng.integers(0, 6, size=d.mdp.n_states)
    evd = evaluate(
        g,
        TablePolicy(g, {"Root": lambda s: d.mdp.actions[det_pi[s.index]]}),
        start="all",
        method="iterative",
        tol=1e-11,
    )
    np.testing.assert_allclose(evd.values[live], policy_evaluation(d.mdp, det_pi)[live], atol=1e-8)


# ---- environments ---------------------------------------------------------------------------------


def test_rollouts_in_gymnasiums_taxi_reach_the_optimal_return(det) -> None:
    gym = pytest.importorskip("gymnasium")
    _, g, hs, flat = det
    env = gym.make("Taxi-v4")
    for seed in range(25):
        ep = execute(g, hs.policy, env=env, rng=seed)
        s0 = env.reset(seed=seed)[0]
        assert ep.states[0].index == s0
        assert ep.terminated and not ep.truncated
        assert ep.discounted_return(0.95) == pytest.approx(flat[s0], abs=1e-9)
        assert ep.total_reward == pytest.approx(20 - (ep.length - 1), abs=1e-12)


def test_rollouts_in_rainy_gymnasium_taxi_match_exact_value(rainy) -> None:
    gym = pytest.importorskip("gymnasium")
    _, g, hs, flat = rainy
    env = gym.make("Taxi-v4", is_rainy=True)
    n = 300
    eps = [execute(g, hs.policy, env=env, rng=seed) for seed in range(n)]
    rets = np.array([e.discounted_return(0.95) for e in eps])
    ref = np.array([flat[e.states[0].index] for e in eps])  # the flat optimum of each start state
    se = (rets - ref).std(ddof=1) / np.sqrt(n)
    assert abs((rets - ref).mean()) <= 4 * se + 1e-12
    assert all(e.terminated or e.truncated for e in eps)


def test_execute_on_tabular_env_with_start_state(rainy) -> None:
    pytest.importorskip("gymnasium")
    from hmdp.envs import make_env

    d, g, hs, _ = rainy
    env = make_env(d.mdp, max_episode_steps=3)
    ep = execute(g, hs.policy, start_state=d.mdp.space.state(17), env=env, rng=0)
    assert ep.states[0].index == 17 and ep.length == 3 and ep.truncated and not ep.terminated
    assert all(c.ended_by is None for c in ep.calls)
    import gymnasium

    with pytest.raises(ExecutionError, match="start_state must be None"):
        execute(g, hs.policy, start_state=17, env=gymnasium.make("Taxi-v4"), rng=0)


def test_env_whose_spaces_do_not_match_the_model_is_refused(det) -> None:
    gym = pytest.importorskip("gymnasium")
    from hmdp import ModelError

    _, g, hs, _ = det
    lake = gym.make("FrozenLake-v1")
    with pytest.raises(
        ModelError,
        match=r"FrozenLakeEnv's observation space Discrete\(16\) does not match.*"
        r"500 states, 6 actions\); expected Discrete\(500\)",
    ):
        execute(g, hs.policy, env=lake, rng=0)
    wrong_actions = gym.make("Taxi-v4")
    wrong_actions.action_space = gym.spaces.Discrete(4)
    with pytest.raises(ModelError, match=r"action space Discrete\(4\) does not match"):
        execute(g, hs.policy, env=wrong_actions, rng=0)
    boxed = gym.make("Taxi-v4")
    boxed.observation_space = gym.spaces.Box(0, 1, shape=(2,))
    with pytest.raises(ModelTypeError, match="needs a Discrete observation space"):
        execute(g, hs.policy, env=boxed, rng=0)


def test_exact_gymnasium_model_drives_gymnasiums_env() -> None:
    """A graph on from_gymnasium's exact model (1000 states) executes in the 500-state env."""
    gym = pytest.importorskip("gymnasium")
    from hmdp.domains import taxi_graph
    from hmdp.envs import from_gymnasium

    env = gym.make("Taxi-v4")
    mdp = from_gymnasium(env, 0.95)
    assert mdp.n_states == 1000
    flat = value_iteration(mdp, tol=1e-10).values
    g = taxi_graph.build(mdp, taxi.landmarks(5, 4))
    hs = solve_hierarchy(g, abstraction=False)
    for seed in range(5):
        ep = execute(g, hs.policy, env=env, rng=seed)
        assert ep.terminated and ep.discounted_return(0.95) == pytest.approx(
            flat[ep.states[0].index], abs=1e-9
        )


def test_call_records_are_calls(det) -> None:
    _, g, hs, _ = det
    ep = execute(g, hs.policy, start_state=(0, 0, "Y", "B"))
    assert all(isinstance(c, Call) for c in ep.calls)
    assert [c.subtask for c in ep.calls] == ["Root", "Get", "Nav(Y)", "Put", "Nav(B)"]
    assert len(ep.calls_of("Nav(Y)")) == 1
    pairs = list(ep.decisions())
    assert sum(1 for c, dd in pairs if not dd.is_macro) == ep.length


def test_domain_task_graph_executes_like_ours(det) -> None:
    """taxi.make()'s own graph (hmdp.domains) gives the same executed values as the graph written here."""
    d, g, hs, _ = det
    ours = evaluate(g, hs.policy, start="all")
    theirs = evaluate(d.graph, solve_hierarchy(d.graph).policy, start="all")
    np.testing.assert_allclose(theirs.values, ours.values, atol=1e-9)
    ep = execute(d.graph, solve_hierarchy(d.graph).policy, start_state=(0, 0, "Y", "B"))
    assert [c.subtask for c in ep.calls] == ["Root", "Get", "Nav(Y)", "Put", "Nav(B)"]


def _interrupted_case(seed: int) -> tuple[TabularMDP, TaskGraph]:
    """A slippery 4 x 4 grid; Root -> [Mid, Leaf, east], Mid -> [Leaf, north], random terminal cells.

    Mid's terminal cells interrupt Leaf under Mid (but not under Root); Leaf has random
    pseudo-rewards. Different contexts, interruption, shaping: what the solver must model.
    """
    rng = np.random.default_rng(seed)
    n = 4
    space = FactoredSpace([("row", n), ("col", n)])
    moves = {"north": (-1, 0), "south": (1, 0), "east": (0, 1), "west": (0, -1)}
    cost = rng.uniform(-2, -0.5, size=(n, n))

    def step(s, a):
        out = []
        for b, p in [(a, 0.8)] + [(o, 0.2 / 3) for o in moves if o != a]:
            dr, dc = moves[b]
            r, c = min(max(s.row + dr, 0), n - 1), min(max(s.col + dc, 0), n - 1)
            out.append((p, (r, c), float(cost[s.row, s.col])))
        return out

    goal = (n - 1, n - 1)
    mdp = TabularMDP.from_step(space, list(moves), step, 0.9, terminal=lambda s: (s.row, s.col) == goal)
    mid_cells = {tuple(int(v) for v in x) for x in rng.integers(0, n, size=(3, 2))}
    leaf_cells = {tuple(int(v) for v in x) for x in rng.integers(0, n, size=(2, 2))} | {goal}
    bonus = {c: float(rng.normal()) for c in leaf_cells}
    leaf = Subtask(
        "Leaf",
        children=list(moves),
        terminates=lambda s: (s.row, s.col) in leaf_cells,
        pseudo_reward=lambda s: bonus.get((s.row, s.col), 0.0),
    )
    mid = Subtask("Mid", children=[leaf, "north"], terminates=lambda s: (s.row, s.col) in mid_cells)
    return mdp, TaskGraph(mdp, Subtask("Root", children=[mid, leaf, "east"], terminates=lambda s: False))


@pytest.mark.parametrize("seed", range(6))
def test_executed_value_equals_solver_with_interruptions(seed) -> None:
    mdp, g = _interrupted_case(seed)
    hs = solve_hierarchy(g)
    ev = evaluate(g, hs.policy, start="all")
    live = ~mdp.terminal
    np.testing.assert_allclose(ev.values[live], hs.values[live], atol=1e-9, rtol=0)
    # Leaf is solved in two contexts (alone, and interrupted by Mid's terminal cells)
    assert ("Root", "Mid", "Leaf") in hs.solutions and ("Root", "Leaf") in hs.solutions


def test_larger_slippery_taxi_executed_value_is_the_flat_optimum() -> None:
    d = taxi.make(size=10, terminals=4, slip=0.2)
    hs = solve_hierarchy(d.graph)
    flat = value_iteration(d.mdp, tol=1e-11).values
    ev = evaluate(d.graph, hs.policy)
    start = d.mdp.initial > 0
    np.testing.assert_allclose(ev.values[start], flat[start], atol=1e-8)
    np.testing.assert_allclose(ev.values[start], hs.values[start], atol=1e-10)
    assert ev.value == pytest.approx(float(d.mdp.initial @ flat), abs=1e-8)
