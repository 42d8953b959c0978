"""Weighted demonstrations (expected counts) and EM over inferred contexts (CHIRL.fit_unlabelled)."""

from __future__ import annotations

import numpy as np
import pytest

from chirl import DemonstrationError, Demonstrations, Segment
from chirl._maxent import demo_statistics, maxent_step
from tests._chirl_helpers import taxi_hierarchy
from tests.test_chirl_demos import STACK_TRAJ, leaf_problems
from tests.test_chirl_maxent import dense_soft, random_demos, random_mdp, random_smdp_with_macros


# ---- weighted demonstrations -----------------------------------------------------------------------
def dense_weighted_nll(model, r, states, actions, weights):
    V, Q = dense_soft(model, r)
    total = 0.0
    for st, ac, w in zip(states, actions, weights, strict=True):
        for s, a, x in zip(st[:-1], ac, w, strict=True):
            total -= x * (Q[s, a] - V[s])
    return total


@pytest.mark.parametrize("kind", ["mdp", "smdp"])
@pytest.mark.parametrize("seed", [0, 1])
def test_weighted_gradient_matches_finite_differences(kind, seed):
    rng = np.random.default_rng(seed)
    model = random_mdp(rng).to_smdp() if kind == "mdp" else random_smdp_with_macros(rng)
    states, actions = random_demos(rng, model)
    weights = [rng.uniform(0.0, 2.0, size=len(a)) for a in actions]
    weights[0][:2] = 0.0  # zero weights are allowed
    stats = demo_statistics(model, states, actions, weights)
    assert stats.weight == pytest.approx(sum(w.sum() for w in weights))
    r = rng.normal(size=model.n_states)
    step = maxent_step(model, r, stats, tol=1e-12)
    assert step.nll == pytest.approx(dense_weighted_nll(model, r, states, actions, weights), rel=1e-9)
    eps = 1e-5
    fd = np.empty(model.n_states)
    for i in range(model.n_states):
        e = np.zeros(model.n_states)
        e[i] = eps
        hi = maxent_step(model, r + e, stats, tol=1e-12).nll
        lo = maxent_step(model, r - e, stats, tol=1e-12).nll
        fd[i] = (hi - lo) / (2 * eps)
    np.testing.assert_allclose(step.gradient, fd, rtol=1e-5, atol=1e-6)


def test_integer_weights_equal_repeated_segments():
    rng = np.random.default_rng(3)
    model = random_mdp(rng).to_smdp()
    states, actions = random_demos(rng, model, n_seg=3)
    reps = [1, 3, 2]
    heavy = demo_statistics(
        model, states, actions, [np.full(len(a), float(k)) for a, k in zip(actions, reps, strict=True)]
    )
    copies = demo_statistics(
        model,
        [s for s, k in zip(states, reps, strict=True) for _ in range(k)],
        [a for a, k in zip(actions, reps, strict=True) for _ in range(k)],
    )
    np.testing.assert_allclose(heavy.counts, copies.counts)
    np.testing.assert_allclose(heavy.nu, copies.nu)
    plain = demo_statistics(model, states, actions)
    assert plain.weight is None and heavy.n_pairs == plain.n_pairs


def weighted_demos():
    h = taxi_hierarchy()
    probs = leaf_problems(h)
    d = Demonstrations.from_stacks(h, [STACK_TRAJ, STACK_TRAJ], probs)
    segs = [
        Segment(s.context, s.states, s.actions, s.trajectory, s.steps, np.full(len(s), 0.25 + s.trajectory))
        for s in d
    ]
    return h, probs, d, Demonstrations(h, segs, n_trajectories=2)


def test_weighted_statistics_and_save_load(tmp_path):
    _h, probs, plain, w = weighted_demos()
    assert w.weighted and not plain.weighted
    assert w.total_weight() == pytest.approx(0.25 * plain.n_pairs() / 2 + 1.25 * plain.n_pairs() / 2)
    assert plain.total_weight() == plain.n_pairs()
    for p in probs:
        a, b = plain.statistics(p), w.statistics(p)
        np.testing.assert_allclose(b.counts, a.counts * 0.75)  # half the pairs at 0.25, half at 1.25
    f = tmp_path / "w.npz"
    w.save(f)
    back = Demonstrations.load(f)
    for x, y in zip(w, back, strict=True):
        np.testing.assert_array_equal(x.weights, y.weights)
    for p in probs:
        np.testing.assert_array_equal(w.statistics(p).counts, back.statistics(p).counts)
    assert "weights" in repr(back) or "weight" in repr(back)
    # unweighted demonstrations write the old format (no weights array) and load unweighted
    g = tmp_path / "plain.npz"
    plain.save(g)
    with np.load(g) as z:
        assert "weights" not in z.files
    assert not Demonstrations.load(g).weighted
    # subset keeps the weights
    assert Demonstrations.subset(w, [1]).segments[0].weights[0] == pytest.approx(1.25)


def test_bad_weights_are_demonstration_errors(tmp_path):
    h, _probs, plain, _ = weighted_demos()
    s = plain.segments[0]
    for bad, match in (
        (np.full(len(s), -1.0), "finite number >= 0"),
        (np.full(len(s), np.nan), "finite number >= 0"),
        (np.ones(len(s) + 1), "shape"),
    ):
        with pytest.raises(DemonstrationError, match=match):
            Demonstrations(h, [Segment(s.context, s.states, s.actions, 0, s.steps, bad)])
    _, _, _, w = weighted_demos()
    f = tmp_path / "w.npz"
    w.save(f)
    with np.load(f) as z:
        arrays = dict(z)
    arrays["weights"] = arrays["weights"][:-1]
    np.savez(tmp_path / "short.npz", **arrays)
    with pytest.raises(DemonstrationError, match="'weights' has"):
        Demonstrations.load(tmp_path / "short.npz")
    arrays["weights"] = np.full(arrays["actions"].shape[0], -2.0)
    np.savez(tmp_path / "neg.npz", **arrays)
    with pytest.raises(DemonstrationError, match="weights"):
        Demonstrations.load(tmp_path / "neg.npz")


def test_from_segments_takes_weights():
    h = taxi_hierarchy()
    probs = leaf_problems(h)
    d = Demonstrations.from_segments(
        h,
        [("Get/Nav(R)", [0, 1, 2], ["north", "north"]), ("Get/Nav(R)", [1, 2], ["north"])],
        problems=probs,
        weights=[0.5, None],
    )
    np.testing.assert_array_equal(d.segments[0].weights, [0.5, 0.5])
    assert d.segments[1].weights is None and d.total_weight() == pytest.approx(2.0)
    with pytest.raises(DemonstrationError, match="2 segments"):
        Demonstrations.from_segments(
            h, [("Get/Nav(R)", [0, 1], ["north"])] * 2, problems=probs, weights=[1.0]
        )


# ---- EM ---------------------------------------------------------------------------------------------
def em_learner(n=8, **kw):
    from chirl import CHIRL
    from chirl._infer import infer_contexts, uniform_log_policies
    from chirl.tasks import GoalNavTask

    task = GoalNavTask()
    probs = task.problems("abstract")
    tr = task.expert_trajectories(n, 0)
    start = infer_contexts(task.hierarchy, tr, uniform_log_policies(probs), problems=probs).demonstrations()
    return task, tr, CHIRL(probs, start, seed=0, **kw)


@pytest.mark.parametrize("regularised", [False, True])
def test_em_does_not_decrease_its_objective(regularised):
    kw = {} if regularised else {"l1": 0.0, "l2": 0.0}
    _, tr, learner = em_learner(**kw)
    res = learner.fit_unlabelled(tr, iterations=4, epochs=15, true_labels=tr.labels)
    assert len(res.history) == 5
    J = res.objectives[1:]  # the uniform start (record 0) is no point of the reward network
    tol = 1e-6 * np.abs(J).max()
    assert np.all(np.diff(J) >= -tol), J
    if not regularised:  # without a penalty the objective is the marginal log-likelihood itself
        ll = res.log_likelihoods
        assert np.all(np.diff(ll) >= -tol), ll
        assert ll[-1] > ll[0] + 1.0
    for r in res.history[:-1]:
        assert r.m_loss[1] <= r.m_loss[0] + 1e-9  # the M-step keeps its best iterate
    assert 0.0 <= res.history[-1].label_accuracy <= 1.0
    assert learner.demonstrations.weighted


def test_semi_supervised_em_names_the_contexts():
    _, tr, learner = em_learner(n=8)
    res = learner.fit_unlabelled(tr, iterations=2, epochs=30, labelled=4, true_labels=tr.labels)
    # the four labelled trajectories (one per destination) keep their labels
    for i in range(4):
        assert res.posterior.map_labels()[i] == tr.labels[i]
    J = res.objectives
    assert np.all(np.diff(J) >= -1e-6 * np.abs(J).max())
    assert res.history[-1].label_accuracy >= 0.75


def test_em_refuses_bad_options():
    from chirl import ConfigError

    _, tr, learner = em_learner(n=4)
    with pytest.raises(ConfigError, match="iterations"):
        learner.fit_unlabelled(tr, iterations=-1)
    with pytest.raises(ConfigError, match="labelled=9"):
        learner.fit_unlabelled(tr, labelled=9)
    with pytest.raises(ConfigError, match="labels"):
        learner.fit_unlabelled([(s, a) for s, a in zip(tr.states, tr.actions, strict=True)], labelled=1)
    with pytest.raises(ConfigError, match="init"):
        learner.fit_unlabelled(tr, init="random")
