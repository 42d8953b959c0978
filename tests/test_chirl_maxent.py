"""The MaxEnt step: NLL against a dense reference, gradient against finite differences."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from chirl._maxent import demo_statistics, maxent_step
from chirl.metrics import nll as nll_metric
from hmdp import SMDP, TabularMDP


def random_mdp(rng, S=12, A=3, gamma=0.9, n_term=2, k=3):
    P = np.zeros((A, S, S))
    for a in range(A):
        for s in range(S):
            succ = rng.choice(S, size=k, replace=False)
            P[a, s, succ] = rng.dirichlet(np.ones(k))
    term = np.zeros(S, dtype=bool)
    term[rng.choice(S, size=n_term, replace=False)] = True
    return TabularMDP.from_arrays(P, np.zeros((S, A)), gamma, terminal=term)


def random_smdp_with_macros(rng, S=10, A_prim=2, A_macro=2, gamma=0.9):
    """Primitive rows gamma * T; macro rows a discounted exit kernel (sums well below 1) onto exits."""
    A = A_prim + A_macro
    term = np.zeros(S, dtype=bool)
    term[[0, 1]] = True
    W = np.zeros((S * A, S))
    for s in range(S):
        for a in range(A_prim):
            succ = rng.choice(S, size=3, replace=False)
            W[s * A + a, succ] = gamma * rng.dirichlet(np.ones(3))
        for a in range(A_macro):
            exits = rng.choice(
                np.arange(2, S), size=2, replace=False
            )  # a macro returns to non-terminal states
            W[s * A + A_prim + a, exits] = rng.uniform(0.2, 0.45, size=2)  # E[gamma^N 1{exit = s'}]
    avail = np.ones((S, A), dtype=bool)
    avail[3, 0] = False  # an unavailable primitive
    avail[4, A_prim] = False  # an unavailable macro
    return SMDP.from_arrays(sp.csr_matrix(W), np.zeros((S, A)), terminal=term, available=avail)


def random_demos(rng, model: SMDP, n_seg=6, length=5):
    S = model.n_states
    states, actions = [], []
    live = np.flatnonzero(~model.terminal)
    for _ in range(n_seg):
        st, ac = [], []
        for _ in range(length):
            s = int(rng.choice(live))
            a = int(rng.choice(np.flatnonzero(model.available[s])))
            st.append(s)
            ac.append(a)
        st.append(int(rng.integers(S)))
        states.append(np.array(st))
        actions.append(np.array(ac))
    return states, actions


def dense_soft(model: SMDP, r: np.ndarray, iters=5000):
    W = model.weight_matrix().toarray().reshape(model.n_states, model.n_actions, model.n_states)
    V = np.where(model.terminal, r, 0.0)
    for _ in range(iters):
        Q = r[:, None] + W @ V
        Q = np.where(model.available, Q, -np.inf)
        m = Q.max(axis=1)
        Vn = m + np.log(np.exp(Q - m[:, None]).sum(axis=1))
        Vn = np.where(model.terminal, r, Vn)
        if np.max(np.abs(Vn - V)) < 1e-13:
            V = Vn
            break
        V = Vn
    Q = np.where(model.available, r[:, None] + W @ V, -np.inf)
    return V, Q


def dense_nll(model, r, states, actions):
    V, Q = dense_soft(model, r)
    total = 0.0
    for st, ac in zip(states, actions, strict=True):
        for s, a in zip(st[:-1], ac, strict=True):
            total -= Q[s, a] - V[s]
    return total


@pytest.mark.parametrize("kind", ["mdp", "smdp"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gradient_matches_finite_differences(kind, seed):
    rng = np.random.default_rng(seed)
    model = random_mdp(rng).to_smdp() if kind == "mdp" else random_smdp_with_macros(rng)
    states, actions = random_demos(rng, model)
    stats = demo_statistics(model, states, actions)
    r = rng.normal(size=model.n_states)
    step = maxent_step(model, r, stats, tol=1e-12)
    assert step.converged
    # NLL against an independent dense soft value iteration
    assert step.nll == pytest.approx(dense_nll(model, r, states, actions), rel=1e-9, abs=1e-9)
    # gradient against central finite differences of the NLL
    eps = 1e-5
    fd = np.empty(model.n_states)
    for i in range(model.n_states):
        e = np.zeros(model.n_states)
        e[i] = eps
        fd[i] = (
            maxent_step(model, r + e, stats, tol=1e-12).nll - maxent_step(model, r - e, stats, tol=1e-12).nll
        ) / (2 * eps)
    np.testing.assert_allclose(step.gradient, fd, rtol=1e-5, atol=1e-6)
    # terminal states carry gradient too (their reward is their value)
    assert np.abs(step.gradient[model.terminal]).max() > 1e-6


def test_mu_r_is_nu_times_inverse_and_statistics_exact():
    rng = np.random.default_rng(5)
    model = random_smdp_with_macros(rng)
    states, actions = random_demos(rng, model, n_seg=3)
    stats = demo_statistics(model, states, actions)
    S, A = model.n_states, model.n_actions
    W = model.weight_matrix().toarray().reshape(S, A, S)
    mu = np.zeros(S)
    nu = np.zeros(S)
    for st, ac in zip(states, actions, strict=True):
        for s, a in zip(st[:-1], ac, strict=True):
            mu[s] += 1
            nu[s] += 1
            nu -= W[s, a]
    np.testing.assert_allclose(stats.mu, mu)
    np.testing.assert_allclose(stats.nu, nu, atol=1e-12)
    assert stats.n_pairs == 15 and stats.n_segments == 3
    r = rng.normal(size=S)
    step = maxent_step(model, r, stats, tol=1e-12)
    P = np.einsum("sa,sat->st", np.where(model.available, step.policy, 0.0), W)
    P[model.terminal] = 0.0
    mu_r = np.linalg.solve((np.eye(S) - P).T, nu)
    np.testing.assert_allclose(step.mu_R, mu_r, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(step.policy[~model.terminal].sum(axis=1), 1.0)
    assert nll_metric(model, r, (states, actions), tol=1e-12) == pytest.approx(step.nll, rel=1e-9)


def test_maxent_step_rejects_bad_rewards():
    rng = np.random.default_rng(0)
    model = random_mdp(rng).to_smdp()
    stats = demo_statistics(model, [np.array([2, 3])], [np.array([0])])
    with pytest.raises(ValueError, match="shape"):
        maxent_step(model, np.zeros(3), stats)
    r = np.zeros(model.n_states)
    r[4] = np.nan
    with pytest.raises(ValueError, match="leaf state 4"):
        maxent_step(model, r, stats)
