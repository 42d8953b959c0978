"""Flat solvers against dense numpy references (tests/reference.py) on random models."""

from __future__ import annotations

import dataclasses
import warnings
import weakref

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import HealthCheck, find, given, settings
from hypothesis import strategies as st

from hmdp import SMDP, ConvergenceError, ConvergenceWarning, ModelError, ModelTypeError, TabularMDP
from hmdp._errors import ValueOverflowWarning
from hmdp.solvers import (
    PolicyIterationResult,
    SoftValueIterationResult,
    ValueIterationResult,
    _flat,
    occupancy,
    policy_evaluation,
    policy_iteration,
    soft_value_iteration,
    value_iteration,
)
from tests import reference as ref
from tests.strategies import mdps, policies, proper_mdps, smdps, start_vectors

SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
any_model = st.one_of(mdps(), smdps())


def _scale(v: np.ndarray) -> float:
    return 1.0 + float(np.abs(v).max())


def _example(strategy):
    """One deterministic draw of a strategy (hypothesis' ``find`` with a fixed database-free search)."""
    return find(strategy, lambda m: m.n_states >= 3, settings=settings(database=None, derandomize=True))


def _random_mdp(S: int, A: int = 3, k: int = 3, gamma: float = 0.9, seed: int = 0) -> TabularMDP:
    rng = np.random.default_rng(seed)
    rows = np.repeat(np.arange(S * A), k)
    cols = rng.integers(0, S, size=S * A * k)
    p = rng.random(S * A * k) + 0.1
    T = sp.csr_matrix((p, (rows, cols)), shape=(S * A, S))
    T = sp.csr_matrix(sp.diags(1.0 / np.asarray(T.sum(axis=1)).ravel()) @ T)
    return TabularMDP(T, rng.random((S, A)), gamma)


# ---- value iteration --------------------------------------------------------------------------
@SETTINGS
@given(model=any_model, method=st.sampled_from(["jacobi", "gauss-seidel"]))
def test_value_iteration_matches_dense_reference(model, method):
    tol = 1e-9
    res = value_iteration(model, tol=tol, method=method)
    vstar = ref.optimal_values(model)
    d = ref.dense(model)
    err = np.abs(res.values - vstar).max()
    assert res.converged
    assert err <= tol + 1e-12 * _scale(vstar)
    assert err <= res.error_bound + 1e-12 * _scale(vstar)
    np.testing.assert_allclose(res.q, d.q(res.values), rtol=0, atol=1e-12 * _scale(vstar))
    # the greedy policy is optimal up to the classical 2 rho eps / (1 - rho) loss
    vpi = ref.policy_values(model, res.policy)
    assert (vpi >= vstar - 1e-6 * _scale(vstar)).all()
    assert res.values.shape == (d.S,) and res.q.shape == (d.S, d.A) and res.policy.dtype == np.int64
    assert np.all(res.q[~d.available & ~d.terminal[:, None]] == -np.inf)


@SETTINGS
@given(model=proper_mdps(), method=st.sampled_from(["jacobi", "gauss-seidel"]))
def test_value_iteration_gamma_one_proper(model, method):
    res = value_iteration(model, tol=1e-9, method=method)
    vstar = ref.optimal_values(model)
    assert res.converged
    np.testing.assert_allclose(res.values, vstar, rtol=0, atol=1e-8)
    np.testing.assert_allclose(ref.policy_values(model, res.policy), vstar, rtol=0, atol=1e-8)


def test_value_iteration_tol_zero_runs_exact_sweeps():
    model = _example(mdps(terminal=True, unavailable=True, gamma=0.9, min_states=4))
    d = ref.dense(model)
    v = np.where(d.terminal, d.tv, 0.0)
    for _ in range(7):
        v = d.q(v).max(axis=1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = value_iteration(model, tol=0, max_iter=7)
    assert res.iterations == 7 and not res.converged
    np.testing.assert_allclose(res.values, v, rtol=0, atol=1e-13)
    # the reported bound holds for the plain iterate
    assert np.abs(res.values - ref.optimal_values(model)).max() <= res.error_bound + 1e-12


def test_value_iteration_counts_sweeps_from_zero():
    model = _random_mdp(50, gamma=0.5)
    one = value_iteration(model, tol=0, max_iter=1)
    d = ref.dense(model)
    np.testing.assert_allclose(one.values, d.R.max(axis=1), atol=1e-15)


def test_gauss_seidel_blocks_independent_of_threads(monkeypatch):
    monkeypatch.setattr(_flat, "_GS_BLOCK_THRESHOLD", 100)
    model = _random_mdp(3000, seed=3)
    a = value_iteration(model, method="gauss-seidel", n_threads=1, tol=1e-10)
    b = value_iteration(model, method="gauss-seidel", n_threads=2, tol=1e-10)
    np.testing.assert_array_equal(a.values, b.values)
    vstar = value_iteration(model, tol=1e-12).values
    assert np.abs(a.values - vstar).max() <= 1e-10 + 1e-12


def test_gauss_seidel_ordered_solves_shortest_paths_in_few_sweeps():
    # a deterministic corridor 0 <- 1 <- ... <- n-1 (terminal 0), listed in the worst index order
    n = 400
    perm = np.random.default_rng(8).permutation(n)  # perm[i] = index of corridor cell i
    rows, cols = [], []
    for i in range(n):
        s = perm[i]
        rows += [2 * s, 2 * s + 1]
        cols += [perm[max(i - 1, 0)], perm[min(i + 1, n - 1)]]  # action 0: toward 0, action 1: away
    T = sp.csr_matrix((np.ones(2 * n), (rows, cols)), shape=(2 * n, n))
    term = np.zeros(n, dtype=bool)
    term[perm[0]] = True
    model = TabularMDP(T, -np.ones((n, 2)), 0.99, terminal=term)
    gs = value_iteration(model, method="gauss-seidel", tol=1e-9)
    jac = value_iteration(model, tol=1e-9)
    assert gs.iterations <= 3 < jac.iterations
    expect = -(1 - 0.99 ** np.arange(n)) / (1 - 0.99)
    np.testing.assert_allclose(gs.values[perm], expect, atol=1e-9)
    np.testing.assert_allclose(jac.values[perm], expect, atol=1e-9)


@SETTINGS
@given(model=any_model, data=st.data())
def test_prefetching_sweeps_equal_plain_sweeps_and_dense_references(model, data):
    # the *_far kernels (large models) and the plain ones must agree bit for bit, and with a dense
    # Bellman backup; any state range, any start vector
    from hmdp.solvers import _kernels as K
    from hmdp.solvers._common import prepare

    p = prepare(model)
    d = ref.dense(model)
    S = d.S
    v = data.draw(start_vectors(S))
    lo = data.draw(st.integers(0, S))
    hi = data.draw(st.integers(lo, S))
    q = d.R + np.einsum("sat,t->sa", d.W, v)
    q[~d.available] = -np.inf
    want = np.where(d.terminal, d.tv, q.max(axis=1))
    outs = []
    for serial in (K.sweep_range, K.sweep_range_far):
        out = np.full(S, np.nan)
        serial(*p.hard_args, v, out, lo, hi)
        outs.append(out)
    for serial in (K.greedy_range, K.greedy_range_far):
        out, pol = np.full(S, np.nan), np.full(S, -1, dtype=np.int64)
        serial(*p.hard_args, v, out, pol, lo, hi)
        outs.append(out)
        live = ~d.terminal[lo:hi]
        np.testing.assert_array_equal(pol[lo:hi][live], np.argmax(q[lo:hi][live], axis=1))
    for out in outs:
        np.testing.assert_array_equal(out, outs[0])
        np.testing.assert_allclose(out[lo:hi], want[lo:hi], rtol=1e-12, atol=1e-12 * _scale(want))
        assert np.isnan(out[:lo]).all() and np.isnan(out[hi:]).all()
    # a deterministic policy's sweep: R_pi + W_pi v off terminals, both forms bit for bit
    pol = np.asarray(data.draw(policies(model, stochastic=False)), dtype=np.int64)
    rows = np.arange(S)
    want_pi = np.where(d.terminal, d.tv, d.R[rows, pol] + d.W[rows, pol] @ v)
    pouts = []
    for serial in (K.policy_range, K.policy_range_far):
        out = np.full(S, np.nan)
        serial(*p.hard_args, pol, v, out, lo, hi)
        pouts.append(out)
    np.testing.assert_array_equal(pouts[1], pouts[0])
    np.testing.assert_allclose(pouts[0][lo:hi], want_pi[lo:hi], rtol=1e-12, atol=1e-12 * _scale(want_pi))


def test_large_scattered_models_sweep_with_prefetching_and_solve_exactly():
    # a ring of PREFETCH_MIN_STATES states where each state moves on by 1 (reward 1) or by 2
    # (reward 0.5) has V = 1 / (1 - gamma); its successors lie next to their states, so its sweeps
    # do not prefetch; the same ring with half-way jumps is scattered and sweeps with the prefetching
    # kernels, serial (one compiled solve) and parallel. Both reach the exact values
    from hmdp.solvers import _kernels as K
    from hmdp.solvers import max_threads
    from hmdp.solvers._common import prepare
    from hmdp.solvers._prefetch import PREFETCH_MIN_STATES

    S, gamma = PREFETCH_MIN_STATES, 0.5
    assert K.hard_sweeps(True, False) == (K.sweep_range_far, K.bellman_sweep_far)
    assert K.hard_sweeps(True, True) == (K.greedy_range_far, K.greedy_sweep_far)
    assert K.hard_sweeps(False, True) == (K.greedy_range, K.greedy_sweep)
    s = np.arange(S)
    R = np.stack([np.ones(S), np.full(S, 0.5)], 1)
    for jump, far in ((1, False), (S // 2, True)):
        succ = np.stack([(s + jump) % S, (s + jump + 1) % S], 1).ravel()
        model = TabularMDP(sp.csr_matrix((np.ones(2 * S), (np.arange(2 * S), succ))), R, gamma)
        assert prepare(model).scattered is far
        for n in sorted({1, min(2, max_threads())}):
            res = value_iteration(model, tol=1e-10, n_threads=n)
            assert res.converged
            np.testing.assert_allclose(res.values, 1 / (1 - gamma), rtol=0, atol=1e-10)
            assert (res.policy == 0).all()
            mpi = policy_iteration(model, evaluation="modified", tol=1e-10, n_threads=n)
            np.testing.assert_allclose(mpi.values, 1 / (1 - gamma), rtol=0, atol=1e-10)
            slow = policy_evaluation(
                model, np.ones(S, dtype=np.int64), method="iterative", tol=1e-10, n_threads=n
            )
            np.testing.assert_allclose(slow, 0.5 / (1 - gamma), rtol=0, atol=1e-10)
    assert K.vi_solve_far.signatures and K.policy_range_far.signatures  # the serial paths prefetched
    if max_threads() > 1:
        assert K.bellman_sweep_far.signatures and K.policy_sweep_far.signatures
    small = TabularMDP(
        sp.csr_matrix((np.ones(2 * 1000), (np.arange(2000), np.arange(2000) // 2 % 1000))), R[:1000], gamma
    )
    assert not prepare(small).scattered  # below PREFETCH_MIN_STATES: never


def test_results_reproducible_and_thread_independent():
    model = _random_mdp(5000, seed=1)
    a = value_iteration(model, n_threads=1)
    b = value_iteration(model, n_threads=2)
    c = value_iteration(model)
    for x, y in ((a, b), (a, c)):
        np.testing.assert_array_equal(x.values, y.values)
        np.testing.assert_array_equal(x.policy, y.policy)
        assert x.iterations == y.iterations
    s1 = soft_value_iteration(model, n_threads=1)
    s2 = soft_value_iteration(model, n_threads=2)
    np.testing.assert_array_equal(s1.policy, s2.policy)


def test_span_bound_needs_few_sweeps_on_random_model():
    model = _random_mdp(2000, gamma=0.95, seed=2)
    res = value_iteration(model, tol=1e-6)
    plain_sup_norm_sweeps = np.log(1e-6 * 0.05 / 2) / np.log(0.95)  # ~ 340
    assert res.iterations < plain_sup_norm_sweeps / 5
    exact = policy_iteration(model).values
    assert np.abs(res.values - exact).max() <= 1e-6


def test_prepared_cache_does_not_keep_models_alive():
    import gc

    from hmdp.solvers import _common

    model = _random_mdp(30, seed=9)
    value_iteration(model)
    key = weakref.ref(model.to_smdp())
    assert key() in _common._CACHE
    del model
    gc.collect()
    assert key() is None


def test_results_are_frozen():
    res = value_iteration(_random_mdp(10))
    with pytest.raises(dataclasses.FrozenInstanceError):
        res.iterations = 3  # type: ignore[misc]
    assert isinstance(res, ValueIterationResult)


# ---- policy evaluation ------------------------------------------------------------------------
@SETTINGS
@given(data=st.data(), model=any_model)
def test_policy_evaluation_exact_and_iterative(data, model):
    pol = data.draw(policies(model))
    expect = ref.policy_values(model, pol)
    exact = policy_evaluation(model, pol)
    it = policy_evaluation(model, pol, method="iterative", tol=1e-10)
    np.testing.assert_allclose(exact, expect, rtol=0, atol=1e-10 * _scale(expect))
    np.testing.assert_allclose(it, expect, rtol=0, atol=1e-10 + 1e-12 * _scale(expect))


@SETTINGS
@given(data=st.data(), model=proper_mdps())
def test_policy_evaluation_gamma_one(data, model):
    # a proper policy: the one found by value iteration (negative rewards make it proper)
    pol = value_iteration(model).policy
    expect = ref.policy_values(model, pol)
    np.testing.assert_allclose(policy_evaluation(model, pol), expect, atol=1e-9)
    np.testing.assert_allclose(
        policy_evaluation(model, pol, method="iterative", tol=1e-10), expect, atol=1e-9
    )


# ---- policy iteration -------------------------------------------------------------------------
@SETTINGS
@given(model=st.one_of(mdps(), smdps(), proper_mdps()))
def test_policy_iteration_exact_and_modified(model):
    vstar = ref.optimal_values(model)
    res = policy_iteration(model)
    assert isinstance(res, PolicyIterationResult) and res.converged
    np.testing.assert_allclose(res.values, vstar, rtol=0, atol=1e-9 * _scale(vstar))
    mod = policy_iteration(model, evaluation="modified", tol=1e-9, eval_sweeps=5)
    assert mod.converged and mod.evaluation_sweeps == 5 * (mod.iterations - 1)
    assert np.abs(mod.values - vstar).max() <= 1e-9 + 1e-12 * _scale(vstar)


def test_policy_iteration_policy0_and_improper_start():
    model = _example(proper_mdps())
    res = policy_iteration(model, policy0=value_iteration(model).policy)
    assert res.converged and res.iterations == 1
    # a self-loop that never terminates is refused at gamma = 1
    T = sp.csr_matrix(np.array([[0.0, 1.0], [0.0, 1.0], [1.0, 0.0], [0.0, 1.0]]))  # S=2, A=2
    m = TabularMDP(T, -np.ones((2, 2)), 1.0, terminal=np.array([True, False]))
    with pytest.raises(ModelError, match="never terminates from state 1"):
        policy_iteration(m, policy0=np.array([0, 1]))
    with pytest.raises(ModelError, match="never terminates from state 1"):
        policy_evaluation(m, np.array([0, 1]))
    np.testing.assert_allclose(policy_iteration(m).values, [0.0, -1.0])


# ---- soft value iteration ---------------------------------------------------------------------
@SETTINGS
@given(
    data=st.data(),
    model=any_model,
    kind=st.sampled_from(["model", "state", "pair"]),
    temperature=st.sampled_from([1.0, 0.3, 3.0]),
)
def test_soft_value_iteration_matches_dense_reference(data, model, kind, temperature):
    d = ref.dense(model)
    rng = np.random.default_rng(data.draw(st.integers(0, 2**16)))
    if kind == "model":
        rewards, R, tv = None, d.R, d.tv
    elif kind == "state":
        rewards = rng.normal(size=d.S)
        R, tv = np.repeat(rewards[:, None], d.A, axis=1), np.where(d.terminal, rewards, 0.0)
    else:
        rewards = rng.normal(size=(d.S, d.A))
        R, tv = rewards, d.tv
    res = soft_value_iteration(model, rewards=rewards, temperature=temperature, tol=1e-10)
    V, Q, PI = ref.soft_values(model, R, tv, temperature)
    assert res.converged and isinstance(res, SoftValueIterationResult)
    atol = 1e-10 + 1e-12 * _scale(V)
    np.testing.assert_allclose(res.values, V, rtol=0, atol=atol)
    live = ~d.terminal
    np.testing.assert_allclose(res.q[live], Q[live], rtol=0, atol=atol)
    np.testing.assert_allclose(res.policy[live], PI[live], rtol=0, atol=1e-8)
    np.testing.assert_allclose(res.policy.sum(axis=1), 1.0, atol=1e-12)
    assert np.all(res.policy[~d.available & live[:, None]] == 0.0)
    np.testing.assert_allclose(res.values[d.terminal], tv[d.terminal])


def test_soft_value_iteration_stable_for_huge_rewards():
    model = _random_mdp(20, seed=4)
    res = soft_value_iteration(model, rewards=np.full(20, 1e5), temperature=0.01)
    assert np.isfinite(res.values).all() and np.isfinite(res.policy).all()
    np.testing.assert_allclose(res.policy.sum(axis=1), 1.0)


@SETTINGS
@given(model=mdps(terminal=False, unavailable=False), horizon=st.integers(1, 6), data=st.data())
def test_soft_finite_horizon_matches_imitation_recursion(model, horizon, data):
    r = np.random.default_rng(data.draw(st.integers(0, 2**16))).normal(size=model.n_states)
    res = soft_value_iteration(model, rewards=r, horizon=horizon)
    V, Q, PI = ref.fh_soft_values(model, r, horizon)
    assert res.values.shape == (horizon, model.n_states) and res.policy.shape == Q.shape
    np.testing.assert_allclose(res.values, V, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(res.q, Q, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(res.policy, PI, rtol=1e-10, atol=1e-12)
    assert res.converged and res.iterations == horizon
    # the occupancy of that policy, summed over t = 0..H, as imitation's Dcum
    start = model.initial
    D = ref.fh_occupancy(model, res.policy, start)
    np.testing.assert_allclose(occupancy(model, res.policy, start, per_step=True), D, atol=1e-12)
    np.testing.assert_allclose(occupancy(model, res.policy, start), D.sum(axis=0), atol=1e-12)


def test_soft_finite_horizon_terminal_states_hold_value():
    model = _example(mdps(terminal=True, min_states=3))
    r = np.arange(model.n_states, dtype=float)
    res = soft_value_iteration(model, rewards=r, horizon=4)
    term = model.terminal
    np.testing.assert_array_equal(res.values[:, term], np.broadcast_to(r[term], (4, int(term.sum()))))
    np.testing.assert_allclose(res.policy.sum(axis=2), 1.0)


# ---- occupancy --------------------------------------------------------------------------------
@SETTINGS
@given(data=st.data(), model=st.one_of(mdps(), smdps()))
def test_occupancy_matches_dense_solve(data, model):
    pol = data.draw(policies(model))
    start = data.draw(start_vectors(ref.dense(model).S))
    expect = ref.occupancy(model, pol, start)
    np.testing.assert_allclose(occupancy(model, pol, start), expect, rtol=0, atol=1e-10 * _scale(expect))
    it = occupancy(model, pol, start, method="iterative", tol=1e-11)
    assert np.abs(it - expect).sum() <= 1e-11 + 1e-12 * _scale(expect)


def test_occupancy_counts_terminal_arrivals_once():
    # 0 -> 1 (terminal) with probability 1, gamma 0.5: mu = [1, 0.5]
    T = sp.csr_matrix(np.array([[0.0, 1.0], [0.0, 1.0]]))
    m = TabularMDP(T, np.zeros((2, 1)), 0.5, terminal=np.array([False, True]))
    np.testing.assert_allclose(occupancy(m, np.array([0, 0]), np.array([1.0, 0.0])), [1.0, 0.5])
    np.testing.assert_allclose(
        occupancy(m, np.array([0, 0]), np.array([1.0, 0.0]), method="iterative"), [1.0, 0.5]
    )


def test_occupancy_gamma_one_proper():
    model = _example(proper_mdps())
    pol = value_iteration(model).policy
    start = np.random.default_rng(0).normal(size=model.n_states)
    expect = ref.occupancy(model, pol, start)
    np.testing.assert_allclose(occupancy(model, pol, start), expect, atol=1e-9)
    np.testing.assert_allclose(occupancy(model, pol, start, method="iterative", tol=1e-11), expect, atol=1e-9)


# ---- convergence failures ---------------------------------------------------------------------
CALLS = {
    "value_iteration": lambda m, **k: value_iteration(m, **k),
    "gauss-seidel": lambda m, **k: value_iteration(m, method="gauss-seidel", **k),
    "soft_value_iteration": lambda m, **k: soft_value_iteration(m, **k),
    "soft_policy_iteration": lambda m, **k: soft_value_iteration(m, method="policy-iteration", **k),
    "policy_evaluation": lambda m, **k: policy_evaluation(
        m, np.zeros(m.n_states, int), method="iterative", **k
    ),
    "occupancy": lambda m, **k: occupancy(m, np.zeros(m.n_states, int), m.initial, method="iterative", **k),
    "policy_iteration": lambda m, **k: policy_iteration(m, evaluation="modified", eval_sweeps=0, **k),
}


@pytest.mark.parametrize("name", sorted(CALLS))
def test_non_convergence_warns_or_raises(name):
    model = _random_mdp(30, gamma=0.99, seed=5)
    call = CALLS[name]
    with pytest.warns(ConvergenceWarning, match="stopped after 2 iterations without meeting tol=1e-12"):
        call(model, tol=1e-12, max_iter=2)
    with pytest.raises(ConvergenceError, match="stopped after 2 iterations"):
        call(model, tol=1e-12, max_iter=2, strict=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        call(model, tol=0, max_iter=2)  # fixed sweeps: no warning


def test_policy_iteration_exact_max_iter():
    model = _random_mdp(200, seed=6)
    with pytest.raises(ConvergenceError, match="policy_iteration stopped after 1 iterations"):
        policy_iteration(model, max_iter=1, strict=True)


# ---- bad input --------------------------------------------------------------------------------
@pytest.fixture
def small() -> TabularMDP:
    avail = np.array([[True, True], [True, False], [True, True]])
    T = sp.csr_matrix(np.full((6, 3), 1 / 3))
    return TabularMDP(T, np.ones((3, 2)), 0.9, available=avail)


@pytest.mark.parametrize(
    ("kwargs", "exc", "match"),
    [
        ({"tol": -1.0}, ModelError, r"tol must be finite and >= 0; got -1.0"),
        ({"tol": float("nan")}, ModelError, r"tol must be finite"),
        ({"tol": "1"}, ModelTypeError, r"tol must be a number; got str"),
        ({"max_iter": 0}, ModelError, r"max_iter must be >= 1; got 0"),
        ({"max_iter": 2.5}, ModelTypeError, r"max_iter must be an int; got float"),
        ({"method": "sor"}, ModelError, r"method must be one of 'jacobi', 'gauss-seidel'; got 'sor'"),
        ({"values0": np.zeros(2)}, ModelError, r"values0 must have shape \(3,\); got \(2,\)"),
        ({"values0": np.array([0, np.nan, 0])}, ModelError, r"values0\[1\] is nan"),
        ({"n_threads": 0}, ModelError, r"n_threads must lie in \[1, \d+\]"),
        ({"n_threads": 1.0}, ModelTypeError, r"n_threads must be an int or None"),
    ],
)
def test_value_iteration_bad_arguments(small, kwargs, exc, match):
    with pytest.raises(exc, match=match):
        value_iteration(small, **kwargs)


def test_bad_model_kind():
    with pytest.raises(ModelTypeError, match="model must be a TabularMDP or an SMDP; got dict"):
        value_iteration({})


@pytest.mark.parametrize(
    ("policy", "exc", "match"),
    [
        (np.array([0, 0]), ModelError, r"deterministic policy must have shape \(3,\); got \(2,\)"),
        (np.array([0.0, 0.0, 0.0]), ModelTypeError, r"integer action indices; got dtype float64"),
        (np.array([0, 2, 0]), ModelError, r"policy\[1\] = 2 is not an action index in \[0, 2\)"),
        (np.array([0, 1, 0]), ModelError, r"action 1 in state 1, where it is not available"),
        (np.full((3, 3), 1 / 3), ModelError, r"stochastic policy must have shape \(3, 2\); got \(3, 3\)"),
        (np.array([[0.5, 0.5], [1.0, 0.0], [0.7, 0.7]]), ModelError, r"in state 2 sum to 1.4, expected 1"),
        (np.array([[0.5, 0.5], [1.0, 0.0], [1.5, -0.5]]), ModelError, r"action 1 in state 2 is -0.5"),
        (np.array([[0.5, 0.5], [0.5, 0.5], [1, 0]]), ModelError, r"probability 0.5 on action 1 in state 1"),
        (np.zeros((3, 2, 2, 1)), ModelError, r"policy must have shape \(3,\) \(actions\) or \(3, 2\)"),
    ],
)
def test_bad_policies(small, policy, exc, match):
    with pytest.raises(exc, match=match):
        policy_evaluation(small, policy)
    with pytest.raises(exc, match=match):
        occupancy(small, policy, np.ones(3))


def test_bad_soft_arguments(small):
    with pytest.raises(ModelError, match=r"rewards must have shape \(S,\) = \(3,\) or \(S, A\) = \(3, 2\)"):
        soft_value_iteration(small, rewards=np.zeros(4))
    with pytest.raises(ModelError, match="reward of state 2 is nan"):
        soft_value_iteration(small, rewards=np.array([0, 1, np.nan]))
    with pytest.raises(ModelError, match="reward of state 1, action 0 is inf"):
        soft_value_iteration(small, rewards=np.array([[0, 0], [np.inf, 0], [0, 0]]))
    with pytest.raises(ModelTypeError, match="rewards must be a float array; got dtype bool"):
        soft_value_iteration(small, rewards=np.ones(3, dtype=bool))
    with pytest.raises(ModelError, match="temperature must be finite and > 0; got 0"):
        soft_value_iteration(small, temperature=0)
    with pytest.raises(ModelError, match="horizon must be >= 1; got 0"):
        soft_value_iteration(small, horizon=0)
    with pytest.raises(ModelTypeError, match="horizon must be an int or None; got float"):
        soft_value_iteration(small, horizon=2.0)
    # nan in the unavailable pair's reward override is ignored (never used)
    r = np.array([[0, 0], [0, np.nan], [0, 0]])
    assert np.isfinite(soft_value_iteration(small, rewards=r).values).all()


def test_bad_occupancy_arguments(small):
    pol = np.zeros(3, int)
    with pytest.raises(ModelError, match=r"start must have shape \(3,\); got \(2,\)"):
        occupancy(small, pol, np.ones(2))
    with pytest.raises(ModelError, match=r"start\[0\] is inf"):
        occupancy(small, pol, np.array([np.inf, 0, 0]))
    with pytest.raises(ModelError, match="per_step=True needs a finite-horizon policy"):
        occupancy(small, pol, np.ones(3), per_step=True)
    with pytest.raises(ModelError, match=r"finite-horizon policy must have shape \(H, 3, 2\)"):
        occupancy(small, np.ones((2, 3, 3)) / 3, np.ones(3))
    bad = np.full((2, 3, 2), 0.5)
    bad[0, 1] = [1.0, 0.0]
    with pytest.raises(
        ModelError, match=r"policy at step 1: policy puts probability 0\.5 on action 1 in state 1"
    ):
        occupancy(small, bad, np.ones(3))
    with pytest.raises(ModelError, match="method must be one of 'exact', 'iterative', 'auto'; got 'lu'"):
        occupancy(small, pol, np.ones(3), method="lu")


def test_bad_policy_iteration_arguments(small):
    with pytest.raises(ModelError, match="evaluation must be one of 'exact', 'modified'"):
        policy_iteration(small, evaluation="fast")
    with pytest.raises(ModelError, match="eval_sweeps must be >= 0; got -1"):
        policy_iteration(small, evaluation="modified", eval_sweeps=-1)
    with pytest.raises(ModelError, match="policy0 must be deterministic"):
        policy_iteration(small, policy0=np.array([[1, 0], [1, 0], [1, 0]], dtype=float))


def _raw_smdp(**changes) -> SMDP:
    base = dict(
        indptr=np.array([0, 1, 2], dtype=np.int64),
        indices=np.array([1, 0], dtype=np.int32),
        weights=np.array([0.5, 0.5]),
        rewards=np.zeros((2, 1)),
        terminal=np.zeros(2, dtype=bool),
        terminal_values=np.zeros(2),
        available=np.ones((2, 1), dtype=bool),
    )
    base.update(changes)
    return SMDP(**base)


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"indices": np.array([1, 2], dtype=np.int32)}, r"state 1, action 0: weight 0.5 to successor 2"),
        ({"indices": np.array([-1, 0], dtype=np.int32)}, r"state 0, action 0: weight 0.5 to successor -1"),
        ({"weights": np.array([np.nan, 0.5])}, r"state 0, action 0: weight nan"),
        ({"weights": np.array([0.5, -0.1])}, r"state 1, action 0: weight -0.1"),
        ({"weights": np.array([1.5, 0.5])}, r"state 0, action 0: weights sum to 1.5 > 1"),
        ({"rewards": np.array([[0.0], [np.nan]])}, r"state 1, action 0: reward is nan"),
        ({"indptr": np.array([0, 2, 1], dtype=np.int64)}, r"indptr must start at 0, never decrease"),
        ({"indptr": np.array([0, 2], dtype=np.int64)}, r"indptr must have S\*A \+ 1 = 3 entries"),
        ({"available": np.zeros((2, 1), dtype=bool)}, r"state 0 is not terminal and has no available action"),
        (
            {"terminal": np.array([True, False]), "terminal_values": np.array([np.inf, 0])},
            r"terminal state 0: terminal value is inf",
        ),
    ],
)
def test_malformed_smdp_is_refused_not_crashed(changes, match):
    with pytest.raises(ModelError, match=match):
        value_iteration(_raw_smdp(**changes))


def test_smdp_solved_directly_equals_tabular():
    model = _random_mdp(40, seed=7)
    a = value_iteration(model)
    b = value_iteration(model.to_smdp())
    np.testing.assert_array_equal(a.values, b.values)
    # a copy that is not canonical (rows left at terminal states) is still handled
    term = np.zeros(40, dtype=bool)
    term[:3] = True
    s = model.to_smdp()
    raw = SMDP(s.indptr, s.indices, s.weights, s.rewards, term, np.arange(40.0) * term, s.available)
    canon = SMDP.from_arrays(
        s.weight_matrix(), s.rewards, terminal=term, terminal_values=np.arange(40.0) * term
    )
    np.testing.assert_allclose(value_iteration(raw).values, value_iteration(canon).values, atol=1e-12)
    pol = value_iteration(raw).policy
    np.testing.assert_allclose(
        occupancy(raw, pol, np.ones(40)), occupancy(canon, pol, np.ones(40)), atol=1e-12
    )


# ---- warm starts, callbacks, fused small-model paths --------------------------------------------
@pytest.mark.parametrize("terminal", [False, True])
def test_soft_warm_start_same_fixed_point_fewer_sweeps(terminal):
    model = _random_mdp(60, seed=7)
    if terminal:
        model = model.replace(terminal=np.arange(60) % 7 == 0)
    rng = np.random.default_rng(3)
    r = rng.normal(size=60)
    first = soft_value_iteration(model, rewards=r, tol=1e-10)
    r2 = r + 1e-3 * rng.normal(size=60)
    cold = soft_value_iteration(model, rewards=r2, tol=1e-10)
    warm = soft_value_iteration(model, rewards=r2, tol=1e-10, values0=first.values)
    d = ref.dense(model)
    V, _, PI = ref.soft_values(model, np.repeat(r2[:, None], d.A, axis=1), np.where(d.terminal, r2, 0.0), 1.0)
    assert cold.converged and warm.converged
    assert warm.iterations < (0.75 if terminal else 1.0) * cold.iterations
    for res in (cold, warm):
        np.testing.assert_allclose(res.values, V, rtol=0, atol=1e-10 * _scale(V))
        assert res.error_bound <= 1e-10
    np.testing.assert_allclose(warm.values, cold.values, rtol=0, atol=2e-10 * _scale(V))
    np.testing.assert_allclose(warm.policy[~d.terminal], PI[~d.terminal], rtol=0, atol=1e-8)
    # a bad start far away still converges to the same point (the bound holds from any start)
    far = soft_value_iteration(model, rewards=r2, tol=1e-10, values0=np.full(60, 1e3))
    np.testing.assert_allclose(far.values, V, rtol=0, atol=1e-10 * _scale(V))
    with pytest.raises(ModelError, match=r"values0\[2\] is nan"):
        soft_value_iteration(model, values0=np.array([0, 0, np.nan] + [0] * 57))
    with pytest.raises(ModelError, match=r"values0 must have shape \(60,\)"):
        soft_value_iteration(model, values0=np.zeros(3))


@SETTINGS
@given(model=any_model, data=st.data())
def test_callback_loop_equals_fused_kernel(model, data):
    """The per-sweep Python loop (taken with a callback) and the fused kernel agree bit for bit."""
    seen: list[tuple[int, float]] = []
    r = np.random.default_rng(data.draw(st.integers(0, 2**16))).normal(size=model.n_states)
    for run in (
        lambda **k: value_iteration(model, tol=1e-9, **k),
        lambda **k: soft_value_iteration(model, rewards=r, tol=1e-9, **k),
        lambda **k: soft_value_iteration(model, tol=0, max_iter=7, **k),
    ):
        seen.clear()
        a = run()
        b = run(callback=lambda i, bnd: seen.append((i, bnd)))
        np.testing.assert_array_equal(a.values, b.values)
        assert (a.iterations, a.converged, a.error_bound) == (b.iterations, b.converged, b.error_bound)
        assert [i for i, _ in seen] == list(range(1, b.iterations + 1))
        if a.converged:  # equal, or both below the smallest normal (a subnormal gamma underflows)
            assert seen[-1][1] == b.error_bound or max(seen[-1][1], b.error_bound) < np.finfo(float).tiny


def test_callback_reports_decreasing_bounds():
    model = _random_mdp(40, seed=2)
    seen: list[tuple[int, float]] = []
    for fn in (
        lambda cb: value_iteration(model, tol=1e-8, callback=cb),
        lambda cb: value_iteration(model, tol=1e-8, method="gauss-seidel", callback=cb),
        lambda cb: policy_iteration(model, callback=cb),
        lambda cb: policy_iteration(model, evaluation="modified", tol=1e-8, callback=cb),
    ):
        seen.clear()
        res = fn(lambda i, b: seen.append((i, b)))
        assert [i for i, _ in seen] == list(range(1, len(seen) + 1)) and len(seen) == res.iterations
        bounds = [b for _, b in seen]
        assert bounds[-1] == pytest.approx(res.error_bound, rel=1e-12, abs=1e-15)
        assert bounds[-1] < bounds[0]


def test_exact_solves_dense_and_sparse_paths_agree(monkeypatch):
    from hmdp.solvers import _common

    model = _random_mdp(80, seed=5).replace(terminal=np.arange(80) % 9 == 0)
    soft = soft_value_iteration(model, tol=1e-10)
    start = np.random.default_rng(0).normal(size=80)
    dense_mu = occupancy(model, soft.policy, start)
    dense_v = policy_evaluation(model, soft.policy)
    monkeypatch.setattr(_common, "use_dense", lambda prep: False)  # the sparse SuperLU path
    np.testing.assert_allclose(occupancy(model, soft.policy, start), dense_mu, rtol=0, atol=1e-10)
    np.testing.assert_allclose(policy_evaluation(model, soft.policy), dense_v, rtol=0, atol=1e-10)
    np.testing.assert_allclose(dense_mu, ref.occupancy(model, soft.policy, start), rtol=0, atol=1e-10)


def test_overflowing_exact_evaluation_keeps_terminal_values_fixed():
    # state 1 terminal; the others' values overflow: the solve's inf / nan must not reach state 1
    P = np.zeros((2, 3, 3))
    P[0, 0, 0] = P[1, 0, 1] = 1.0
    P[:, 1, 1] = 1.0
    P[0, 2, 2] = P[1, 2, 1] = 1.0
    m = TabularMDP.from_arrays(P, np.full((3, 2), 1.7e308), 0.99, terminal=np.array([False, True, False]))
    with pytest.warns(ValueOverflowWarning):
        v = policy_evaluation(m, np.zeros(3, dtype=np.int64))
    assert v[1] == 0.0 and not np.isfinite(v[[0, 2]]).any()
