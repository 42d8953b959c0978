"""QA fixes in chirl.metrics, chirl._planning and chirl._maxent: input checks, no true-reward fallback, ties.

References: a dense numpy value iteration and policy evaluation with ties split by hand (EVD of a
learned reward), the flat optimum (planning the true leaf rewards), and exact pair counts.
"""

from __future__ import annotations

import numpy as np
import pytest

from chirl import CHIRLError, ContextHierarchy, LeafProblem
from chirl._errors import CHIRLTypeError, ConfigError, ContextError, DemonstrationError
from chirl._maxent import demo_statistics
from chirl._planning import evaluate_policy, plan
from chirl._problems import taskgraph_problems
from chirl.metrics import evd, hierarchical_evd, leaf_evd, nll, random_policy
from hmdp import TabularMDP, solvers
from hmdp.domains import taxi
from tests._chirl_helpers import taxi_features, taxi_graph
from tests.test_chirl_taxi import true_leaf_reward

MOVES = ((-1, 0), (1, 0), (0, 1), (0, -1))  # north, south, east, west


def grid(n: int = 3, terminal: tuple[int, ...] = (0, 8), gamma: float = 0.9, available=None) -> TabularMDP:
    """Deterministic n x n grid, four moves (walls keep the agent in place), the given terminal cells."""
    S = n * n
    P = np.zeros((4, S, S))
    for s in range(S):
        r, c = divmod(s, n)
        for a, (dr, dc) in enumerate(MOVES):
            P[a, s, min(max(r + dr, 0), n - 1) * n + min(max(c + dc, 0), n - 1)] = 1.0
    term = np.zeros(S, dtype=bool)
    term[list(terminal)] = True
    return TabularMDP.from_arrays(P, np.zeros((S, 4)), gamma, terminal=term, available=available)


def dense_P(mdp: TabularMDP) -> np.ndarray:
    S, A = mdp.n_states, mdp.n_actions
    return np.stack([mdp.transitions[np.arange(S) * A + a].toarray() for a in range(A)], axis=1)  # (S, A, S)


def dense_split_policy(mdp: TabularMDP, r: np.ndarray) -> np.ndarray:
    """Optimal policy of the state reward ``r`` by dense value iteration, ties (1e-8) split evenly."""
    P = dense_P(mdp)
    V = np.zeros(mdp.n_states)
    for _ in range(3000):
        V = np.where(mdp.terminal, r, r + mdp.gamma * (P @ V).max(axis=1))
    Q = r[:, None] + mdp.gamma * P @ V
    pi = (Q >= Q.max(axis=1, keepdims=True) - 1e-8 * (1 + np.abs(Q).max())).astype(float)
    return pi / pi.sum(axis=1, keepdims=True)


def dense_evd(mdp: TabularMDP, r_true: np.ndarray, pi: np.ndarray, nu0: np.ndarray) -> float:
    P = dense_P(mdp)
    S = mdp.n_states

    def value(policy: np.ndarray) -> np.ndarray:
        Ppi = mdp.gamma * np.einsum("sa,sat->st", policy, P)
        Ppi[mdp.terminal] = 0.0
        return np.linalg.solve(np.eye(S) - Ppi, r_true)

    v_star = np.zeros(S)
    for _ in range(3000):
        v_star = np.where(mdp.terminal, r_true, r_true + mdp.gamma * (P @ v_star).max(axis=1))
    return float(nu0 @ (v_star - value(pi)))


def leaf(mdp: TabularMDP, true_reward: np.ndarray, initial: np.ndarray | None = None) -> LeafProblem:
    ctx = ContextHierarchy({"goal": ["a"]}).contexts[0]
    return LeafProblem(
        ctx,
        mdp.to_smdp(),
        np.eye(mdp.n_states),
        ("north", "south", "east", "west"),
        true_reward=true_reward,
        initial=initial,
    )


# -- 1. demonstration pairs are checked against the leaf model ------------------------------------------


def test_demo_statistics_counts_valid_pairs_exactly():
    m = grid()
    states = [np.array([4, 1, 0]), np.array([4, 5]), np.array([3, 4, 7])]  # end state given or not
    actions = [np.array([0, 3]), np.array([2, 1]), np.array([2, 1])]
    st = demo_statistics(m, states, actions)
    ref = np.zeros((9, 4))
    for s, a in [(4, 0), (1, 3), (4, 2), (5, 1), (3, 2), (4, 1)]:
        ref[s, a] += 1
    np.testing.assert_array_equal(st.counts, ref)
    np.testing.assert_array_equal(st.mu, ref.sum(axis=1))
    assert st.n_pairs == 6 and st.n_segments == 3
    empty = demo_statistics(m, [], [])
    assert empty.n_pairs == 0 and not empty.counts.any()


def test_nll_refuses_an_out_of_range_action_instead_of_reading_another_pair():
    # the QA case: on a 4-action leaf, (state 5, action 7) was counted as (state 6, action 3)
    m = grid(4, terminal=(0,))
    r = np.random.default_rng(0).normal(size=16)
    with pytest.raises(
        DemonstrationError, match=r"segment 0, step 0: action 7 at state 5 is out of range \[0, 4\)"
    ):
        nll(m, r, ([np.array([5, 6])], [np.array([7])]))
    # the error names the segment and the step of the first bad pair
    with pytest.raises(DemonstrationError, match=r"segment 1, step 2: action -1 at state 9"):
        nll(m, r, ([np.array([5, 6]), np.array([1, 2, 9, 10])], [np.array([1]), np.array([1, 1, -1])]))
    assert nll(m, r, ([np.array([6, 7])], [np.array([3])])) > 0  # a valid pair still scores


@pytest.mark.parametrize("bad", [-3, 16, 50])
def test_states_out_of_range_raise_a_chirl_error(bad):
    m = grid(4, terminal=(0,))
    with pytest.raises(
        DemonstrationError, match=rf"segment 0, step 1: state {bad} is outside the leaf model \(16 states\)"
    ):
        demo_statistics(m, [np.array([5, bad, 6])], [np.array([2, 2])])


def test_pairs_at_terminal_states_and_unavailable_actions_are_refused():
    m = grid()
    # a demonstration never acts at a terminal state: its value is its reward (Demonstrations refuses it too)
    with pytest.raises(DemonstrationError, match="segment 0, step 1: state 0 is terminal"):
        nll(m, np.zeros(9), ([np.array([1, 0, 1])], [np.array([3, 1])]))
    # the end state of a segment may be terminal: it has no action
    assert demo_statistics(m, [np.array([1, 0])], [np.array([3])]).n_pairs == 1
    avail = np.ones((9, 4), dtype=bool)
    avail[4, 2] = False
    m2 = grid(available=avail)
    with pytest.raises(DemonstrationError, match="segment 0, step 0: action 2 is not available at state 4"):
        demo_statistics(m2, [np.array([4, 5])], [np.array([2])])


def test_misshapen_segments_raise_chirl_errors():
    m = grid()
    with pytest.raises(DemonstrationError, match="segment 0: 1 states for 2 actions"):
        demo_statistics(m, [np.array([4])], [np.array([0, 1])])
    with pytest.raises(DemonstrationError, match="segment 0: 4 states for 2 actions"):
        demo_statistics(m, [np.array([4, 1, 2, 3])], [np.array([0, 1])])
    with pytest.raises(CHIRLTypeError, match="segment 1: states must be integer indices; got dtype float64"):
        demo_statistics(m, [np.array([4, 1]), np.array([4.0, 5.0])], [np.array([0]), np.array([2])])
    with pytest.raises(DemonstrationError, match="segment 0: actions must be a 1-D index array"):
        demo_statistics(m, [np.array([4, 1])], [np.array([[0]])])
    with pytest.raises(CHIRLTypeError, match="DemoStatistics or a"):
        nll(m, np.zeros(9), "demos")
    stats = demo_statistics(grid(4, terminal=(0,)), [np.array([5, 6])], [np.array([2])])
    with pytest.raises(ConfigError, match="statistics of shape"):
        nll(m, np.zeros(9), stats)
    with pytest.raises(ConfigError, match="rewards is nan at state 2"):
        nll(m, np.where(np.arange(9) == 2, np.nan, 0.0), ([np.array([4, 1])], [np.array([0])]))


# -- 2. plan() never falls back to the true reward ------------------------------------------------------


@pytest.fixture(scope="module")
def taxi_setup():
    d = taxi.make()
    g = taxi_graph(d.mdp, d.landmarks)
    hs = solvers.solve_hierarchy(g)

    def feats(sub, states):
        return taxi_features(d.mdp.space, tuple(sub.abstraction), states, sub.terminal[states])

    probs = taskgraph_problems(g, feats, solution=hs)
    return d, g, hs, probs


def test_plan_refuses_contexts_without_a_learned_reward(taxi_setup):
    d, g, _, probs = taxi_setup
    # before the fix: plan(g, probs, {}) was the expert's MAXQ policy (EVD 0, success 1)
    with pytest.raises(
        ConfigError, match=r"no learned reward for context\(s\) 'Get', 'Get/Nav\(R\)'.*\(0 of 10 given\)"
    ):
        plan(g, probs, {})
    zero = {p.context: np.zeros(p.n_states) for p in probs}
    some = {c: r for c, r in zero.items() if c.label != "Put"}
    with pytest.raises(ConfigError, match=r"context\(s\) 'Put' \(9 of 10 given\)"):
        plan(g, probs, some)
    # problems that leave out a call path of the graph: that path would have used the true reward too
    part = [p for p in probs if p.context.label != "Put/Nav(B)"]
    with pytest.raises(ConfigError, match=r"call path\(s\) Root/Put/Nav\(B\) of the task graph"):
        plan(g, part, {p.context: zero[p.context] for p in part})
    # a full dict plans as before: the true leaf rewards give the flat optimum (EVD 0)
    res = plan(g, probs, {p.context: true_leaf_reward(d, p) for p in probs})
    e = hierarchical_evd(g, res.policy)
    flat = solvers.value_iteration(d.mdp, tol=1e-10).values
    assert e.raw == pytest.approx(0.0, abs=1e-8)
    assert e.optimal_value == pytest.approx(float(d.mdp.initial @ flat), abs=1e-8)
    # and so does a full dict of constant rewards, keyed by label (the constant-hierarchical null row)
    assert hierarchical_evd(g, plan(g, probs, {c.label: r - 1.0 for c, r in zero.items()}).policy).raw > 0


def test_plan_checks_each_reward(taxi_setup):
    _, g, _, probs = taxi_setup
    rewards = {p.context: np.zeros(p.n_states) for p in probs}
    get = next(p for p in probs if p.context.label == "Get")
    bad = dict(rewards)
    bad[get.context] = np.where(np.arange(get.n_states) == 3, np.nan, 0.0)
    with pytest.raises(ConfigError, match=r"context 'Get': reward is nan at leaf state 3"):
        plan(g, probs, bad)
    twice = {**rewards, "Get": rewards[get.context]}
    with pytest.raises(ContextError, match="'Get' is given twice"):
        plan(g, probs, twice)
    with pytest.raises(CHIRLTypeError, match="rewards must be a mapping"):
        plan(g, probs, [np.zeros(p.n_states) for p in probs])
    with pytest.raises(ConfigError, match="tol must be finite and > 0"):
        plan(g, probs, rewards, tol=-1.0)


def test_evaluate_policy_checks_its_arguments(taxi_setup):
    _, g, hs, _ = taxi_setup
    for kw, msg in [
        ({"episodes": -1}, r"episodes must be an int >= 1; got -1"),
        ({"episodes": 0}, r"episodes must be an int >= 1; got 0"),
        ({"episodes": 2.5}, r"episodes must be an int >= 1; got 2.5"),
        ({"episodes": True}, r"episodes must be an int >= 1; got True"),
        ({"max_steps": 0}, r"max_steps must be an int >= 1; got 0"),
        ({"start": 999}, r"start must be a state index in \[0, 500\); got 999"),
        ({"start": -1}, r"start must be a state index in \[0, 500\); got -1"),
        ({"start": 3.0}, r"start must be a state index in \[0, 500\); got 3.0"),
    ]:
        with pytest.raises(ConfigError, match=msg):
            evaluate_policy(g, hs.policy, **kw)
    rep = evaluate_policy(g, hs.policy, episodes=1, start=np.int64(7))
    assert rep.episodes == 1 and rep.success_rate == 1.0


# -- 3. the policy of a learned reward splits ties, as the tasks and plan() do ---------------------------


def test_leaf_evd_of_a_constant_reward_is_the_random_policys():
    m = grid(4, terminal=(0,))
    p = leaf(m, 5.0 * (np.arange(16) == 0))
    e = leaf_evd(p, np.zeros(16))  # every action ties: the uniform policy (first-action ties gave 1.205)
    r = evd(m, p.true_reward, policy=random_policy(m), initial=p.start_distribution())
    assert e.fraction == pytest.approx(1.0, abs=1e-12)
    assert e.raw == pytest.approx(r.raw, abs=1e-12)


@pytest.mark.parametrize("seed", range(3))
def test_evd_of_a_learned_reward_matches_dense_tie_split_reference(seed):
    m = grid()
    rng = np.random.default_rng(seed)
    r_true = np.where(np.arange(9) == 0, 5.0, rng.normal(scale=0.1, size=9))
    learned = np.where(m.terminal, 5.0, -1.0)  # both exits equally good: ties at the centre and corners
    pi = dense_split_policy(m, learned)
    assert (pi > 0).sum(axis=1).max() > 1  # the case has real ties
    nu0 = np.where(m.terminal, 0.0, 1.0) / 7
    e = evd(m, r_true, learned_reward=learned, initial=nu0)
    assert e.raw == pytest.approx(dense_evd(m, r_true, pi, nu0), abs=1e-8)


# -- 4. bad numbers are named, as chirl's errors ---------------------------------------------------------


def test_evd_names_non_finite_rewards_and_bad_policies():
    m = grid(4, terminal=(0,))
    r = 5.0 * (np.arange(16) == 0)
    pol = np.zeros(16, dtype=np.int64)
    with pytest.raises(ConfigError, match="true_reward is nan at state 3"):
        evd(m, np.where(np.arange(16) == 3, np.nan, r), policy=pol)
    rsa = np.zeros((16, 4))
    rsa[2, 1] = np.inf
    with pytest.raises(ConfigError, match="true_reward is inf at state 2, action 1"):
        evd(m, rsa, policy=pol)
    with pytest.raises(ConfigError, match="learned_reward is nan at state 5"):
        evd(m, r, learned_reward=np.where(np.arange(16) == 5, np.nan, 0.0))
    with pytest.raises(ConfigError, match=r"policy: policy\[\d+\] = 9 is not an action index"):
        evd(m, r, policy=np.full(16, 9))
    with pytest.raises(ConfigError, match="policy: "):
        evd(m, r, policy=np.full((16, 4), np.nan))
    with pytest.raises(ConfigError, match="tol must be finite and > 0"):
        evd(m, r, policy=pol, tol=float("nan"))
    p = leaf(m, r)
    with pytest.raises(ConfigError, match="context 'goal\\(a\\)': learned_reward is nan at state 0"):
        leaf_evd(p, np.full(16, np.nan))
    with pytest.raises(ConfigError, match="context 'goal\\(a\\)': true_reward is nan at state 4"):
        leaf_evd(leaf(m, np.where(np.arange(16) == 4, np.nan, r)), np.zeros(16))


def test_evd_start_weights_must_be_a_distribution():
    m = grid(4, terminal=(0,))
    r = 5.0 * (np.arange(16) == 0)
    pol = np.zeros(16, dtype=np.int64)
    with pytest.raises(ConfigError, match=r"initial must be a distribution; got weight -1\.0 at state 0"):
        evd(m, r, policy=pol, initial=-np.ones(16))
    with pytest.raises(
        ConfigError, match=r"initial must be a distribution \(sum 1\); its weights sum to 16.0"
    ):
        evd(m, r, policy=pol, initial=np.ones(16))
    with pytest.raises(ConfigError, match="initial is nan at state 1"):
        evd(m, r, policy=pol, initial=np.where(np.arange(16) == 1, np.nan, 1 / 16))
    # a leaf problem's start distribution is checked the same way (the QA case gave EVD -50.3)
    with pytest.raises(ConfigError, match="context 'goal\\(a\\)': initial must be a distribution"):
        leaf_evd(leaf(m, r, initial=-np.ones(16)), np.zeros(16))
    ok = evd(m, r, policy=pol, initial=np.full(16, 1 / 16))
    assert ok.raw >= 0


def test_every_error_here_is_a_chirl_error():
    m = grid()
    cases = [
        lambda: nll(m, np.zeros(9), ([np.array([4, 5])], [np.array([7])])),
        lambda: evd(m, np.full(9, np.nan), policy=np.zeros(9, dtype=np.int64)),
        lambda: evd(m, np.zeros(9), policy=np.full(9, 9)),
        lambda: leaf_evd(leaf(m, np.zeros(9)), np.full(9, np.inf)),
    ]
    for f in cases:
        with pytest.raises(CHIRLError):
            f()
