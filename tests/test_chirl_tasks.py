"""chirl.tasks: leak-free shared models, the absorbing learner model, null rows, EVD against dense numpy.

Every number the tasks report is checked against an independent dense reference where one is cheap
(GoalNav's 25 cells, Taxi's 500 flat states): the learner's absorbing model is rebuilt from the
task's dense transition tensor, planned by plain value iteration with ties split, and scored by a
linear solve on the task under its true reward.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st

from chirl import CHIRLError
from chirl._maxent import state_reward_model
from chirl._planning import optimal_policy
from chirl.features import IGNORE, OneHotFeatures
from chirl.tasks import (
    CONSTANTS,
    GoalNavTask,
    JctNavTask,
    TaskCache,
    TaxiTask,
    absorbing_model,
    make_task,
)
from hmdp import TabularMDP
from hmdp.solvers import soft_value_iteration, value_iteration
from tests.strategies import mdps


# ---- independent references ------------------------------------------------------------------------
def dense(mdp: TabularMDP) -> tuple[np.ndarray, np.ndarray]:
    """Dense transition tensor (A, S, S) and rewards (S, A) of a model."""
    S, A = mdp.n_states, mdp.n_actions
    T = mdp.transitions.toarray().reshape(S, A, S).transpose(1, 0, 2)
    return T, np.asarray(mdp.rewards)


def dense_values(mdp: TabularMDP, r_sa: np.ndarray, policy: np.ndarray | None, state_reward: bool):
    """V* (policy None) or V^pi (pi (S, A)), dense; state_reward: R(s) received in s, V(term) = R(s)."""
    T, _ = dense(mdp)
    S, A = mdp.n_states, mdp.n_actions
    g = mdp.gamma
    term = mdp.terminal
    end = r_sa[:, 0] if state_reward else np.zeros(S)
    if policy is None:
        M = T.transpose(1, 0, 2).reshape(S * A, S)  # row s*A + a
        v = np.zeros(S)
        for _ in range(5000):
            q = r_sa + g * (M @ v).reshape(S, A)
            nv = np.where(term, end, q.max(axis=1))
            if np.abs(nv - v).max() < 1e-13:
                break
            v = nv
        return nv
    P = np.einsum("sa,ast->st", policy, T)
    r = (policy * r_sa).sum(axis=1)
    P[term] = 0.0
    r = np.where(term, end, r)
    return np.linalg.solve(np.eye(S) - g * P, r)


def uniform(mdp: TabularMDP) -> np.ndarray:
    avail = np.asarray(mdp.available, dtype=float)
    avail[avail.sum(axis=1) == 0] = 1.0
    return avail / avail.sum(axis=1, keepdims=True)


def dense_absorbing(mdp: TabularMDP) -> np.ndarray:
    """The learner's model, dense (A, S, S) weights: gamma T, each terminal state a gamma self-loop."""
    T, _ = dense(mdp)
    W = mdp.gamma * T
    term = np.flatnonzero(mdp.terminal)
    W[:, term, :] = 0.0
    W[:, term, term] = mdp.gamma
    return W


def dense_greedy(W: np.ndarray, r: np.ndarray, rel: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    """Optimal policy (ties split evenly) and V* of a state reward on dense weights W (A, S, S)."""
    A, S, _ = W.shape
    M = W.transpose(1, 0, 2).reshape(S * A, S)
    v = np.zeros(S)
    for _ in range(20000):
        nv = (r[:, None] + (M @ v).reshape(S, A)).max(axis=1)
        if np.abs(nv - v).max() < 1e-13:
            break
        v = nv
    q = r[:, None] + (M @ nv).reshape(S, A)
    best = q.max(axis=1, keepdims=True)
    pi = (q >= best - rel * (1.0 + np.abs(q).max())).astype(np.float64)
    return pi / pi.sum(axis=1, keepdims=True), nv


# ---- fixtures ----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def taxi() -> TaxiTask:
    return TaxiTask()


@pytest.fixture(scope="module")
def taxi_trajs(taxi):
    return taxi.expert_trajectories(12, rng=1)


@pytest.fixture(scope="module")
def goalnav() -> GoalNavTask:
    return GoalNavTask()


@pytest.fixture(scope="module")
def jct() -> JctNavTask:
    return JctNavTask(seed=0, size=17)


# ---- 1. the absorbing model ------------------------------------------------------------------------
def test_absorbing_model_against_dense():
    rng = np.random.default_rng(3)
    S, A, g = 7, 3, 0.9
    P = rng.random((A, S, S)) * (rng.random((A, S, S)) < 0.5)
    P[:, np.arange(S), rng.integers(0, S, size=S)] += 0.1
    P /= P.sum(axis=2, keepdims=True)
    term = np.zeros(S, dtype=bool)
    term[[1, 5]] = True
    mdp = TabularMDP.from_arrays(
        [sp.csr_matrix(P[a]) for a in range(A)], rng.normal(size=(S, A)), g, terminal=term
    )
    m = absorbing_model(mdp)
    W = m.weight_matrix().toarray().reshape(S, A, S)
    Td, _ = dense(mdp)
    for s in range(S):
        for a in range(A):
            want = np.eye(S)[s] * g if term[s] else g * Td[a, s]
            np.testing.assert_allclose(W[s, a], want, atol=1e-15, err_msg=f"row ({s}, {a})")
    np.testing.assert_allclose(W.transpose(1, 0, 2), dense_absorbing(mdp), atol=1e-15)
    assert not m.terminal.any() and m.available.all()
    assert (np.asarray(m.rewards) == 0).all()
    # an explicit set of episode ends replaces mdp.terminal
    other = np.zeros(S, dtype=bool)
    other[0] = True
    W0 = absorbing_model(mdp, other).weight_matrix().toarray().reshape(S, A, S)
    np.testing.assert_allclose(W0[0], np.tile(np.eye(S)[0] * g, (A, 1)))
    np.testing.assert_allclose(W0[1], g * Td[:, 1], atol=1e-15)  # state 1 keeps its dynamics now
    with pytest.raises(CHIRLError, match=r"terminal must have shape \(7,\)"):
        absorbing_model(mdp, np.zeros(3, dtype=bool))
    # a state that is neither an end nor has an available action (a terminal state of mdp without
    # actions, left out of the given episode ends)
    avail = np.ones((S, A), dtype=bool)
    avail[5] = False
    no_act = TabularMDP.from_arrays(
        [sp.csr_matrix(P[a]) for a in range(A)], np.zeros((S, A)), g, terminal=term, available=avail
    )
    assert absorbing_model(no_act).available[5].all()  # an absorbing end may take every action
    with pytest.raises(CHIRLError, match="state 5 is neither an episode end"):
        absorbing_model(no_act, term & (np.arange(S) != 5))


@settings(max_examples=40, deadline=None)
@given(mdp=mdps(min_states=2, terminal=True, unavailable=False), c=st.floats(-5.0, 5.0))
def test_absorbing_model_constant_reward_is_uniform(mdp, c):
    m = absorbing_model(mdp)
    S, A = mdp.n_states, mdp.n_actions
    res = soft_value_iteration(m, rewards=np.full(S, c), tol=1e-10, max_iter=100_000)
    want = (c + np.log(A)) / (1.0 - mdp.gamma)
    np.testing.assert_allclose(res.values, want, rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(res.policy, np.full((S, A), 1.0 / A), atol=1e-7)
    # the hard planner splits the ties into the same uniform policy
    np.testing.assert_allclose(optimal_policy(m, np.full(S, c)), np.full((S, A), 1.0 / A), atol=1e-12)


# ---- 2. the null-row invariant, per domain and per pipeline -----------------------------------------
NULL_CASES = [
    ("goalnav", "flat"),
    ("goalnav", "abstract"),
    ("jct", "flat"),
    ("jct", "abstract"),
    ("taxi", "flat"),
]


@pytest.mark.parametrize(("name", "kind"), NULL_CASES)
def test_constant_rewards_score_exactly_random(request, name, kind):
    task = request.getfixturevalue(name)
    rand = task.evaluate_random(episodes=0)
    assert rand.evd > 0 and rand.evd_fraction == pytest.approx(1.0, abs=1e-12)
    for c in CONSTANTS:
        rewards = task.constant_rewards(kind, c)
        assert set(rewards) == {p.context.label for p in task.problems(kind)}
        ev = task.evaluate(rewards, kind, episodes=0)
        assert ev.evd == pytest.approx(rand.evd, abs=1e-9), (name, kind, c)
        assert ev.evd_random == pytest.approx(rand.evd, abs=1e-9)
        assert abs(ev.evd_fraction - 1.0) <= 1e-9, (name, kind, c, ev.evd_fraction)
        assert ev.evd >= 0.5 * rand.evd
        assert ev.episodes == 0 and np.isnan(ev.success_rate)
        # the policy itself is uniform at every state where the episode goes on
        live = ~task.mdp.terminal
        if name == "taxi":
            pol = task.flat_policy(rewards)[None]
        else:
            pol = task.policies(rewards, kind)
        np.testing.assert_allclose(pol[:, live], np.broadcast_to(uniform(task.mdp)[live], pol[:, live].shape))


@pytest.mark.parametrize(("name", "kind"), [c for c in NULL_CASES if c[0] != "taxi"])
def test_constant_rewards_execute_as_random(request, name, kind):
    task = request.getfixturevalue(name)
    rand = task.evaluate_random(episodes=200, rng=5)
    for c in CONSTANTS:
        ev = task.evaluate(task.constant_rewards(kind, c), kind, episodes=200, rng=5)
        assert ev.success_rate == rand.success_rate and ev.mean_return == rand.mean_return, (c, kind)
        assert ev.episodes == 200
    if name == "goalnav":  # an episode ends at the first landmark it reaches, one of four
        assert 0.1 <= rand.success_rate <= 0.45


def test_taxi_constant_hierarchical_solves_taxi(taxi):
    """The termination predicates alone solve Taxi: constant -1 leaves through the task graph deliver."""
    rand = taxi.evaluate_random(episodes=0)
    trials = {
        c: taxi.evaluate(taxi.constant_rewards("abstract", c), "abstract", episodes=0) for c in CONSTANTS
    }
    assert min(trials, key=lambda c: trials[c].evd) == -1.0  # the null row's pick
    ev = taxi.evaluate(taxi.constant_rewards("abstract", -1.0), "abstract", episodes=200, rng=0)
    assert ev.success_rate >= 0.95
    assert ev.evd == pytest.approx(trials[-1.0].evd, abs=1e-12)
    assert 5.0 < ev.evd < 10.0 and ev.evd_fraction < 0.15  # 7.08 of random's 77.3
    assert rand.evd == pytest.approx(77.34, abs=0.05)
    # +1 leaves never end a call: worse than random
    assert trials[1.0].evd > rand.evd


# ---- 3. leak-free shared models ----------------------------------------------------------------------
def test_goalnav_contexts_share_one_model(goalnav):
    probs = goalnav.problems("abstract")
    assert [p.context.label for p in probs] == [f"destination({d})" for d in "RGYB"]
    assert goalnav.problems("flat") is probs and goalnav.problems("full") is probs
    m = probs[0].model
    assert all(p.model is m for p in probs) and all(p.features is probs[0].features for p in probs)
    assert not m.terminal.any() and m.available.all()
    np.testing.assert_allclose(
        m.weight_matrix().toarray(), dense_absorbing(goalnav.mdp).transpose(1, 0, 2).reshape(100, 25)
    )
    mdp = goalnav.mdp
    assert mdp.n_states == 25 and np.flatnonzero(mdp.terminal).tolist() == [0, 4, 20, 23]
    # the domain's own views differ only in the reward: same dynamics, same episode ends
    for d, v in goalnav.views.items():
        assert (v.mdp.transitions != mdp.transitions).nnz == 0, d
        np.testing.assert_array_equal(v.mdp.terminal, mdp.terminal)
        assert np.flatnonzero(v.state_reward).size == 1 and v.state_reward.max() == 5.0
    for p in probs:
        np.testing.assert_allclose(p.initial, (~mdp.terminal) / 21.0)
        assert p.features.shape == (25, 25)


def test_jctnav_contexts_share_one_model(jct):
    probs = jct.problems("abstract")
    assert len(probs) == 6 and jct.problems("flat") is probs
    m = probs[0].model
    assert all(p.model is m for p in probs) and not m.terminal.any()
    assert all(p.features.shape == (jct.mdp.n_states, 36) for p in probs)
    d = jct.domain
    g = jct.mdp.gamma
    for k, p in enumerate(probs):
        want = np.where(jct.mdp.terminal, (1 - g) * d.reward(k), d.reward(k))
        np.testing.assert_allclose(p.true_reward, want)
        np.testing.assert_array_equal(p.initial, d.initial(k))
    assert jct.hyperparameters["lr"] == 5e-2 and jct.hyperparameters["l1"] == 2.0


# ---- 4. true rewards in the absorbing parametrisation ------------------------------------------------
def test_goalnav_true_rewards_in_the_absorbing_parametrisation(goalnav):
    mdp = goalnav.mdp
    W = dense_absorbing(mdp)
    for p, v in zip(goalnav.problems(), goalnav.views.values(), strict=True):
        goal = np.flatnonzero(v.state_reward)
        assert np.flatnonzero(p.true_reward).tolist() == goal.tolist()
        assert p.true_reward[goal] == pytest.approx((1 - mdp.gamma) * 5.0)
        # an absorbing end worth (1 - gamma) R per step is worth R: the task's V*, everywhere
        _, v_abs = dense_greedy(W, p.true_reward)
        r_sa = np.repeat(v.state_reward[:, None], mdp.n_actions, axis=1)
        np.testing.assert_allclose(v_abs, dense_values(mdp, r_sa, None, state_reward=True), atol=1e-9)


@pytest.mark.parametrize("name", ["goalnav", "jct"])
def test_true_rewards_plan_into_the_expert(request, name):
    task = request.getfixturevalue(name)
    ev = task.evaluate_expert(episodes=200, rng=0)
    assert abs(ev.evd) < 1e-6 and ev.success_rate >= 0.95
    assert ev.evd_random > 1.0 and ev.optimal_value > ev.policy_value - 1e-6
    pols = np.stack([optimal_policy(p.model, p.true_reward) for p in task.problems()])
    np.testing.assert_array_equal(pols, task.policies(task.true_rewards()))


def test_taxi_expert_evaluation_and_random_evd(taxi):
    ev = taxi.evaluate_expert(episodes=30)
    # pinned loosely: 0.1448 under slip 0.2 (the Get leaf detours once, see the xfail tests below)
    assert 0.1 < ev.evd < 0.2 and ev.evd < 0.5 and ev.success_rate == 1.0
    assert maxq_evd(taxi) < 1e-8  # the MAXQ expert the demonstrations come from is flat-optimal
    # independent dense reference: optimal and uniform-random values on the flat task
    mdp = taxi.mdp
    _, R = dense(mdp)
    v_star = dense_values(mdp, R, None, state_reward=False)
    v_rand = dense_values(mdp, R, uniform(mdp), state_reward=False)
    assert ev.optimal_value == pytest.approx(float(mdp.initial @ v_star), abs=1e-7)
    assert ev.evd_random == pytest.approx(float(mdp.initial @ (v_star - v_rand)), rel=1e-7)
    # a bad reward: Get prefers never to pick up -> far from optimal, never delivers
    bad = {label: -r if label == "Get" else r for label, r in taxi.true_rewards().items()}
    ev_bad = taxi.evaluate(bad, episodes=5)
    assert ev_bad.evd > 1.0 and ev_bad.success_rate == 0.0
    with pytest.raises(CHIRLError, match="no learned reward for context"):
        taxi.evaluate({"Get": taxi.true_rewards()["Get"]})
    with pytest.raises(CHIRLError, match=r"reward of context 'Get' must have shape \(\d+,\)"):
        taxi.evaluate({**taxi.true_rewards(), "Get": np.zeros(3)})
    with pytest.raises(CHIRLError, match="flat rewards are planned on the flat MDP"):
        taxi.plan(taxi.constant_rewards("flat", 0.0), "flat")


def maxq_evd(taxi: TaxiTask) -> float:
    """EVD of the task's own MAXQ solution (the expert), exact."""
    from chirl.metrics import evd
    from hmdp.execution import evaluate as exact_value

    return evd(taxi.mdp, values=np.nan_to_num(exact_value(taxi.graph, taxi.solution.policy).values)).raw


def maxq_choices_not_optimal(taxi: TaxiTask, p) -> np.ndarray:
    """Rows where the MAXQ expert's strict choice is not optimal under the leaf's true reward."""
    vi = value_iteration(state_reward_model(p.model, p.true_reward), tol=1e-12)
    sol = p.solution
    n = np.asarray(sol.states).shape[0]
    q = np.asarray(vi.q)[:n]
    pol = np.asarray(sol.policy)
    # where the MAXQ choice is strict (no tie in the task's own Q), the leaf reward should make it optimal
    mq = np.asarray(sol.q)
    srt = np.sort(mq, axis=1)
    strict = srt[:, -1] - srt[:, -2] > 1e-6 if mq.shape[1] > 1 else np.ones(n, bool)
    assert strict.sum() >= 4
    return np.flatnonzero(strict & (q[np.arange(n), pol] < q.max(axis=1) - 1e-9))


def test_taxi_true_leaf_rewards_make_the_maxq_expert_optimal(taxi):
    for p in taxi.problems("abstract"):
        assert set(np.unique(p.true_reward[~p.model.terminal])) == {-1.0}
        if p.subtask != "Get":  # Get: the xfail test below
            assert maxq_choices_not_optimal(taxi, p).size == 0, p.context.label
    put = {p.context.label: p for p in taxi.problems("abstract")}["Put"]
    exits = put.model.terminal
    cols = taxi.space.decode(put.representatives[exits])
    pas, dst = cols[:, 2], cols[:, 3]
    np.testing.assert_array_equal(put.true_reward[exits], np.where(pas == dst, 20.0, -10.0))


GET_DETOUR = (
    "chirl.tasks.taxi true leaf reward of Get (-1 per active state, paid once per macro call) is not "
    "the MAXQ expert's: at (row 4, col 4, passenger B) the expert calls Nav(B) but the leaf Q prefers "
    "the longer Nav(Y) (-1.9152 > -1.9322: a longer call discounts the negative rest more), so "
    "evaluate_expert's EVD is 0.1448, not 0 (the MAXQ expert's own EVD is 9e-11; slip 0 gives 0)"
)


@pytest.mark.xfail(strict=True, reason=GET_DETOUR)
def test_taxi_true_get_reward_makes_the_maxq_expert_optimal(taxi):
    get = {p.context.label: p for p in taxi.problems("abstract")}["Get"]
    assert maxq_choices_not_optimal(taxi, get).size == 0


@pytest.mark.xfail(strict=True, reason=GET_DETOUR)
def test_taxi_true_leaf_rewards_plan_into_the_expert(taxi):
    assert taxi.evaluate_expert(episodes=0).evd < 1e-6


# ---- 5. EVD against a dense reference ------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("noise", [0.05, 1.0])
def test_goalnav_evd_against_dense_reference(goalnav, seed, noise):
    mdp = goalnav.mdp
    rng = np.random.default_rng(seed)
    rewards = {p.context.label: p.true_reward + noise * rng.normal(size=25) for p in goalnav.problems()}
    ev = goalnav.evaluate(rewards, "abstract", episodes=0)
    W = dense_absorbing(mdp)
    nu = (~mdp.terminal) / (~mdp.terminal).sum()
    rows = []
    for r, v in zip(rewards.values(), goalnav.views.values(), strict=True):
        pi, _ = dense_greedy(W, r)
        r_sa = np.repeat(v.state_reward[:, None], mdp.n_actions, axis=1)
        v_star = dense_values(mdp, r_sa, None, state_reward=True)
        v_pi = dense_values(mdp, r_sa, pi, state_reward=True)
        v_rand = dense_values(mdp, r_sa, uniform(mdp), state_reward=True)
        rows.append([nu @ (v_star - v_pi), nu @ (v_star - v_rand), nu @ v_star, nu @ v_pi])
    raw, rand, opt, val = np.mean(rows, axis=0)
    assert ev.evd == pytest.approx(raw, rel=1e-8, abs=1e-10)
    assert ev.evd_random == pytest.approx(rand, rel=1e-8)
    assert ev.optimal_value == pytest.approx(opt, rel=1e-8)
    assert ev.policy_value == pytest.approx(val, rel=1e-8, abs=1e-10)
    assert ev.evd_fraction == pytest.approx(raw / rand, rel=1e-8, abs=1e-10)
    assert ev.evd_normalized == pytest.approx(raw / 5.0, rel=1e-8, abs=1e-10)  # sum |R*| = 5 per context
    if noise == 1.0:
        assert ev.evd > 0.05  # a reward that is mostly noise plans into a poor policy


@pytest.mark.parametrize("seed", [0, 1])
def test_taxi_flat_evd_against_dense_reference(taxi, seed):
    mdp = taxi.mdp
    rng = np.random.default_rng(seed)
    r = rng.normal(size=mdp.n_states)
    label = taxi.flat_hierarchy.contexts[0].label
    ev = taxi.evaluate({label: r}, "flat", episodes=0)
    pi, _ = dense_greedy(dense_absorbing(mdp), r)
    np.testing.assert_allclose(taxi.flat_policy({label: r}), pi, atol=1e-12)
    _, R = dense(mdp)
    v_star = dense_values(mdp, R, None, state_reward=False)
    v_pi = dense_values(mdp, R, pi, state_reward=False)
    nu = mdp.initial
    assert ev.evd == pytest.approx(float(nu @ (v_star - v_pi)), rel=1e-8)
    assert ev.policy_value == pytest.approx(float(nu @ v_pi), rel=1e-8)
    assert ev.optimal_value == pytest.approx(float(nu @ v_star), rel=1e-8)
    assert ev.evd > 1.0


# ---- 6. Taxi under the paper's rules ------------------------------------------------------------------
def test_taxi_rules_features_and_leaves(taxi):
    assert taxi.domain.params["rules"] == "dietterich" and taxi.domain.params["slip"] == 0.2
    space = taxi.space
    states = np.arange(taxi.mdp.n_states)
    codes = space.decode(states)
    ff = taxi.flat_features()
    assert ff.shape == (500, 23 + 2) and len(taxi.feature_names) == 23
    np.testing.assert_array_equal(ff[:, :23], OneHotFeatures(space)(states))
    taxi_value = space.variable("passenger").values.index("taxi")
    aboard = codes[:, space.position("passenger")] == taxi_value
    np.testing.assert_array_equal(ff[:, 23], ~aboard)  # Get: the passenger waits
    np.testing.assert_array_equal(ff[:, 24], aboard)  # Put: aboard
    (flat,) = taxi.problems("flat")
    assert flat.n_states == 500 and flat.n_actions == 6 and not flat.model.terminal.any()
    np.testing.assert_array_equal(flat.features, ff)
    np.testing.assert_allclose(
        flat.model.weight_matrix().toarray(), dense_absorbing(taxi.mdp).transpose(1, 0, 2).reshape(3000, 500)
    )
    sizes = {p.context.label: (p.n_states, int(p.model.terminal.sum())) for p in taxi.problems("abstract")}
    assert len(sizes) == 10
    for label, (n, exits) in sizes.items():
        want = (25, 1) if "Nav" in label else (104, 4)  # Nav 24 + 1 exit; Get, Put 100 + 4 exits
        assert (n, exits) == want, label
    with pytest.raises(CHIRLError, match="unknown kind of leaf problems 'tiny'"):
        taxi.problems("tiny")


def test_taxi_leaf_features_ignore_the_abstracted_variables(taxi):
    abs_ = {p.context.label: p for p in taxi.problems("abstract")}
    assert list(abs_) == [c.label for c in taxi.hierarchy.contexts]
    space = taxi.space
    names = taxi.feature_names
    ign = {n: names.index(f"{n}={IGNORE}") for n in space.names}
    for label, p in abs_.items():
        kept = set(p.solution.projection.kept)
        for n in space.names:
            assert (p.features[:, ign[n]] == 1).all() == (n not in kept), (label, n)
        np.testing.assert_array_equal(p.features, taxi.encoder(p.representatives, keep=tuple(kept)))
    assert abs_["Get/Nav(R)"].features.shape == (25, 23)
    full = taxi.problems("full")
    assert all((p.features[:, list(ign.values())] == 0).all() for p in full)  # nothing ignored


def test_taxi_expert_trajectories_reach_the_goal_with_labels(taxi, taxi_trajs):
    mdp = taxi.mdp
    assert taxi_trajs.reached.all() and len(taxi_trajs) == 12
    for st_, ac, lab, stk in zip(
        taxi_trajs.states, taxi_trajs.actions, taxi_trajs.labels, taxi_trajs.stacks, strict=True
    ):
        assert st_.shape[0] == ac.shape[0] + 1 and mdp.terminal[st_[-1]] and not mdp.terminal[st_[:-1]].any()
        assert mdp.initial[st_[0]] > 0
        for t in range(ac.shape[0]):  # each step is a possible transition of the model
            assert mdp.transitions[st_[t] * 6 + ac[t], st_[t + 1]] > 0
            assert lab[t] == "/".join(stk[t][1:])
            assert (mdp.actions[ac[t]] in ("pickup", "dropoff")) == (not lab[t].endswith(")"))
    again = taxi.expert_trajectories(12, rng=1)
    assert all((a == b).all() for a, b in zip(again.states, taxi_trajs.states, strict=True))


def test_taxi_demonstrations_of_each_kind(taxi, taxi_trajs):
    steps = taxi_trajs.n_pairs
    flat = taxi.demonstrations(taxi_trajs, "flat")
    label = taxi.flat_hierarchy.contexts[0].label
    # whole episodes: one segment per trajectory, every step under the one flat context
    assert len(flat) == len(taxi_trajs) == flat.n_trajectories
    assert flat.n_pairs() == flat.n_pairs(label) == steps
    for seg, st_, ac in zip(flat, taxi_trajs.states, taxi_trajs.actions, strict=True):
        np.testing.assert_array_equal(seg.states, st_)
        np.testing.assert_array_equal(seg.actions, ac)
    by_label: dict[str, int] = {}
    for lab in taxi_trajs.labels:
        for x in lab:
            by_label[x] = by_label.get(x, 0) + 1
    for kind in ("abstract", "full"):
        demos = taxi.demonstrations(taxi_trajs, kind)
        for lab, n in by_label.items():
            if "Nav" in lab:
                assert demos.n_pairs(lab) == n  # primitive moves
        # Get: one macro pair per Nav call under Get, plus the pickup
        nav_calls = sum(
            sum(
                1
                for t in range(len(s))
                if s[t][1:2] == ("Get",) and len(s[t]) == 3 and (t == 0 or s[t - 1] != s[t])
            )
            for s in taxi_trajs.stacks
        )
        assert demos.n_pairs("Get") == nav_calls + len(taxi_trajs)
    with pytest.raises(CHIRLError, match="need the call stacks"):
        taxi.demonstrations(replace(taxi_trajs, stacks=None), "abstract")


# ---- GoalNav and JctNav experts ------------------------------------------------------------------------
def test_goalnav_expert_and_demonstrations(goalnav):
    tr = goalnav.expert_trajectories(40, rng=0)
    mdp = goalnav.mdp
    assert tr.reached.mean() >= 0.9 and tr.stacks is None
    for i, (st_, lab) in enumerate(zip(tr.states, tr.labels, strict=True)):
        dest = "RGYB"[i % 4]  # the contexts in turn
        assert set(lab) == {f"destination({dest})"} and len(lab) == st_.shape[0] - 1
        assert mdp.terminal[st_[-1]] and not mdp.terminal[st_[:-1]].any()
        assert tr.reached[i] == (goalnav.views[dest].state_reward[st_[-1]] > 0)
    for kind in ("abstract", "flat"):
        demos = goalnav.demonstrations(tr, kind)
        assert demos.n_pairs() == tr.n_pairs and demos.n_trajectories == 40
    with pytest.raises(CHIRLError, match="n must be an int >= 1"):
        goalnav.expert_trajectories(0)


def test_jctnav_expert_trajectories(jct):
    tr = jct.expert_trajectories(12, rng=0)
    assert tr.reached.mean() >= 0.9
    assert jct.demonstrations(tr).n_pairs() == tr.n_pairs


# ---- 7. OneHotFeatures -------------------------------------------------------------------------------
def test_one_hot_features(taxi):
    space = taxi.space
    enc = OneHotFeatures(space)
    idx = np.arange(space.size)
    codes = space.decode(idx)
    sizes = [space.variable(n).size for n in space.names]
    assert sizes == [5, 5, 5, 4] and enc.n_features == 23
    names = enc.names
    assert len(names) == 23 and names[:6] == (*(f"row={i}" for i in range(5)), f"row={IGNORE}")
    assert names[16] == "passenger=taxi" and names[-1] == f"destination={IGNORE}"
    full = enc(idx)
    assert full.shape == (500, 23) and (full.sum(axis=1) == 4).all()
    offsets = np.cumsum([0] + [s + 1 for s in sizes[:-1]])
    ign = [o + s for o, s in zip(offsets, sizes, strict=True)]
    for j in range(4):
        assert (full[idx, offsets[j] + codes[:, j]] == 1).all()
    assert (full[:, ign] == 0).all()
    nav = enc(idx, keep=("row", "col"))
    assert (nav[:, ign[2]] == 1).all() and (nav[:, ign[3]] == 1).all() and (nav[:, ign[:2]] == 0).all()
    assert (nav[:, offsets[2] : ign[2]] == 0).all() and (nav.sum(axis=1) == 4).all()
    same = np.flatnonzero((codes[:, 0] == 2) & (codes[:, 1] == 3))  # IGNORE erases the dropped variables
    assert (nav[same] == nav[same[0]]).all()
    get = enc(idx, keep=["row", "col", "passenger"])
    assert (get[:, ign[3]] == 1).all() and (get[:, ign[2]] == 0).all()
    sub = OneHotFeatures(space, ["col", "row"])
    assert sub.n_features == 12 and sub.names[0] == "col=0"
    np.testing.assert_array_equal(sub(idx), np.concatenate([full[:, 6:12], full[:, 0:6]], axis=1))
    with pytest.raises(CHIRLError, match="not the string 'row'"):
        enc(idx, keep="row")
    with pytest.raises(CHIRLError, match="keep names unknown state variable"):
        enc(idx, keep=["row", "speed"])
    with pytest.raises(CHIRLError, match="unknown state variable"):
        OneHotFeatures(space, ["row", "speed"])
    with pytest.raises(CHIRLError, match=r"needs an hmdp\.FactoredSpace"):
        OneHotFeatures(object())


# ---- 8. LearnedPolicy with ties ------------------------------------------------------------------------
def _leaf_q(smdp, r: np.ndarray) -> np.ndarray:
    """Dense Q of a state reward on a leaf SMDP (terminal value r), -inf where unavailable."""
    S, A = smdp.n_states, smdp.n_actions
    M = smdp.weight_matrix().toarray()
    avail = np.asarray(smdp.available, dtype=bool)
    v = np.zeros(S)
    for _ in range(20000):
        q = np.where(avail, r[:, None] + (M @ v).reshape(S, A), -np.inf)
        nv = np.where(smdp.terminal, r, q.max(axis=1, initial=-np.inf))
        if np.abs(nv - v).max() < 1e-13:
            break
        v = nv
    return np.where(avail, r[:, None] + (M @ nv).reshape(S, A), -np.inf)


def test_constant_leaf_rewards_plan_a_stochastic_policy(taxi):
    res = taxi.plan(taxi.constant_rewards("abstract", 0.0))
    assert res.policy.deterministic is False
    space = taxi.space
    s = space.index((2, 2, "G", "B"))  # not at R, the passenger waiting at G
    probs = res.policy.probabilities(("Root", "Get", "Nav(R)"), s)
    assert len(probs) >= 2 and set(probs) <= {"south", "north", "east", "west"}
    assert sum(probs.values()) == pytest.approx(1.0)
    assert max(probs.values()) - min(probs.values()) < 1e-12  # split evenly


def test_true_leaf_rewards_plan_greedy_where_unique(taxi):
    res = taxi.plan(taxi.true_rewards())
    by_path = {p.path: p for p in taxi.problems()}
    for path, pol in res.leaf_policies.items():
        p = by_path[path]
        smdp = res.solution.solutions[path].smdp
        live = ~smdp.terminal
        q = _leaf_q(smdp, p.true_reward)
        np.testing.assert_allclose(
            res.leaf_values[path], np.where(live, q.max(axis=1), p.true_reward), atol=1e-8
        )
        srt = np.sort(np.where(live[:, None], q, 0.0), axis=1)
        gap = srt[:, -1] - srt[:, -2]
        unique = live & (gap > 1e-6)
        assert unique.sum() >= 4, path
        best = q.argmax(axis=1)
        np.testing.assert_array_equal(pol[unique], np.eye(pol.shape[1])[best[unique]], err_msg=str(path))
        tied = live & (gap < 1e-10)
        for x in np.flatnonzero(tied):  # exact ties: split evenly
            top = q[x] >= q[x].max() - 1e-10
            np.testing.assert_allclose(pol[x], top / top.sum())
    # every live row of every leaf is greedy at a unique best (checked above), so the executor can run it
    # deterministically; an unused exit row must not make the policy stochastic
    s = taxi.space.index((2, 2, "G", "B"))
    probs = res.policy.probabilities(("Root", "Get", "Nav(G)"), s)
    assert len(probs) == 1


def test_true_leaf_rewards_plan_a_deterministic_policy(taxi):
    assert taxi.plan(taxi.true_rewards()).policy.deterministic is True


# ---- 9. make_task and TaskCache ----------------------------------------------------------------------
def test_make_task_and_cache():
    with pytest.raises(CHIRLError, match="unknown task 'chess'; tasks: goalnav, jctnav, taxi"):
        make_task("chess")
    with pytest.raises(CHIRLError, match="task 'goalnav' has no option map_seed; options: size, slip, gamma"):
        make_task("goalnav", map_seed=1)
    with pytest.raises(CHIRLError, match="task 'taxi' has no option episodes"):
        make_task("taxi", episodes=3)
    assert isinstance(make_task("goalnav", slip=None), GoalNavTask)  # None options are dropped
    cache = TaskCache()
    a = cache.get("goalnav", size=5)
    assert cache.get("goalnav", size=5) is a and cache.get("goalnav", size=5, slip=None) is a
    b = cache.get("goalnav", size=5, slip=0.1)
    assert b is not a and len(cache) == 2
    j = cache.get("jctnav", size=17, map_seed=1)
    assert cache.get("jctnav", map_seed=1, size=17) is j and isinstance(j, JctNavTask) and len(cache) == 3
    with pytest.raises(CHIRLError, match="unknown task"):
        cache.get("chess")


def test_evaluation_as_dict_and_argument_errors(goalnav):
    ev = goalnav.evaluate_random(episodes=4, rng=0)
    d = ev.as_dict()
    assert d["episodes"] == 4 and isinstance(d["episodes"], int) and d["max_steps"] == 200
    assert d["evd"] == ev.evd and isinstance(d["success_rate"], float)
    with pytest.raises(CHIRLError, match="episodes must be an int >= 0"):
        goalnav.evaluate_random(episodes=-1)
    with pytest.raises(CHIRLError, match="rng must be an int seed"):
        goalnav.evaluate_random(episodes=2, rng="x")
    with pytest.raises(CHIRLError, match="names no variable"):
        goalnav.evaluate({"nowhere": np.zeros(25)})


@pytest.mark.slow
def test_learned_policy_exit_kernels_hold_no_rounding_negatives():
    """Regression: HIRL's learned Nav policies on Taxi 20x20 made an LU-solved exit kernel hold a
    weight of -1.01e-15, which the planned Get model then refused (a failed sweep cell)."""
    from chirl.training import train

    out = train(
        "taxi",
        method="hirl",
        trajectories=16,
        epochs=30,
        seed=1830023765,
        episodes=0,
        domain_options={"size": 20},
    )
    assert out["evd"] < 0.5 * out["evd_random"]
