"""chirl.domains: features (IGNORE), true rewards, experts and evaluation for Taxi, GoalNav and JctNav."""

from __future__ import annotations

import numpy as np
import pytest

from chirl import CHIRLError
from chirl._maxent import state_reward_model
from chirl.domains import (
    IGNORE,
    GoalNavTask,
    JctNavTask,
    TaxiTask,
    make_task,
    rollouts,
    taxi_feature_names,
    taxi_features,
)
from hmdp import TabularMDP
from hmdp.solvers import value_iteration


# ---- independent references ------------------------------------------------------------------------
def dense(mdp: TabularMDP) -> tuple[np.ndarray, np.ndarray]:
    """Dense transition tensor (A, S, S) and rewards (S, A) of a model."""
    S, A = mdp.n_states, mdp.n_actions
    T = mdp.transitions.toarray().reshape(S, A, S).transpose(1, 0, 2)
    return T, np.asarray(mdp.rewards)


def dense_values(mdp: TabularMDP, r_sa: np.ndarray, policy: np.ndarray | None, state_reward: bool):
    """V* (policy None) or V^pi (pi (S, A)), dense; state_reward: R(s) received in s, V(term) = R(s)."""
    T, _ = dense(mdp)
    S = mdp.n_states
    g = mdp.gamma
    term = mdp.terminal
    if policy is None:
        v = np.zeros(S)
        for _ in range(3000):
            q = r_sa + g * np.einsum("ast,t->sa", T, v)
            nv = np.where(term, r_sa[:, 0] if state_reward else 0.0, q.max(axis=1))
            if np.abs(nv - v).max() < 1e-12:
                break
            v = nv
        return nv
    P = np.einsum("sa,ast->st", policy, T)
    r = (policy * r_sa).sum(axis=1)
    P[term] = 0.0
    r = np.where(term, r_sa[:, 0] if state_reward else 0.0, r)
    return np.linalg.solve(np.eye(S) - g * P, r)


def uniform(mdp: TabularMDP) -> np.ndarray:
    avail = np.asarray(mdp.available, dtype=float)
    return avail / avail.sum(axis=1, keepdims=True)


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


# ---- Taxi features -----------------------------------------------------------------------------------
def test_taxi_features_one_hot_with_ignore(taxi):
    space = taxi.space
    idx = np.arange(space.size)
    codes = space.decode(idx)
    full = taxi_features(space, None, idx)
    assert full.shape == (500, 6 + 6 + 6 + 5)
    names = taxi_feature_names(space)
    assert (
        len(names) == full.shape[1] and names[5] == f"row={IGNORE}" and names[-1] == f"destination={IGNORE}"
    )
    assert (full.sum(axis=1) == 4).all()
    offsets = np.cumsum([0, 6, 6, 6])
    for j in range(4):
        assert (full[idx, offsets[j] + codes[:, j]] == 1).all()
    ign = [offsets[j] + space.variable(n).size for j, n in enumerate(space.names)]
    assert (full[:, ign] == 0).all()
    nav = taxi_features(space, ("row", "col"), idx)
    assert (nav[:, ign[2]] == 1).all() and (nav[:, ign[3]] == 1).all() and (nav[:, ign[:2]] == 0).all()
    # IGNORE erases the dropped variable: states that agree on (row, col) look alike
    same = np.flatnonzero((codes[:, 0] == 2) & (codes[:, 1] == 3))
    assert (nav[same] == nav[same[0]]).all()
    get = taxi_features(space, ("row", "col", "passenger"), idx)
    assert (get[:, ign[3]] == 1).all() and (get[:, ign[2]] == 0).all()


def test_taxi_leaf_problems(taxi):
    abs_ = {p.context.label: p for p in taxi.problems("abstract")}
    assert list(abs_) == [c.label for c in taxi.hierarchy.contexts] and len(abs_) == 10
    space = taxi.space
    pos = {
        n: int(sum(space.variable(m).size + 1 for m in space.names[: space.position(n) + 1])) - 1
        for n in space.names
    }  # IGNORE column of each variable
    for label, p in abs_.items():
        kept = set(p.solution.projection.kept)
        for n in space.names:
            assert (p.features[:, pos[n]] == 1).all() == (n not in kept), (label, n)
        # the leaf reads its features at its representatives
        np.testing.assert_array_equal(p.features, taxi_features(space, tuple(kept), p.representatives))
    assert abs_["Get/Nav(R)"].features is abs_["Put/Nav(R)"].features  # shared: batched by the learner
    assert abs_["Get/Nav(R)"].n_states == 25 and abs_["Get"].n_states > 100
    full = taxi.problems("full")
    assert all((p.features[:, list(pos.values())] == 0).all() for p in full)  # nothing ignored
    flat = taxi.problems("flat")
    assert all(p.n_states == 500 and p.n_actions == 6 for p in flat)
    nav_r = {p.context.label: p for p in flat}["Put/Nav(R)"]
    np.testing.assert_array_equal(
        nav_r.model.terminal, taxi.graph.subtask("Nav(R)").terminal | taxi.mdp.terminal
    )
    with pytest.raises(CHIRLError, match="unknown kind of leaf problems 'tiny'"):
        taxi.problems("tiny")


def test_taxi_true_leaf_rewards_make_the_maxq_expert_optimal(taxi):
    for p in taxi.problems("abstract"):
        r = p.true_reward
        assert set(np.unique(r[~p.model.terminal])) == {-1.0}
        vi = value_iteration(state_reward_model(p.model, r), tol=1e-12)
        sol = p.solution
        n = np.asarray(sol.states).shape[0]
        q = np.asarray(vi.q)[:n]
        pol = np.asarray(sol.policy)
        # where the MAXQ choice is strict (no tie in the task's own Q), the leaf reward makes it optimal;
        # at ties (Get: Nav(R) then Nav(Y) costs as many steps as Nav(Y)) the leaf reward may prefer one
        mq = np.asarray(sol.q)
        srt = np.sort(mq, axis=1)
        strict = srt[:, -1] - srt[:, -2] > 1e-6 if mq.shape[1] > 1 else np.ones(n, bool)
        assert strict.sum() >= 4
        chosen = q[np.arange(n), pol]
        np.testing.assert_allclose(chosen[strict], q.max(axis=1)[strict], atol=1e-9, err_msg=p.context.label)
    put = {p.context.label: p for p in taxi.problems("abstract")}["Put"]
    exits = put.model.terminal
    cols = taxi.space.decode(put.representatives[exits])
    pas, dst = cols[:, 2], cols[:, 3]
    np.testing.assert_array_equal(put.true_reward[exits], np.where(pas == dst, 20.0, -10.0))


# ---- Taxi expert and evaluation --------------------------------------------------------------------
def test_taxi_expert_trajectories_reach_the_goal_with_labels(taxi, taxi_trajs):
    mdp = taxi.mdp
    assert taxi_trajs.reached.all() and len(taxi_trajs) == 12
    for st, ac, lab, stk in zip(
        taxi_trajs.states, taxi_trajs.actions, taxi_trajs.labels, taxi_trajs.stacks, strict=True
    ):
        assert st.shape[0] == ac.shape[0] + 1 and mdp.terminal[st[-1]] and not mdp.terminal[st[:-1]].any()
        assert mdp.initial[st[0]] > 0
        for t in range(ac.shape[0]):  # each step is a possible transition of the model
            assert mdp.transitions[st[t] * 6 + ac[t], st[t + 1]] > 0
            assert lab[t] == "/".join(stk[t][1:])
            assert (mdp.actions[ac[t]] in ("pickup", "dropoff")) == (not lab[t].endswith(")"))
    again = taxi.expert_trajectories(12, rng=1)
    assert all((a == b).all() for a, b in zip(again.states, taxi_trajs.states, strict=True))


def test_taxi_demonstrations_of_each_kind(taxi, taxi_trajs):
    steps = taxi_trajs.n_pairs
    flat = taxi.demonstrations(taxi_trajs, "flat")
    assert flat.n_pairs() == steps
    by_label: dict[str, int] = {}
    for lab in taxi_trajs.labels:
        for x in lab:
            by_label[x] = by_label.get(x, 0) + 1
    for label, n in by_label.items():
        assert flat.n_pairs(label) == n
    for kind in ("abstract", "full"):
        demos = taxi.demonstrations(taxi_trajs, kind)
        for label, n in by_label.items():
            if "Nav" in label:
                assert demos.n_pairs(label) == n  # primitive moves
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
        from dataclasses import replace

        taxi.demonstrations(replace(taxi_trajs, stacks=None), "abstract")


def test_taxi_expert_evaluation_and_random_evd(taxi):
    ev = taxi.evaluate_expert(episodes=30)
    assert ev.evd == pytest.approx(0.0, abs=1e-8) and ev.success_rate == 1.0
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
    # every leaf reward negated: no Nav(t) ever reaches its target; still planned, scored, worse than random
    worst = taxi.evaluate({label: -r for label, r in taxi.true_rewards().items()}, episodes=3)
    assert worst.evd > worst.evd_random and worst.success_rate == 0.0 and worst.mean_return == -2000.0
    with pytest.raises(CHIRLError, match="no learned reward for context"):
        taxi.evaluate({"Get": taxi.true_rewards()["Get"]})
    with pytest.raises(CHIRLError, match=r"reward of context 'Get' must have shape \(\d+,\)"):
        taxi.evaluate({**taxi.true_rewards(), "Get": np.zeros(3)})


# ---- GoalNav ---------------------------------------------------------------------------------------
def test_goalnav_problems_and_true_rewards(goalnav):
    abs_ = goalnav.problems("abstract")
    assert [p.context.label for p in abs_] == [f"destination({d})" for d in "RGYB"]
    for p in abs_:
        assert p.n_states == 25 and p.features.shape == (25, 25)
        goal = np.flatnonzero(p.true_reward)
        assert p.true_reward[goal] == 5.0 and goal.size == 1 and p.model.terminal[goal].all()
    flat = goalnav.problems("flat")
    assert all(p.n_states == 100 and p.features.shape == (100, 25) for p in flat)


def test_goalnav_expert_and_demonstrations(goalnav):
    tr = goalnav.expert_trajectories(20, rng=0)
    assert tr.reached.all()
    mdp = goalnav.mdp
    dest = mdp.space.decode()[:, 2]
    for st, lab in zip(tr.states, tr.labels, strict=True):
        assert mdp.terminal[st[-1]] and (dest[st] == dest[st[0]]).all()
        assert set(lab) == {f"destination({'RGYB'[dest[st[0]]]})"}
    for kind in ("abstract", "flat"):
        demos = goalnav.demonstrations(tr, kind)
        assert demos.n_pairs() == tr.n_pairs and demos.n_trajectories == 20


def test_goalnav_evaluation_against_dense_reference(goalnav):
    ev = goalnav.evaluate_expert(episodes=50)
    assert ev.evd == pytest.approx(0.0, abs=1e-9) and ev.success_rate == 1.0
    mdp = goalnav.mdp
    r = goalnav.domain.state_reward
    r_sa = np.repeat(r[:, None], mdp.n_actions, axis=1)
    v_star = dense_values(mdp, r_sa, None, state_reward=True)
    v_rand = dense_values(mdp, r_sa, uniform(mdp), state_reward=True)
    assert ev.evd_random == pytest.approx(float(mdp.initial @ (v_star - v_rand)), rel=1e-8)
    assert ev.evd_normalized == pytest.approx(ev.evd / np.abs(r).sum(), abs=1e-12)
    # learned rewards of the flat kind are evaluated the same way
    flat_true = {p.context.label: p.true_reward for p in goalnav.problems("flat")}
    assert goalnav.evaluate(flat_true, "flat", episodes=10).evd == pytest.approx(0.0, abs=1e-9)
    # a reward on the wrong goal: a policy that never arrives
    wrong = {p.context.label: np.roll(p.true_reward, 7) for p in goalnav.problems()}
    bad = goalnav.evaluate(wrong, episodes=20)
    assert bad.evd > 0.3 * bad.evd_random and bad.success_rate < 1.0


# ---- JctNav ----------------------------------------------------------------------------------------
def test_jctnav_task(jct):
    d = jct.domain
    probs = jct.problems()
    assert [p.context.label for p in probs][:2] == ["rule(RS)/intention(ST)", "rule(RS)/intention(TL)"]
    for k, p in enumerate(probs):
        assert p.features.shape == (d.mdp.n_states, 36)
        np.testing.assert_array_equal(p.true_reward, d.reward(k))
        np.testing.assert_array_equal(p.initial, d.initial(k))
    tr = jct.expert_trajectories(12, rng=0)
    assert tr.reached.mean() >= 0.9
    assert jct.demonstrations(tr).n_pairs() == tr.n_pairs
    ev = jct.evaluate_expert(episodes=24)
    assert ev.evd == pytest.approx(0.0, abs=1e-8) and ev.success_rate >= 0.9 and ev.evd_random > 1.0
    assert jct.hyperparameters["lr"] == 5e-2 and jct.hyperparameters["l1"] == 2.0


# ---- helpers and errors ------------------------------------------------------------------------------
def test_rollouts_follow_a_deterministic_chain():
    # a corridor 0 -> 1 -> 2 -> 3 (terminal), action 0 right, action 1 stay
    S = 4
    P = np.zeros((2, S, S))
    for s in range(S):
        P[0, s, min(s + 1, S - 1)] = 1.0
        P[1, s, s] = 1.0
    mdp = TabularMDP.from_arrays(P, np.zeros((S, 2)), 0.9, terminal=np.arange(S) == S - 1)
    pols = np.array([[0, 0, 0, 0], [1, 1, 1, 1]])
    st, ac, reached = rollouts(
        mdp, pols, np.array([0, 2, 1]), np.array([0, 0, 1]), np.random.default_rng(0), max_steps=5
    )
    assert st[0].tolist() == [0, 1, 2, 3] and ac[0].tolist() == [0, 0, 0]
    assert st[1].tolist() == [2, 3] and st[2].tolist() == [1] * 6 and ac[2].tolist() == [1] * 5
    assert reached.tolist() == [True, True, False]


def test_make_task_errors():
    with pytest.raises(CHIRLError, match="unknown task 'chess'; tasks: goalnav, jctnav, taxi"):
        make_task("chess")
    with pytest.raises(CHIRLError, match="n must be an int >= 1"):
        GoalNavTask().expert_trajectories(0)


def test_taxi_flat_rewards_are_averaged_onto_leaf_states(taxi):
    """A flat reward that is constant on each leaf state's flat states maps back to that leaf reward."""
    true = taxi.true_rewards()
    all_states = np.arange(taxi.mdp.n_states)
    flat = {}
    for p in taxi.problems("abstract"):
        sol = p.solution
        ids = np.asarray(sol.projection.project(all_states))
        active = taxi.graph.subtask(sol.name).active
        n = np.asarray(sol.states).shape[0]
        row_of_active = dict(zip(np.asarray(sol.states).tolist(), range(n), strict=True))
        exit_ids = np.asarray(sol.projection.project(np.asarray(sol.exit_keys))).tolist()
        row_of_exit = {e: n + j for j, e in enumerate(exit_ids)}
        r = np.zeros(taxi.mdp.n_states)
        for s in all_states:
            row = (row_of_active if active[s] else row_of_exit).get(int(ids[s]))
            r[s] = true[p.context.label][row] if row is not None else 123.0  # never read
        flat[p.context.label] = r
    back = taxi.leaf_rewards(flat, "flat")
    for label, r in true.items():
        np.testing.assert_allclose(back[label], r, err_msg=label)
    ev = taxi.evaluate(flat, "flat", episodes=10)
    assert ev.evd == pytest.approx(0.0, abs=1e-8) and ev.success_rate == 1.0
