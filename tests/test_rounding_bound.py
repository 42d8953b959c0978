"""The solvers' error bounds include float64 rounding: a reported bound holds against extended precision.

The reference is policy iteration in numpy's extended precision (``longdouble``, 64-bit mantissa on
x86-64), its linear solves refined with residuals in that precision: about 1e-15 relative at
gamma = 0.9999, far below the bounds checked (1e-12 and up). Before the rounding term, at gamma
0.999 value iteration returned ``error_bound = 0.0`` with a true error of 3.6e-10.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hmdp import ConvergenceWarning, TabularMDP
from hmdp.solvers import policy_evaluation, policy_iteration, soft_value_iteration, value_iteration

LD = np.longdouble
pytestmark = pytest.mark.skipif(np.finfo(LD).nmant < 60, reason="needs an extended-precision longdouble")


def random_model(seed: int, S: int, A: int, gamma: float, k: int) -> TabularMDP:
    """Rows with ``k`` successors, rewards in [-1, 2), a terminal state where ``seed`` is even."""
    rng = np.random.default_rng(seed)
    P = np.zeros((A, S, S))
    for a in range(A):
        for s in range(S):
            succ = rng.choice(S, size=min(k, S), replace=False)
            P[a, s, succ] = rng.dirichlet(np.ones(succ.size))
    R = rng.uniform(-1.0, 2.0, size=(S, A))
    terminal = np.zeros(S, dtype=bool)
    if seed % 2 == 0:
        terminal[0] = True
    return TabularMDP.from_arrays(P, R, gamma, terminal=terminal)


def _evaluate_ld(W: np.ndarray, r: np.ndarray, policy: np.ndarray, live: np.ndarray) -> np.ndarray:
    """``v = r_pi + W_pi v`` on the live states (terminal value 0), refined in longdouble."""
    S = r.shape[0]
    Wp = W[np.arange(S), policy][:, live][live]  # (n, n) longdouble
    rp = r[np.arange(S), policy][live]
    M = np.eye(Wp.shape[0], dtype=LD) - Wp
    M64 = M.astype(np.float64)
    x = np.linalg.solve(M64, rp.astype(np.float64)).astype(LD)
    for _ in range(6):  # residual in longdouble, correction in float64
        res = rp - M @ x
        x = x + np.linalg.solve(M64, res.astype(np.float64)).astype(LD)
    v = np.zeros(S, dtype=LD)
    v[live] = x
    return v


def reference(mdp: TabularMDP) -> np.ndarray:
    """V* by policy iteration in extended precision, as longdouble."""
    S, A = mdp.n_states, mdp.n_actions
    T = mdp.transitions.toarray().reshape(S, A, S)
    W = LD(mdp.gamma) * T.astype(LD)
    r = mdp.rewards.astype(LD)
    live = ~mdp.terminal
    policy = np.zeros(S, dtype=np.int64)
    for _ in range(200):
        v = _evaluate_ld(W, r, policy, live)
        q = r + np.einsum("sat,t->sa", W, v)
        best = np.argmax(q, axis=1)
        keep = q[np.arange(S), policy] >= q[np.arange(S), best]
        new = np.where(keep, policy, best)
        if np.array_equal(new, policy):
            return v
        policy = new
    raise AssertionError("reference policy iteration did not converge")


def true_error(values: np.ndarray, ref: np.ndarray, live: np.ndarray) -> float:
    return float(np.abs(values.astype(LD) - ref)[live].max())


SOLVERS = {
    "jacobi": lambda m, tol: value_iteration(m, tol=tol, max_iter=200_000),
    "gauss-seidel": lambda m, tol: value_iteration(m, tol=tol, max_iter=200_000, method="gauss-seidel"),
    "modified-pi": lambda m, tol: policy_iteration(m, evaluation="modified", tol=tol, max_iter=200_000),
}


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    S=st.integers(2, 10),
    A=st.integers(1, 3),
    k=st.integers(1, 6),
    gamma=st.sampled_from([0.9, 0.99, 0.999, 0.9999]),
    tol=st.sampled_from([1e-6, 1e-8, 1e-10, 1e-12]),
    solver=st.sampled_from(sorted(SOLVERS)),
)
def test_a_reported_bound_holds_against_extended_precision(seed, S, A, k, gamma, tol, solver):
    mdp = random_model(seed, S, A, gamma, k)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        res = SOLVERS[solver](mdp, tol)
    err = true_error(res.values, reference(mdp), ~mdp.terminal)
    assert err <= res.error_bound  # converged or not: a finite bound is a bound
    if res.converged:
        assert res.error_bound <= tol


@pytest.mark.parametrize("solver", sorted(SOLVERS))
def test_a_span_converging_model_far_from_its_values_keeps_its_bound(solver):
    # no terminal state, gamma 0.999: the two-sided bound extrapolates by ~1,000 |d| after two
    # sweeps, so the rounding of the row sums rho (not only of the sweep) must widen it
    # (found by the property above: 3.9e-11 true error under a reported 1.0e-11)
    mdp = random_model(7901, 2, 1, 0.999, 2)
    res = SOLVERS[solver](mdp, 1e-6)
    assert res.converged
    assert true_error(res.values, reference(mdp), ~mdp.terminal) <= res.error_bound <= 1e-6


def test_gamma_0999_no_longer_claims_what_float64_cannot_give():
    # a model where the bound without the rounding term read 0.0 at a true error of ~4e-10
    mdp = random_model(1, 20, 3, 0.999, 20)
    ref = reference(mdp)
    with pytest.warns(ConvergenceWarning, match="below what float64 can guarantee"):
        res = value_iteration(mdp, tol=1e-12, max_iter=200_000)
    assert not res.converged
    assert true_error(res.values, ref, ~mdp.terminal) <= res.error_bound < 1e-7
    # a tol above the floor converges with an honest bound
    ok = value_iteration(mdp, tol=1e-6)
    assert ok.converged and true_error(ok.values, ref, ~mdp.terminal) <= ok.error_bound <= 1e-6


def test_soft_and_policy_evaluation_bounds_hold():
    mdp = random_model(4, 8, 2, 0.999, 4)
    S = mdp.n_states
    res = soft_value_iteration(mdp, tol=1e-6, method="value-iteration")
    assert res.converged and res.error_bound <= 1e-6
    # the soft fixed point in extended precision: soft sweeps from the returned values
    T = mdp.transitions.toarray().reshape(S, mdp.n_actions, S).astype(LD)
    W, r = LD(mdp.gamma) * T, mdp.rewards.astype(LD)
    v = res.values.astype(LD)
    for _ in range(60_000):
        q = r + np.einsum("sat,t->sa", W, v)
        m = q.max(axis=1)
        v_new = np.where(mdp.terminal, 0, m + np.log(np.exp(q - m[:, None]).sum(axis=1)))
        if np.abs(v_new - v).max() < 1e-17:
            break
        v = v_new
    assert float(np.abs(res.values.astype(LD) - v)[~mdp.terminal].max()) <= res.error_bound
    # iterative policy evaluation: its bound against the extended-precision evaluation
    policy = np.zeros(S, dtype=np.int64)
    ref = _evaluate_ld(W, r, policy, ~mdp.terminal)
    got = policy_evaluation(mdp, policy, method="iterative", tol=1e-7)
    assert true_error(got, ref, ~mdp.terminal) <= 1e-7


def test_tol_below_the_floor_stops_and_says_so_with_strict_raising():
    from hmdp import ConvergenceError

    mdp = random_model(3, 12, 2, 0.9999, 12)
    with pytest.raises(ConvergenceError, match="below what float64 can guarantee"):
        value_iteration(mdp, tol=1e-13, max_iter=1_000_000, strict=True)
