"""The fused finite-horizon kernels (hmdp/solvers/_horizon_kernels.py) behind the horizon=H paths.

Oracles: a dense numpy recursion written here from the semantics of the per-step kernels (terminal
states held at their value with a uniform policy, unavailable actions at -inf), the per-step kernels
themselves (``soft_step``, ``push_forward``) on models large enough to take the parallel path, and
``numpy.exp`` for the vectorisable exponential.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st

from hmdp import SMDP, ModelError
from hmdp.solvers import _horizon_kernels as HK
from hmdp.solvers import occupancy, soft_value_iteration
from hmdp.solvers._common import prepare
from tests.strategies import mdps


def _dense_fh(model, rewards, horizon: int, temperature: float):
    """V [H, S], Q [H, S, A], pi [H, S, A] of the finite-horizon soft recursion, dense."""
    prep = prepare(model)
    S, A = prep.n_states, prep.n_actions
    W = prep.weight_matrix().toarray().reshape(S, A, S)
    r = np.asarray(rewards, dtype=float)
    R = np.broadcast_to(r[:, None], (S, A)) if r.ndim == 1 else r
    tv = np.where(prep.terminal, r, 0.0) if r.ndim == 1 else prep.terminal_values
    V = np.zeros((horizon + 1, S))
    Q = np.zeros((horizon, S, A))
    PI = np.zeros((horizon, S, A))
    for t in range(horizon - 1, -1, -1):
        q = R + W @ V[t + 1]
        q = np.where(prep.available, q, -np.inf)
        m = q.max(axis=1, keepdims=True) / temperature
        with np.errstate(divide="ignore"):
            v = temperature * (m[:, 0] + np.log(np.exp(q / temperature - m).sum(axis=1)))
        pi = np.exp((q - v[:, None]) / temperature)
        n_av = prep.available.sum(axis=1, keepdims=True)
        uniform = np.where(n_av > 0, prep.available / np.maximum(n_av, 1), 1.0 / A)
        term = prep.terminal
        q[term] = tv[term, None]
        v[term] = tv[term]
        pi[term] = uniform[term]
        Q[t], V[t], PI[t] = q, v, pi
    return V[:horizon], Q, PI


def _dense_occupancy(model, pi: np.ndarray, start: np.ndarray) -> np.ndarray:
    prep = prepare(model)
    S, A = prep.n_states, prep.n_actions
    W = prep.weight_matrix().toarray().reshape(S, A, S)
    D = np.zeros((pi.shape[0] + 1, S))
    D[0] = start
    for t in range(pi.shape[0]):
        D[t + 1] = np.einsum("s,sa,sap->p", D[t] * ~prep.terminal, pi[t], W)
    return D


@settings(max_examples=60, deadline=None)
@given(
    model=mdps(),
    horizon=st.integers(1, 7),
    temperature=st.sampled_from([0.3, 1.0, 2.5]),
    state_reward=st.booleans(),
    seed=st.integers(0, 2**31 - 1),
)
def test_fused_horizon_paths_match_dense_recursion(model, horizon, temperature, state_reward, seed):
    rng = np.random.default_rng(seed)
    S, A = model.n_states, model.n_actions
    r = rng.normal(size=S if state_reward else (S, A)) * 3.0
    res = soft_value_iteration(model, rewards=r, horizon=horizon, temperature=temperature)
    V, Q, PI = _dense_fh(model, r, horizon, temperature)
    np.testing.assert_allclose(res.values, V, rtol=1e-12, atol=1e-10)
    np.testing.assert_array_equal(np.isneginf(res.q), np.isneginf(Q))
    finite = np.isfinite(Q)
    np.testing.assert_allclose(res.q[finite], Q[finite], rtol=1e-12, atol=1e-10)
    np.testing.assert_allclose(res.policy, PI, atol=1e-10)
    start = rng.normal(size=S)
    D = occupancy(model, res.policy, start, per_step=True)
    np.testing.assert_allclose(D, _dense_occupancy(model, res.policy, start), atol=1e-10)
    np.testing.assert_allclose(occupancy(model, res.policy, start), D.sum(axis=0), atol=1e-12)


def _big_model(S: int, A: int, seed: int, with_terminal: bool) -> SMDP:
    rng = np.random.default_rng(seed)
    rows = np.repeat(np.arange(S * A), 3)
    cols = rng.integers(0, S, size=rows.size)
    W = sp.csr_matrix((rng.random(rows.size), (rows, cols)), shape=(S * A, S))
    W = sp.csr_matrix(sp.diags(0.99 / np.asarray(W.sum(axis=1)).ravel()) @ W)
    term = np.zeros(S, dtype=bool)
    avail = np.ones((S, A), dtype=bool)
    if with_terminal:
        term[rng.choice(S, size=S // 20, replace=False)] = True
        avail[rng.random((S, A)) < 0.2] = False
        avail[np.arange(S), rng.integers(0, A, size=S)] = True
    return SMDP.from_arrays(W, rng.normal(size=(S, A)), terminal=term, available=avail)


@pytest.mark.parametrize("with_terminal", [False, True])
def test_fused_backward_equals_per_step_kernels_on_a_parallel_sized_model(with_terminal):
    # S = 3000 takes the per-step parallel path in soft_value_iteration; the fused kernel must agree
    model = _big_model(3000, 3, seed=1, with_terminal=with_terminal)
    prep = prepare(model)
    assert prep.n_chunks > 1
    H = 12
    res = soft_value_iteration(model, rewards=np.linspace(-1.0, 2.0, 3000), horizon=H)
    S, A = prep.n_states, prep.n_actions
    R = np.ascontiguousarray(np.broadcast_to(np.linspace(-1.0, 2.0, 3000)[:, None], (S, A)))
    tv = np.where(prep.terminal, np.linspace(-1.0, 2.0, 3000), 0.0)
    Q, V, PI = np.empty((H, S, A)), np.empty((H, S)), np.empty((H, S, A))
    n = S * A
    HK.soft_backward_fh(
        prep.indptr, prep.indices, prep.weights, R, prep.terminal, tv, prep.available, 1.0, Q, V, PI,
        np.empty(n), np.empty(n), np.empty(n, dtype=np.int64),
    )  # fmt: skip
    np.testing.assert_allclose(V, res.values, rtol=1e-13, atol=1e-12)
    np.testing.assert_allclose(PI, res.policy, atol=1e-12)
    D = np.empty((H + 1, S))
    x0 = np.full(S, 1.0 / S)
    cols = HK.transpose_weights(prep.indptr, prep.indices, prep.weights, S)
    bad = HK.pull_forward_fh(*cols, prep.terminal, prep.available, res.policy, x0, 1e-8, D, np.empty(S * A))
    assert bad == -1
    np.testing.assert_allclose(D, _dense_occupancy(model, res.policy, x0), atol=1e-13)


def test_vectorised_exp_matches_numpy():
    x = np.concatenate([-np.geomspace(1e-300, 700.0, 20_000), [0.0, -0.5 * np.log(2), -np.log(2), -699.99]])
    mantissa, bits = np.empty_like(x), np.empty(x.size, dtype=np.int64)
    HK._exp_nonpositive(x, mantissa, bits, x.size)
    got = mantissa * bits.view(np.float64)
    np.testing.assert_allclose(got, np.exp(x), rtol=4e-15, atol=0)
    # below -700 the result is clamped to exp(-700): positive, and far below any probability tolerance
    y = np.array([-700.0, -800.0, -1e6])
    HK._exp_nonpositive(y, mantissa[:3], bits[:3], 3)
    clamped = mantissa[:3] * bits[:3].view(np.float64)
    np.testing.assert_allclose(clamped, np.exp(-700.0), rtol=4e-15)


def test_invalid_finite_horizon_policy_names_its_step():
    model = _big_model(40, 2, seed=3, with_terminal=False)
    pi = soft_value_iteration(model, rewards=np.zeros(40), horizon=5).policy.copy()
    pi[3, 7] = [0.7, 0.7]
    with pytest.raises(ModelError, match=r"policy at step 3: policy probabilities in state 7 sum to 1\.4"):
        occupancy(model, pi, np.ones(40))
    pi[3, 7] = [1.5, -0.5]
    with pytest.raises(
        ModelError, match=r"policy at step 3: policy probability of action 1 in state 7 is -0\.5"
    ):
        occupancy(model, pi, np.ones(40))
    pi[3, 7] = [np.nan, 1.0]
    with pytest.raises(
        ModelError, match=r"policy at step 3: policy probability of action 0 in state 7 is nan"
    ):
        occupancy(model, pi, np.ones(40))
