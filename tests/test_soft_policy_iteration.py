"""Soft policy iteration and the sparse exact policy solves, against dense numpy references."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hmdp import SMDP, ModelError, TabularMDP
from hmdp.solvers import SolverCache, occupancy, policy_evaluation, soft_value_iteration
from hmdp.solvers._common import DENSE_ALWAYS_STATES, prepare, use_dense
from tests import reference as ref
from tests.strategies import mdps, proper_mdps, smdps

SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _scale(v: np.ndarray) -> float:
    return 1.0 + float(np.abs(v).max())


def _sparse_mdp(S: int, *, seed: int, gamma: float = 0.95, terminal: bool = True) -> TabularMDP:
    """A model above the dense threshold with 3 successors per row (the sparse LU path)."""
    rng = np.random.default_rng(seed)
    A, k = 4, 3
    rows = np.repeat(np.arange(S * A), k)
    cols = rng.integers(0, S, size=S * A * k)
    T = sp.csr_matrix((rng.random(S * A * k) + 0.1, (rows, cols)), shape=(S * A, S))
    T = sp.csr_matrix(sp.diags(1.0 / np.asarray(T.sum(axis=1)).ravel()) @ T)
    term = (np.arange(S) % 11 == 0) if terminal else None
    avail = rng.random((S, A)) < 0.8
    avail[:, 0] = True
    return TabularMDP(T, rng.normal(size=(S, A)), gamma, terminal=term, available=avail)


def _reference(model, rewards, temperature=1.0):
    d = ref.dense(model)
    if rewards is None:
        return d, *ref.soft_values(model, d.R, d.tv, temperature)
    if rewards.ndim == 1:
        R, tv = np.repeat(rewards[:, None], d.A, axis=1), np.where(d.terminal, rewards, 0.0)
    else:
        R, tv = rewards, d.tv
    return d, *ref.soft_values(model, R, tv, temperature)


@SETTINGS
@given(
    data=st.data(),
    model=st.one_of(mdps(), smdps()),
    kind=st.sampled_from(["model", "state", "pair"]),
    temperature=st.sampled_from([1.0, 0.3, 3.0]),
    warm=st.booleans(),
)
def test_policy_iteration_matches_dense_reference(data, model, kind, temperature, warm):
    rng = np.random.default_rng(data.draw(st.integers(0, 2**16)))
    S, A = model.n_states, model.n_actions
    rewards = {"model": None, "state": rng.normal(size=S), "pair": rng.normal(size=(S, A))}[kind]
    d, V, Q, PI = _reference(model, rewards, temperature)
    values0 = rng.normal(size=S) * 10 if warm else None
    # 1e-10 per unit of |V|: an absolute 1e-10 on values near 1,400 at gamma 0.99 is under float64's
    # rounding floor, which the bound counts (docs/guide.md)
    tol = 1e-10 * _scale(V)
    res = soft_value_iteration(
        model, rewards=rewards, temperature=temperature, tol=tol, method="policy-iteration", values0=values0
    )
    assert res.converged and res.error_bound <= tol
    atol = tol + 1e-12 * _scale(V)
    np.testing.assert_allclose(res.values, V, rtol=0, atol=atol)
    live = ~d.terminal
    np.testing.assert_allclose(res.q[live], Q[live], rtol=0, atol=atol)
    np.testing.assert_allclose(res.policy[live], PI[live], rtol=0, atol=1e-8)
    np.testing.assert_allclose(res.policy.sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(res.values[d.terminal], (d.tv if kind != "state" else rewards)[d.terminal])


@SETTINGS
@given(model=proper_mdps())
def test_policy_iteration_gamma_one_proper(model):
    # every soft policy is proper (a route to the terminal state has positive probability); the
    # rewards pay for more than the entropy bonus (<= log A a step), so soft values are finite
    d = ref.dense(model)
    r = d.R - np.log(d.A) - 0.5
    d, V, _, _ = _reference(model, r)
    res = soft_value_iteration(model, rewards=r, tol=1e-9, method="policy-iteration")
    assert res.converged
    np.testing.assert_allclose(res.values, V, rtol=0, atol=1e-8 * _scale(V))


@pytest.mark.parametrize("terminal", [False, True])
def test_sparse_path_policy_iteration_and_occupancy(terminal):
    model = _sparse_mdp(400, seed=1, terminal=terminal)
    prep = prepare(model)
    assert model.n_states > DENSE_ALWAYS_STATES and not use_dense(prep)
    rng = np.random.default_rng(2)
    r = rng.normal(size=400)
    _, V, _, PI = _reference(model, r)
    vi = soft_value_iteration(model, rewards=r, tol=1e-10)
    pi_ = soft_value_iteration(model, rewards=r, tol=1e-10, method="policy-iteration")
    np.testing.assert_allclose(pi_.values, V, rtol=0, atol=1e-10 * _scale(V))
    np.testing.assert_allclose(pi_.values, vi.values, rtol=0, atol=2e-10 * _scale(V))
    assert pi_.iterations <= 8  # quadratic convergence: a handful of exact solves
    # warm start from a nearby reward takes fewer solves and reaches the same point
    r2 = r + 1e-2 * rng.normal(size=400)
    cold = soft_value_iteration(model, rewards=r2, tol=1e-10, method="policy-iteration")
    warm = soft_value_iteration(model, rewards=r2, tol=1e-10, method="policy-iteration", values0=pi_.values)
    assert warm.iterations < cold.iterations
    np.testing.assert_allclose(warm.values, cold.values, rtol=0, atol=2e-10 * _scale(V))
    # exact occupancy and policy evaluation on the sparse path equal the dense numpy solves
    start = rng.normal(size=400)
    expect = ref.occupancy(model, PI, start)
    np.testing.assert_allclose(occupancy(model, PI, start), expect, rtol=0, atol=1e-10 * _scale(expect))
    det = vi.policy.argmax(axis=1)
    v_ref = ref.policy_values(model, det)
    np.testing.assert_allclose(policy_evaluation(model, det), v_ref, rtol=0, atol=1e-10 * _scale(v_ref))


def test_policy_iteration_counts_and_warns():
    model = _sparse_mdp(300, seed=3, gamma=0.99)
    with pytest.warns(match="stopped after 1 iterations"):
        res = soft_value_iteration(model, tol=1e-12, max_iter=1, method="policy-iteration")
    assert not res.converged and res.error_bound > 1e-12
    # the reported bound is a true bound on the returned values
    _, V, _, _ = _reference(model, None)
    assert np.abs(res.values - V).max() <= res.error_bound * (1 + 1e-9)


def test_policy_iteration_bad_arguments():
    model = _sparse_mdp(20, seed=4)
    with pytest.raises(ModelError, match="method must be one of 'value-iteration', 'policy-iteration'"):
        soft_value_iteration(model, method="newton")
    with pytest.raises(ModelError, match="method='policy-iteration' is for the infinite horizon"):
        soft_value_iteration(model, horizon=3, method="policy-iteration")


@pytest.mark.parametrize("S", [2, 300])
def test_policy_iteration_never_terminating_model_is_an_error(S):
    # an SMDP whose rows keep all weight and no terminal state (a TabularMDP refuses this at
    # construction): the soft policy's linear system (I - P) is singular
    model = SMDP.from_arrays(sp.identity(S, format="csr"), -np.ones((S, 1)))
    with pytest.raises(ModelError, match=r"soft policy iteration: the linear system .* is singular"):
        soft_value_iteration(model, method="policy-iteration")


def _count_calls(monkeypatch: pytest.MonkeyPatch, module, name: str) -> list[int]:
    """Count the calls of ``module.name`` (``[n]``, updated in place)."""
    calls = [0]
    real = getattr(module, name)

    def counted(*a, **k):
        calls[0] += 1
        return real(*a, **k)

    monkeypatch.setattr(module, name, counted)
    return calls


def _count_factors(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Count the factorizations ``soft_value_iteration`` runs (chord steps run none)."""
    from hmdp.solvers import _soft

    return _count_calls(monkeypatch, _soft, "policy_factor")


def test_auto_sweeps_near_the_fixed_point_and_newton_far_from_it():
    model = _sparse_mdp(400, seed=5, gamma=0.99)
    rng = np.random.default_rng(6)
    r = rng.normal(size=400)
    _, V, _, _ = _reference(model, r)
    cold_vi = soft_value_iteration(model, rewards=r, tol=1e-10)
    assert cold_vi.iterations > 50  # far: value iteration alone would need many sweeps
    seen: list[int] = []
    cache = SolverCache()
    auto = soft_value_iteration(
        model, rewards=r, tol=1e-10, method="auto", callback=lambda i, b: seen.append(i), cache=cache
    )
    assert auto.converged and auto.iterations <= 15  # switched to Newton / chord steps after 50 sweeps
    assert len(seen) == 50 + auto.iterations  # the callback count restarts at the switch
    np.testing.assert_allclose(auto.values, V, rtol=0, atol=1e-10 * _scale(V))
    # without a cache the next solve probes with sweeps again; with it, it starts with Newton steps
    assert cache.newton
    r_far = rng.normal(size=400)
    _, V_far, _, _ = _reference(model, r_far)
    seen.clear()
    far = soft_value_iteration(
        model, rewards=r_far, tol=1e-10, method="auto", callback=lambda i, b: seen.append(i), cache=cache
    )
    assert far.converged and len(seen) == far.iterations <= 15
    np.testing.assert_allclose(far.values, V_far, rtol=0, atol=1e-10 * _scale(V_far))
    # a start at the fixed point converges at its first check, and the cache forgets the switch:
    # from then on a near start (a slightly different reward) is bit for bit value iteration
    at = soft_value_iteration(model, rewards=r_far, tol=1e-10, values0=far.values, method="auto", cache=cache)
    assert at.converged and at.iterations == 1 and not cache.newton
    r2 = r_far + 1e-12 * rng.normal(size=400)
    near_vi = soft_value_iteration(model, rewards=r2, tol=1e-10, values0=far.values)
    near_auto = soft_value_iteration(
        model, rewards=r2, tol=1e-10, values0=far.values, method="auto", cache=cache
    )
    assert near_vi.iterations <= 50
    np.testing.assert_array_equal(near_auto.values, near_vi.values)
    assert near_auto.iterations == near_vi.iterations
    # undiscounted models stay with value iteration (no switch)
    T = sp.csr_matrix(np.array([[0.5, 0.5], [0.0, 1.0]]))
    m1 = TabularMDP(T, -np.ones((2, 1)), 1.0, terminal=np.array([False, True]))
    a = soft_value_iteration(m1, method="auto")
    b = soft_value_iteration(m1)
    np.testing.assert_array_equal(a.values, b.values)


@pytest.mark.parametrize("S", [60, 400])  # the dense and the sparse factor
def test_auto_chord_steps_reuse_the_last_factor(monkeypatch, S):
    # a sequence of nearby rewards, as CHIRL's epochs give: after the first solve, the occupancy's
    # factor of the last policy serves as the Jacobian and most solves refactor nothing
    model = _sparse_mdp(S, seed=12, gamma=0.99)
    factors = _count_factors(monkeypatch)
    rng = np.random.default_rng(13)
    r = rng.normal(size=S)
    v = None
    per_solve = []
    cache = SolverCache()
    for _ in range(6):
        before = factors[0]
        res = soft_value_iteration(model, rewards=r, tol=1e-10, method="auto", values0=v, cache=cache)
        per_solve.append(factors[0] - before)
        _, V, _, _ = _reference(model, r)
        assert res.converged and res.error_bound <= 1e-10
        np.testing.assert_allclose(res.values, V, rtol=0, atol=1e-10 * _scale(V))
        occupancy(model, res.policy, np.ones(S), method="auto", cache=cache)  # keeps its factor
        v = res.values
        r = r + 0.01 * rng.normal(size=S)
    assert per_solve[0] >= 1
    assert sum(per_solve[1:]) <= 2, per_solve


def test_auto_recovers_from_a_poor_stale_factor(monkeypatch):
    # the cached factor belongs to an unrelated policy: the chord step does not contract, the next
    # step refactors, and the result still meets the bound
    from hmdp.solvers._common import policy_factor

    model = _sparse_mdp(400, seed=14, gamma=0.99)
    prep = prepare(model)
    rng = np.random.default_rng(15)
    junk = rng.random((400, 4)) * prep.available
    junk /= junk.sum(axis=1, keepdims=True)
    cache = SolverCache()
    cache.keep(policy_factor(prep, junk, what="test"))
    cache.newton = True  # straight to Newton / chord steps
    factors = _count_factors(monkeypatch)
    r = 5 * rng.normal(size=400)
    res = soft_value_iteration(model, rewards=r, tol=1e-10, method="auto", cache=cache)
    _, V, _, _ = _reference(model, r)
    assert res.converged and res.error_bound <= 1e-10
    np.testing.assert_allclose(res.values, V, rtol=0, atol=1e-10 * _scale(V))
    assert factors[0] >= 1


def test_solver_cache_state_round_trip_and_errors():
    # a cache rebuilt from its state_dict gives the next solve bit for bit (what a checkpoint needs)
    model = _sparse_mdp(300, seed=18, gamma=0.99)
    rng = np.random.default_rng(19)
    r = rng.normal(size=300)
    a = SolverCache()
    first = soft_value_iteration(model, rewards=r, method="auto", cache=a)
    occupancy(model, first.policy, np.ones(300), cache=a)
    b = SolverCache()
    b.load_state_dict({k: v.copy() for k, v in a.state_dict().items()})
    assert b.newton == a.newton and "policy" in repr(b)
    r2 = r + 0.01 * rng.normal(size=300)
    x = soft_value_iteration(model, rewards=r2, method="auto", values0=first.values, cache=a)
    y = soft_value_iteration(model, rewards=r2, method="auto", values0=first.values, cache=b)
    np.testing.assert_array_equal(x.values, y.values)
    assert x.iterations == y.iterations
    # one cache per model: a factor of another model is refused by name
    other = _sparse_mdp(200, seed=20, gamma=0.99)
    with pytest.raises(ModelError, match="SolverCache: it holds a factor of another model"):
        soft_value_iteration(other, method="auto", cache=a)
    c = SolverCache()
    c.load_state_dict(a.state_dict())
    with pytest.raises(ModelError, match=r"SolverCache: the loaded policy has shape \(300, 4\)"):
        soft_value_iteration(other, method="auto", cache=c)
    with pytest.raises(TypeError, match=r"cache must be a hmdp\.solvers\.SolverCache"):
        soft_value_iteration(model, method="auto", cache={})
    with pytest.raises(TypeError, match=r"cache must be a hmdp\.solvers\.SolverCache"):
        occupancy(model, first.policy, np.ones(300), cache="x")
    with pytest.raises(TypeError, match="needs 'newton' and 'policy'"):
        SolverCache().load_state_dict({"newton": True})
    with pytest.raises(ModelError, match="'policy' must be 2-D"):
        SolverCache().load_state_dict({"newton": True, "policy": np.ones(3)})


def test_policy_factor_solves_both_systems():
    from hmdp.solvers._common import dense_policy_matrix, policy_factor

    for S in (50, 500):  # dense and sparse
        model = _sparse_mdp(S, seed=16)
        prep = prepare(model)
        pol = soft_value_iteration(model, tol=1e-10).policy
        M = np.eye(S) - dense_policy_matrix(prep, pol)
        b = np.random.default_rng(17).normal(size=S)
        for _ in range(2):  # the second sparse factor runs in the stored order
            f = policy_factor(prep, pol, what="test")
            np.testing.assert_allclose(M @ f.solve(b), b, rtol=0, atol=1e-10)
            np.testing.assert_allclose(M.T @ f.solve(b, transpose=True), b, rtol=0, atol=1e-10)
        assert use_dense(prep) == (S <= DENSE_ALWAYS_STATES)


def test_auto_keeps_sweeping_where_a_sparse_lu_would_fill_in():
    from hmdp.domains import goalnav
    from hmdp.solvers._common import cheap_lu

    rand = _sparse_mdp(3000, seed=8, gamma=0.99)  # an expander: LU fill grows like S^2
    grid = goalnav.make_mdp(size=60)  # 3,600 states of a grid: its envelope is narrow
    assert rand.n_states > 2000 and grid.n_states > 2000
    assert not cheap_lu(prepare(rand)) and cheap_lu(prepare(grid))
    r = np.random.default_rng(9).normal(size=3000)
    a = soft_value_iteration(rand, rewards=r, method="auto")
    b = soft_value_iteration(rand, rewards=r)
    np.testing.assert_array_equal(a.values, b.values)


def test_occupancy_auto_is_exact_or_iterative_by_fill():
    from hmdp.domains import goalnav

    for model in (_sparse_mdp(2500, seed=10), goalnav.make_mdp(size=50)):
        pol = soft_value_iteration(model, tol=1e-10).policy
        start = np.random.default_rng(11).normal(size=model.n_states)
        exact = occupancy(model, pol, start)
        auto = occupancy(model, pol, start, method="auto", tol=1e-10)
        assert np.abs(auto - exact).sum() <= 1e-9 * _scale(exact)


def _count_occupancy_factors(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Count the factorizations ``occupancy`` runs (a refinement on a kept factor runs none)."""
    from hmdp.solvers import _occupancy

    return _count_calls(monkeypatch, _occupancy, "policy_solve")


def _near_policy(prep, pol: np.ndarray, rng: np.random.Generator, eps: float) -> np.ndarray:
    """``pol`` mixed with a random policy over the available actions (weight ``eps``)."""
    junk = rng.random(pol.shape) * prep.available
    junk /= np.maximum(junk.sum(axis=1, keepdims=True), 1e-300)
    out = (1 - eps) * pol + eps * junk
    return out / out.sum(axis=1, keepdims=True)


@pytest.mark.parametrize("S", [60, 400])  # the dense and the sparse factor
def test_occupancy_refines_on_the_soft_solves_factor(monkeypatch, S):
    # after a soft solve with a cache, the occupancy of its policy reuses the solve's last sparse
    # factor (of a nearby policy) by iterative refinement: no factorization, the dense answer to
    # rounding; a dense factor is cheaper to rebuild than to refine on
    model = _sparse_mdp(S, seed=21, gamma=0.99)
    rng = np.random.default_rng(22)
    r = rng.normal(size=S)
    cache = SolverCache()
    soft_value_iteration(model, rewards=r, method="policy-iteration", tol=1e-10)  # (no cache: no effect)
    cache.newton = True
    res = soft_value_iteration(model, rewards=r, method="auto", tol=1e-10, cache=cache)
    start = rng.normal(size=S)  # signed, as CHIRL's nu_D
    want = ref.occupancy(model, res.policy, start)
    factors = _count_occupancy_factors(monkeypatch)
    got = occupancy(model, res.policy, start, method="exact", cache=cache)
    refactored = int(use_dense(prepare(model)))
    assert factors[0] == refactored
    assert np.abs(got - want).sum() <= 1e-11 * np.abs(want).sum()
    # without a cache the same call factors, and agrees to rounding
    plain = occupancy(model, res.policy, start, method="exact")
    assert factors[0] == refactored + 1
    assert np.abs(got - plain).sum() <= 1e-11 * np.abs(want).sum()


def test_occupancy_refinement_gives_up_on_a_far_factor(monkeypatch):
    # the kept factor is of an unrelated policy: refinement does not contract, so the occupancy
    # factors afresh, keeps that factor, and the answer is exact
    from hmdp.solvers._common import policy_factor

    model = _sparse_mdp(400, seed=23, gamma=0.99)
    prep = prepare(model)
    rng = np.random.default_rng(24)
    pol = soft_value_iteration(model, rewards=5 * rng.normal(size=400), tol=1e-10).policy
    far = _near_policy(prep, np.eye(4)[np.argmin(pol, axis=1)] * prep.available, rng, 0.5)
    cache = SolverCache()
    cache.keep(policy_factor(prep, far, what="test"))
    factors = _count_occupancy_factors(monkeypatch)
    start = rng.random(400)
    got = occupancy(model, pol, start, cache=cache)
    assert factors[0] == 1
    assert cache.factor(prep, "test").probs is not far  # the new factor is kept
    want = ref.occupancy(model, pol, start)
    assert np.abs(got - want).sum() <= 1e-11 * np.abs(want).sum()
    # a factor of another model is refused by name, as by the soft solve
    other = _sparse_mdp(200, seed=25, gamma=0.99)
    with pytest.raises(ModelError, match="SolverCache: it holds a factor of another model"):
        occupancy(other, soft_value_iteration(other).policy, np.ones(200), cache=cache)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    data=st.data(),
    model=st.one_of(
        mdps(),
        smdps(),
        # above the dense threshold: the sparse factors that refinement works on
        st.builds(
            _sparse_mdp,
            st.integers(DENSE_ALWAYS_STATES + 1, 260),
            seed=st.integers(0, 2**16),
            gamma=st.sampled_from([0.5, 0.9, 0.99]),
            terminal=st.booleans(),
        ),
    ),
    eps=st.sampled_from([1e-6, 1e-3, 0.05, 0.5]),
)
def test_occupancy_with_a_cache_meets_the_exact_answer(data, model, eps):
    # whatever the kept factor (a policy at distance eps), refinement either meets its guaranteed
    # bound or gives way to a fresh factorization: the answer is the dense one to rounding
    from hmdp.solvers._common import policy_factor

    rng = np.random.default_rng(data.draw(st.integers(0, 2**16)))
    prep = prepare(model)
    pol = soft_value_iteration(model, rewards=rng.normal(size=model.n_states), tol=1e-10).policy
    cache = SolverCache()
    cache.keep(policy_factor(prep, _near_policy(prep, pol, rng, eps), what="test"))
    start = rng.normal(size=model.n_states)
    want = ref.occupancy(model, pol, start)
    got = occupancy(model, pol, start, cache=cache)
    assert np.abs(got - want).sum() <= 1e-10 * (np.abs(want).sum() + np.abs(start).sum())
