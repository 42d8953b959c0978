"""chirl.baselines: MaxEntIRL, DeepMaxEntIRL, HIRL, CHIRL without abstraction, on CHIRL's code path."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from chirl import CHIRL, ContextHierarchy, ModularReward
from chirl._maxent import maxent_step
from chirl.baselines import (
    HIRL,
    METHODS,
    CHIRLNoAbs,
    DeepMaxEntIRL,
    IndependentReward,
    LinearReward,
    MaxEntIRL,
    MonolithicReward,
    make_learner,
)
from chirl.tasks import GoalNavTask


@pytest.fixture(scope="module")
def goalnav() -> GoalNavTask:
    return GoalNavTask()


@pytest.fixture(scope="module")
def trajectories(goalnav):
    return goalnav.expert_trajectories(8, rng=3)


def hier() -> ContextHierarchy:
    return ContextHierarchy({"rule": ["RS", "LS"], "intention": ["ST", "TL", "TR"]}, [("rule", "intention")])


# ---- reward models ---------------------------------------------------------------------------------
@pytest.mark.parametrize("cls", [LinearReward, MonolithicReward, IndependentReward])
def test_reward_model_shapes_and_context_input(cls):
    h = hier()
    m = cls(h, 5, seed=0, device="cpu")
    x = torch.randn(7, 5)
    out = m(x, list(h.contexts))
    assert out.shape == (6, 7)
    assert m(x, h.contexts[2]).shape == (7,)
    torch.testing.assert_close(m(x, h.contexts[2]), out[2])
    # the context enters: different contexts give different rewards on the same features
    assert not torch.allclose(out[0], out[1])
    # 3-D features: one matrix per context
    x3 = torch.randn(2, 7, 5)
    out3 = m(x3, [h.contexts[0], h.contexts[4]])
    torch.testing.assert_close(out3[1], m(x3[1], h.contexts[4]))
    # same seed, same parameters
    m2 = cls(h, 5, seed=0, device="cpu")
    torch.testing.assert_close(m2(x, list(h.contexts)), out)
    assert m.device == torch.device("cpu") and m.dtype == torch.float32


def test_reward_model_input_errors():
    h = hier()
    m = MonolithicReward(h, 5, seed=0, device="cpu")
    with pytest.raises(ValueError, match=r"features must have shape \(n, 5\)"):
        m(torch.randn(7, 4), list(h.contexts))
    with pytest.raises(ValueError, match="in_features must be a positive int"):
        LinearReward(h, 0)
    with pytest.raises(TypeError, match="hierarchy must be a ContextHierarchy"):
        IndependentReward("rule", 5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="unknown activation"):
        MonolithicReward(h, 5, activation="swish")


def test_linear_reward_is_linear_in_features_and_onehot():
    h = hier()
    m = LinearReward(h, 3, seed=1, device="cpu")
    w = m.linear.weight.detach()[0]
    b = m.linear.bias.detach()[0]
    x = torch.randn(4, 3)
    for k, c in enumerate(h.contexts):
        expect = x @ w[:3] + w[3 + k] + b
        torch.testing.assert_close(m(x, c), expect)


def test_independent_reward_shares_nothing_between_contexts():
    h = hier()
    m = IndependentReward(h, 5, hidden=(8,), seed=0, device="cpu")
    x = torch.randn(6, 5)
    m(x, h.contexts[3]).sum().backward()
    for p in m.parameters():
        g = p.grad.reshape(p.shape[0], -1)
        touched = torch.nonzero(g.abs().sum(dim=1)).flatten().tolist()
        assert touched == [3]


def test_independent_penalty_counts_only_own_sets():
    h = hier()
    m = IndependentReward(h, 5, hidden=(8,), seed=0, device="cpu")
    l1, l2 = 0.3, 0.7
    ctxs = [h.contexts[1], h.contexts[1], h.contexts[4]]
    expect = 0.0
    for k in (1, 1, 4):
        for p in m.parameters():
            q = p.detach()[k]
            expect += float(l1 * q.abs().sum() + 0.5 * l2 * (q * q).sum())
    assert float(m.penalty(ctxs, l1, l2).detach()) == pytest.approx(expect, rel=1e-5)
    # the shared models count every parameter once per context
    lin = LinearReward(h, 5, seed=0, device="cpu")
    params = [p.detach() for p in lin.parameters()]
    ref = sum(float(l1 * p.abs().sum() + 0.5 * l2 * (p * p).sum()) for p in params)
    assert float(lin.penalty(ctxs, l1, l2).detach()) == pytest.approx(3 * ref, rel=1e-5)


# ---- learners ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("method", list(METHODS))
def test_every_method_decreases_its_nll(goalnav, trajectories, method):
    cls, kind = METHODS[method]
    demos = goalnav.demonstrations(trajectories, kind)
    learner = make_learner(method, goalnav.problems(kind), demos, seed=0, eval_every=0)
    assert isinstance(learner, cls)
    res = learner.fit(12, progress=False)
    nll = [r.nll for r in res.history]
    assert nll[-1] < (0.9 if method == "maxent" else 0.6) * nll[0]  # a linear reward learns slowest
    # the recorded NLL is the NLL of the rewards before each update (independent recomputation)
    final = learner.nll()
    assert sum(final.values()) < nll[-1]
    rs = learner.rewards()
    for c, r in rs.items():
        p = learner.problems[c]
        assert r.shape == (p.n_states,)
        # both solves guarantee ||V - V*|| <= 1e-8 (by whichever route auto takes), hence
        # |log pi - log pi*| <= 2e-8 per demonstrated pair (log pi = Q - V, Q = r + W V)
        again = maxent_step(p.model, r, learner.stats[c], tol=1e-8).nll
        assert abs(final[c] - again) <= 4e-8 * float(learner.stats[c].counts.sum())


def test_models_of_each_method(goalnav, trajectories):
    expect = {
        "chirl": ModularReward,
        "chirl-noabs": ModularReward,
        "hirl": IndependentReward,
        "deepirl": MonolithicReward,
        "maxent": LinearReward,
    }
    for method, (_, kind) in METHODS.items():
        learner = make_learner(method, goalnav.problems(kind), goalnav.demonstrations(trajectories, kind))
        assert type(learner.model) is expect[method]
    assert METHODS["chirl"][0] is CHIRL and METHODS["chirl-noabs"][0] is CHIRLNoAbs
    with pytest.raises(ValueError, match="unknown method 'gail'"):
        make_learner("gail", goalnav.problems(), goalnav.demonstrations(trajectories))


def test_maxent_gradient_is_features_times_occupancy_difference(goalnav, trajectories):
    """For a linear reward the parameter gradient is [phi, onehot]^T (mu_R - mu_D) + l1 sign + l2 theta."""
    demos = goalnav.demonstrations(trajectories, "flat")
    probs = goalnav.problems("flat")
    l1, l2 = 1e-3, 0.8
    learner = MaxEntIRL(probs, demos, seed=0, l1=l1, l2=l2, lr=0.0, eval_every=0)
    theta = [p.detach().clone().double() for p in learner.model.parameters()]  # weight (1, d+K), bias (1,)
    learner.step()
    w, b = theta
    K = learner.hierarchy.n_contexts
    gw = torch.zeros_like(w[0])
    gb = torch.zeros((), dtype=torch.float64)
    for k, c in enumerate(learner.hierarchy.contexts):
        p = learner.problems[c]
        X = np.concatenate([p.features, np.tile(np.eye(K)[k], (p.n_states, 1))], axis=1)
        r = X @ w[0].numpy() + float(b[0])
        step = maxent_step(p.model, r, learner.stats[c], tol=1e-8)
        gw += torch.as_tensor(X.T @ step.gradient)
        gb += float(step.gradient.sum())
    n = len(learner.trained_contexts)
    gw += n * (l1 * torch.sign(w[0]) + l2 * w[0])
    gb += n * (l1 * torch.sign(b[0]) + l2 * b[0])
    got_w, got_b = (p.grad.double() for p in learner.model.parameters())
    # float32 network vs float64 reference: relative agreement
    torch.testing.assert_close(got_w[0], gw, rtol=2e-3, atol=2e-2)
    torch.testing.assert_close(got_b[0], gb, rtol=2e-3, atol=2e-2)


@pytest.mark.parametrize("cls, kind", [(HIRL, "abstract"), (DeepMaxEntIRL, "flat")])
def test_baseline_checkpoint_resume_continues_exactly(goalnav, trajectories, tmp_path, cls, kind):
    demos = goalnav.demonstrations(trajectories, kind)
    probs = goalnav.problems(kind)
    straight = cls(probs, demos, seed=5, eval_every=0, model_options={"hidden": (16,)})
    straight.fit(5, progress=False)
    first = cls(probs, demos, seed=5, eval_every=0, model_options={"hidden": (16,)})
    first.fit(3, progress=False, checkpoint=tmp_path)
    resumed = cls.resume(tmp_path, probs, demos)
    assert resumed.epoch == 3 and type(resumed) is cls
    resumed.fit(5, progress=False)
    np.testing.assert_allclose(
        [r.loss for r in resumed.history], [r.loss for r in straight.history], rtol=1e-5, atol=1e-6
    )
