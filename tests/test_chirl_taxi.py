"""CHIRL on Taxi: leaf problems from the task graph, executor demonstrations, planning, end to end."""

from __future__ import annotations

import numpy as np
import pytest

from chirl import CHIRL, ContextHierarchy, Demonstrations
from chirl._maxent import maxent_step
from chirl._planning import evaluate_policy, plan
from chirl._problems import leaf_rewards_to_abstract, taskgraph_problems
from chirl.metrics import hierarchical_evd
from hmdp import execution, solvers
from hmdp.domains import taxi
from tests._chirl_helpers import taxi_features, taxi_graph
from tests.test_chirl_hierarchy import TAXI_LABELS


@pytest.fixture(scope="module")
def setup():
    d = taxi.make()
    g = taxi_graph(d.mdp, d.landmarks)
    hs = solvers.solve_hierarchy(g)
    h = ContextHierarchy.from_taskgraph(g)

    def feats(sub, states):
        return taxi_features(d.mdp.space, tuple(sub.abstraction), states, sub.terminal[states])

    probs = taskgraph_problems(g, feats, hierarchy=h, solution=hs)
    rng = np.random.default_rng(0)
    starts = rng.choice(d.mdp.n_states, size=64, p=d.mdp.initial)
    eps = [execution.execute(g, hs.policy, int(s), rng=i) for i, s in enumerate(starts)]
    return d, g, hs, h, probs, eps


def true_leaf_reward(d, p):
    """-1 at active leaf states; exits 0, but Put's +20 delivered, -10 elsewhere (the expert is optimal)."""
    r = np.where(p.model.terminal, 0.0, -1.0)
    if p.subtask == "Put":
        cols = d.mdp.space.decode(p.representatives)
        pas, dst = cols[:, 2], cols[:, 3]
        r = np.where(p.model.terminal, np.where(pas == dst, 20.0, -10.0), -1.0)
    return r


def test_leaf_problems_follow_the_task_graph(setup):
    _, g, hs, h, probs, _ = setup
    assert [c.label for c in h.contexts] == TAXI_LABELS
    assert [p.context.label for p in probs] == TAXI_LABELS
    sizes = {p.context.label: (p.n_states, int(p.model.terminal.sum()), p.actions) for p in probs}
    assert sizes["Get"] == (104, 4, ("pickup", "Nav(R)", "Nav(G)", "Nav(Y)", "Nav(B)"))
    assert sizes["Put"][:2] == (116, 16)
    assert sizes["Put/Nav(G)"] == (25, 1, ("north", "south", "east", "west"))
    by = {p.context.label: p for p in probs}
    assert by["Get/Nav(R)"].features is by["Put/Nav(R)"].features  # same leaf, shared features
    assert by["Get/Nav(R)"].path == ("Root", "Get", "Nav(R)")
    # the state map sends every flat state active for the subtask to its SMDP row
    get = by["Get"]
    sol = hs.solutions[("Root", "Get")]
    active = np.flatnonzero(~g.subtask("Get").terminal)
    np.testing.assert_array_equal(get.state_map[active], sol.index(active))
    assert get.model is sol.smdp
    # representatives project onto their rows
    np.testing.assert_array_equal(get.state_map[get.representatives], np.arange(get.n_states))


def test_demonstrations_from_episodes_fit_the_leaves(setup):
    _, _, _, h, probs, eps = setup
    a = Demonstrations.from_episodes(h, eps, probs)
    b = Demonstrations.from_stacks(h, [(list(e.states), list(e.actions), list(e.stacks)) for e in eps], probs)
    assert len(a) == len(b) and a.n_trajectories == 64
    for x, y in zip(a, b, strict=True):
        assert x.context == y.context
        np.testing.assert_array_equal(x.states, y.states)
        np.testing.assert_array_equal(x.actions, y.actions)
    assert set(a.contexts) == set(h.contexts)
    # one Get segment per episode: its macro pair records Nav(t) from call to return, then pickup
    gets = [s for s in a if s.context.label == "Get"]
    assert len(gets) == 64
    names = ("pickup", "Nav(R)", "Nav(G)", "Nav(Y)", "Nav(B)")
    for s in gets:
        assert names[int(s.actions[-1])] == "pickup"
    # the analytic gradient on a leaf with macro actions matches finite differences (a few coordinates)
    p = next(p for p in probs if p.context.label == "Get")
    stats = a.statistics(p)
    r = np.random.default_rng(1).normal(size=p.n_states)
    step = maxent_step(p.model, r, stats, tol=1e-12)
    for i in (0, 17, int(np.flatnonzero(p.model.terminal)[0])):
        e = np.zeros(p.n_states)
        e[i] = 1e-5
        fd = (
            maxent_step(p.model, r + e, stats, tol=1e-12).nll
            - maxent_step(p.model, r - e, stats, tol=1e-12).nll
        ) / 2e-5
        assert step.gradient[i] == pytest.approx(fd, rel=1e-5, abs=1e-6)


def test_planning_true_leaf_rewards_is_flat_optimal(setup):
    d, g, _, _, probs, _ = setup
    rewards = {p.context: true_leaf_reward(d, p) for p in probs}
    res = plan(g, probs, rewards)
    e = hierarchical_evd(g, res.policy)
    assert e.raw == pytest.approx(0.0, abs=1e-8)
    assert e.random > 10 and e.fraction == pytest.approx(0.0, abs=1e-9)
    flat = solvers.value_iteration(d.mdp, tol=1e-10).values
    assert e.optimal_value == pytest.approx(float(d.mdp.initial @ flat), abs=1e-8)
    # vectorized choices agree with act
    states = np.flatnonzero(~g.subtask("Put").terminal)[:50]
    cols = res.policy.choices(("Root", "Put"), states)
    kids = g.subtask("Put").children
    assert [kids[c] for c in cols] == [res.policy.act(("Root", "Put"), int(s)) for s in states]
    # the abstract split used by solve_hierarchy puts active rows and exits where they belong
    p = next(p for p in probs if p.context.label == "Put")
    r_abs, rt_abs = leaf_rewards_to_abstract(p.solution, rewards[p.context])
    assert set(np.unique(r_abs[p.solution.states])) == {-1.0}
    assert set(np.unique(rt_abs)) <= {0.0, 20.0, -10.0} and (rt_abs == 20.0).sum() == 4
    rep = evaluate_policy(g, res.policy, episodes=20)
    assert rep.success_rate == 1.0 and rep.exact_value == pytest.approx(e.policy_value)


@pytest.mark.slow
def test_taxi_end_to_end_reaches_evd_bound(setup):
    _, g, _, h, probs, eps = setup
    demos = Demonstrations.from_episodes(h, eps, probs)
    learner = CHIRL(probs, demos, seed=0, eval_every=0)
    res = learner.fit(80, progress=False)
    assert res.history[-1].nll < 0.01 * res.history[0].nll
    policy = plan(g, probs, learner.rewards()).policy
    e = hierarchical_evd(g, policy)
    # recorded here: fraction 0.0017 of the random policy's EVD, success 1.0 (64 trajectories, 80 epochs)
    assert e.fraction < 0.02
    rep = evaluate_policy(g, policy, episodes=200, max_steps=200)
    assert rep.success_rate >= 0.99
