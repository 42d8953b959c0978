"""chirl.roads._softvi: batched grid soft VI, occupancy and the MaxEnt gradient against dense references."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from chirl._errors import CHIRLTypeError, ConfigError
from chirl.roads._softvi import (
    MOVES,
    GridSolution,
    maxent_gradient,
    occupancy,
    path_nll,
    sample_paths,
    soft_value_iteration,
)
from hmdp import TabularMDP
from hmdp.solvers import soft_value_iteration as hmdp_soft_vi

TIGHT = 1e-12


# ---- dense reference: the grid MDP as explicit matrices ----------------------------------------
def dense_model(H, W):
    """Successor index [S, 8] of every cell and move (S = H * W is the exit), written independently."""
    S = H * W
    succ = np.full((S, 8), S, dtype=np.int64)
    steps = [(-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1)]
    for i in range(H):
        for j in range(W):
            for a, (dr, dc) in enumerate(steps):
                ii, jj = i + dr, j + dc
                if 0 <= ii < H and 0 <= jj < W:
                    succ[i * W + j, a] = ii * W + jj
    return succ


def dense_soft_vi(r, gamma):
    """Iterate V = r + log sum_a exp(gamma V(succ)) with V(exit) = 0 to 1e-13 (dense, stable)."""
    H, W = r.shape
    succ = dense_model(H, W)
    v = np.zeros(H * W + 1)
    rr = r.reshape(-1)
    for _ in range(100_000):
        q = rr[:, None] + gamma * v[succ]
        m = q.max(axis=1, keepdims=True)
        vn = (m + np.log(np.exp(q - m).sum(axis=1, keepdims=True)))[:, 0]
        done = np.abs(vn - v[:-1]).max() < 1e-13
        v[:-1] = vn
        if done:
            break
    q = rr[:, None] + gamma * v[succ]
    m = q.max(axis=1, keepdims=True)
    logpi = q - (m + np.log(np.exp(q - m).sum(axis=1, keepdims=True)))
    return v[:-1].reshape(H, W), logpi.T.reshape(8, H, W)


def dense_occupancy(logpi, start, gamma):
    """Solve D = mu + gamma D P_pi exactly: (I - gamma P_pi^T) D = mu."""
    _, H, W = logpi.shape
    S = H * W
    succ = dense_model(H, W)
    pi = np.exp(logpi.reshape(8, S).T)
    P = np.zeros((S, S + 1))
    for s in range(S):
        for a in range(8):
            P[s, succ[s, a]] += pi[s, a]
    P = P[:, :S]  # mass into the exit is dropped
    return np.linalg.solve(np.eye(S) - gamma * P.T, start.reshape(-1)).reshape(H, W)


def dense_nll(r, paths, gamma):
    """NLL of paths on one grid through the dense reference."""
    _, logpi = dense_soft_vi(r, gamma)
    total = 0.0
    for p in paths:
        for t in range(len(p) - 1):
            d = tuple((p[t + 1] - p[t]).tolist())
            a = [tuple(m) for m in MOVES.tolist()].index(d)
            total -= logpi[a, p[t][0], p[t][1]]
    return total


def walk(H, W, start, moves):
    """A path from ``start`` by the given move indices (the caller makes it end one move outside)."""
    cells = [np.array(start)]
    for a in moves:
        cells.append(cells[-1] + MOVES[a])
    return np.array(cells, dtype=np.int64)


# ---- (a) soft VI against the dense reference ---------------------------------------------------
@pytest.mark.parametrize("backend", ["numba", "torch"])
@pytest.mark.parametrize("gamma", [0.5, 0.95])
def test_soft_vi_matches_dense_reference(backend, gamma):
    rng = np.random.default_rng(1)
    r = rng.normal(size=(3, 5, 6)) - 0.5
    sol = soft_value_iteration(r, gamma, tol=TIGHT, backend=backend)
    assert isinstance(sol, GridSolution)
    values = np.asarray(sol.values)
    logpi = np.asarray(sol.log_policy)
    assert values.shape == (3, 5, 6) and logpi.shape == (3, 8, 5, 6)
    assert sol.converged.all() and (sol.residual < TIGHT).all() and sol.iterations > 1
    for b in range(3):
        v_ref, lp_ref = dense_soft_vi(r[b], gamma)
        np.testing.assert_allclose(values[b], v_ref, atol=1e-10, rtol=0)
        np.testing.assert_allclose(logpi[b], lp_ref, atol=1e-10, rtol=0)
    np.testing.assert_allclose(np.exp(logpi).sum(axis=1), 1.0, atol=1e-13)


def test_soft_vi_matches_hmdp_solver():
    # hmdp's conventions: Q = r(s) + sum_s' gamma T V(s'); a terminal state keeps value r(s) = 0
    H, W, gamma = 4, 5, 0.9
    r = np.random.default_rng(2).normal(size=(H, W))
    succ = dense_model(H, W)
    S = H * W
    import scipy.sparse as sp

    rows = np.arange((S + 1) * 8)
    cols = np.concatenate([succ.reshape(-1), np.full(8, S)])
    T = sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=((S + 1) * 8, S + 1))
    terminal = np.zeros(S + 1, dtype=bool)
    terminal[S] = True
    mdp = TabularMDP(T, np.zeros((S + 1, 8)), gamma, terminal=terminal)
    ref = hmdp_soft_vi(mdp, rewards=np.append(r.reshape(-1), 0.0), tol=1e-12)
    ours = soft_value_iteration(r[None], gamma, tol=TIGHT)
    np.testing.assert_allclose(ours.values[0].reshape(-1), ref.values[:S], atol=1e-10)


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_soft_vi_extreme_rewards_stay_exact(backend):
    # a deep basin: interior exp(gamma V - c) underflows far below 1e-290 (the kernel's fallback)
    r = np.full((1, 6, 7), -2000.0)
    r[0, 0, :] = 500.0
    r[0, 3, 3] = 3000.0
    sol = soft_value_iteration(r, 0.9, tol=1e-9, backend=backend)
    v_ref, lp_ref = dense_soft_vi(r[0], 0.9)
    assert np.isfinite(np.asarray(sol.values)).all()
    np.testing.assert_allclose(np.asarray(sol.values)[0], v_ref, rtol=1e-12, atol=1e-7)
    np.testing.assert_allclose(np.exp(np.asarray(sol.log_policy)[0]), np.exp(lp_ref), atol=1e-9)


def test_values0_warm_start_same_fixed_point():
    r = np.random.default_rng(3).normal(size=(2, 6, 6))
    cold = soft_value_iteration(r, 0.9, tol=TIGHT)
    warm = soft_value_iteration(r + 1e-3, 0.9, tol=TIGHT, values0=cold.values)
    ref = soft_value_iteration(r + 1e-3, 0.9, tol=TIGHT)
    assert warm.iterations < ref.iterations
    np.testing.assert_allclose(warm.values, ref.values, atol=1e-10)


# ---- (b) numba == CPU torch -------------------------------------------------------------------
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    B=st.integers(1, 3),
    H=st.integers(1, 7),
    W=st.integers(1, 7),
    gamma=st.floats(0.05, 0.97),
    scale=st.sampled_from([0.1, 1.0, 5.0]),
    seed=st.integers(0, 2**32 - 1),
)
def test_numba_equals_torch(B, H, W, gamma, scale, seed):
    rng = np.random.default_rng(seed)
    r = scale * rng.normal(size=(B, H, W))
    a = soft_value_iteration(r, gamma, tol=TIGHT, backend="numba")
    b = soft_value_iteration(torch.from_numpy(r), gamma, tol=TIGHT, backend="torch")
    assert isinstance(a.values, np.ndarray) and isinstance(b.values, torch.Tensor)
    np.testing.assert_allclose(a.values, b.values.numpy(), atol=1e-8, rtol=0)
    np.testing.assert_allclose(a.log_policy, b.log_policy.numpy(), atol=1e-8, rtol=0)
    start = rng.random((B, H, W))
    da = occupancy(a.log_policy, start, gamma, tol=TIGHT, backend="numba")
    db = occupancy(b.log_policy, torch.from_numpy(start), gamma, tol=TIGHT, backend="torch")
    np.testing.assert_allclose(da, db.numpy(), atol=1e-8, rtol=0)


def test_auto_backend_choice():
    r = np.zeros((1, 3, 3))
    assert isinstance(soft_value_iteration(r).values, np.ndarray)
    # a CPU tensor goes to numba too (numpy results); torch only for CUDA tensors
    assert isinstance(soft_value_iteration(torch.zeros(1, 3, 3)).values, np.ndarray)
    assert isinstance(soft_value_iteration(r, backend="torch").values, torch.Tensor)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_equals_numba():  # pragma: no cover - needs a GPU
    r = np.random.default_rng(4).normal(size=(4, 16, 16))
    a = soft_value_iteration(r, 0.95, tol=TIGHT)
    b = soft_value_iteration(torch.from_numpy(r).cuda(), 0.95, tol=TIGHT)
    assert b.values.device.type == "cuda"
    np.testing.assert_allclose(a.values, b.values.cpu().numpy(), atol=1e-8)


# ---- (c) the gradient against finite differences -----------------------------------------------
@pytest.mark.parametrize("gamma", [0.5, 0.9])
def test_gradient_matches_finite_differences(gamma):
    H, W = 4, 5
    rng = np.random.default_rng(5)
    r = rng.normal(size=(2, H, W)) - 0.3
    p1 = walk(H, W, (2, 2), [0, 1, 2, 0])  # (2,2) (1,2) (0,3) (0,4), exit (-1,4)
    p2 = walk(H, W, (3, 1), [0, 2, 4, 6, 5])  # (3,1) (2,1) (2,2) (3,2) (3,1) again, exit (4,0)
    p3 = walk(H, W, (1, 1), [4, 2, 2, 0, 1, 1])  # ... (1,3) (0,4), exit (-1,5) by NE
    paths = [[p1, p2], p3]
    nll, grad = maxent_gradient(r, paths, gamma, tol=TIGHT, occupancy_tol=TIGHT)
    assert nll.shape == (2,) and grad.shape == (2, H, W)
    for b, ps in enumerate([[p1, p2], [p3]]):
        assert nll[b] == pytest.approx(dense_nll(r[b], ps, gamma), abs=1e-9)
    h = 1e-5
    fd = np.zeros_like(r)
    for b, ps in enumerate([[p1, p2], [p3]]):
        for i in range(H):
            for j in range(W):
                rp, rm = r[b].copy(), r[b].copy()
                rp[i, j] += h
                rm[i, j] -= h
                fd[b, i, j] = (dense_nll(rp, ps, gamma) - dense_nll(rm, ps, gamma)) / (2 * h)
    np.testing.assert_allclose(grad, fd, atol=1e-6, rtol=0)
    # the torch backend gives the same
    nll_t, grad_t = maxent_gradient(
        torch.from_numpy(r), paths, gamma, tol=TIGHT, occupancy_tol=TIGHT, backend="torch"
    )
    np.testing.assert_allclose(nll_t.numpy(), nll, atol=1e-9)
    np.testing.assert_allclose(grad_t.numpy(), grad, atol=1e-9)


def test_nll_identity_of_the_docstring():
    # nll = -sum r(s_t) + V(s_0) + (1 - gamma) sum_{t >= 1} V(s_t)
    H, W, gamma = 5, 6, 0.8
    r = np.random.default_rng(6).normal(size=(1, H, W))
    p = walk(H, W, (4, 3), [0, 0, 7, 6, 0, 0])
    sol = soft_value_iteration(r, gamma, tol=TIGHT)
    cells = p[:-1]
    v = sol.values[0][cells[:, 0], cells[:, 1]]
    expect = -r[0][cells[:, 0], cells[:, 1]].sum() + v[0] + (1 - gamma) * v[1:].sum()
    assert path_nll(sol.log_policy, [p])[0] == pytest.approx(expect, abs=1e-9)


# ---- (d) occupancy against the dense linear solve ----------------------------------------------
@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_occupancy_matches_linear_solve(backend):
    rng = np.random.default_rng(7)
    gamma = 0.9
    r = rng.normal(size=(2, 5, 6))
    sol = soft_value_iteration(r, gamma, tol=TIGHT)
    start = rng.random((2, 5, 6))
    d = np.asarray(occupancy(sol.log_policy, start, gamma, tol=TIGHT, backend=backend))
    for b in range(2):
        np.testing.assert_allclose(d[b], dense_occupancy(sol.log_policy[b], start[b], gamma), atol=1e-10)


# ---- (e) non-convergence is reported ----------------------------------------------------------
def test_non_convergence_reported(caplog):
    r = np.random.default_rng(8).normal(size=(2, 8, 8))
    with caplog.at_level(logging.WARNING, logger="chirl.roads._softvi"):
        for backend in ("numba", "torch"):
            sol = soft_value_iteration(r, 0.95, tol=1e-10, max_iter=3, backend=backend)
            assert sol.iterations == 3
            assert not sol.converged.any()
            assert (sol.residual > 1e-10).all()
    assert "did not converge in 3 sweeps" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="chirl.roads._softvi"):
        occupancy(sol.log_policy, np.ones((2, 8, 8)), 0.95, max_iter=2)
    assert "occupancy: 2 of 2 grids did not converge in 2 sweeps" in caplog.text


# ---- (f) bad inputs ---------------------------------------------------------------------------
def test_bad_rewards_and_settings():
    good = np.zeros((1, 4, 4))
    bad_r = good.copy()
    bad_r[0, 1, 2] = np.nan
    with pytest.raises(ConfigError, match="rewards has 1 non-finite"):
        soft_value_iteration(bad_r)
    with pytest.raises(ConfigError, match=r"shape \(B, H, W\)"):
        soft_value_iteration(np.zeros((4, 4)))
    with pytest.raises(ConfigError, match="must not be empty"):
        soft_value_iteration(np.zeros((0, 4, 4)))
    for g in (0.0, 1.0, 1.5, -0.1, float("nan")):
        with pytest.raises(ConfigError, match="gamma must be in"):
            soft_value_iteration(good, g)
    with pytest.raises(CHIRLTypeError, match="gamma"):
        soft_value_iteration(good, "0.9")  # type: ignore[arg-type]
    with pytest.raises(CHIRLTypeError, match="real numbers"):
        soft_value_iteration(np.zeros((1, 2, 2), dtype=bool))
    with pytest.raises(CHIRLTypeError, match="numpy array or a torch tensor"):
        soft_value_iteration([[[0.0]]])
    with pytest.raises(ConfigError, match="backend"):
        soft_value_iteration(good, backend="cuda")
    with pytest.raises(ConfigError, match="tol"):
        soft_value_iteration(good, tol=0.0)
    with pytest.raises(ConfigError, match="max_iter"):
        soft_value_iteration(good, max_iter=0)
    with pytest.raises(ConfigError, match="values0 has shape"):
        soft_value_iteration(good, values0=np.zeros((1, 3, 3)))
    with pytest.raises(ConfigError, match="8 moves"):
        occupancy(np.zeros((1, 4, 4, 4)), np.zeros((1, 4, 4)))
    with pytest.raises(ConfigError, match="start has shape"):
        occupancy(np.zeros((1, 8, 4, 4)), np.zeros((1, 4, 5)))
    with pytest.raises(ConfigError, match="log_policy has 1 non-finite"):
        lp = np.zeros((1, 8, 4, 4))
        lp[0, 0, 0, 0] = np.nan
        occupancy(lp, np.zeros((1, 4, 4)))


@pytest.mark.parametrize(
    ("path", "match"),
    [
        (
            np.array([[2, 2], [1, 2], [-1, 2]]),
            r"paths\[0\] step 2: \(1, 2\) -> \(-1, 2\) is not one of the 8 moves",
        ),
        (np.array([[2, 2], [2, 2], [1, 2], [0, 2], [-1, 2]]), r"paths\[0\] step 1:"),
        (
            np.array([[2, 2], [1, 2], [0, 2]]),
            r"paths\[0\] step 2: the last cell \(0, 2\) must be one move outside",
        ),
        (
            np.array([[2, 2], [1, 2], [0, 2], [-1, 2], [-2, 2]]),
            r"paths\[0\] step 3: cell \(-1, 2\) is outside",
        ),
        (np.array([[2, 2]]), r"paths\[0\]: a path must have shape \(L, 2\) with L >= 2"),
        (np.zeros((3, 3), dtype=int), r"paths\[0\]: a path must have shape"),
    ],
)
def test_bad_paths_name_index_and_step(path, match):
    r = np.zeros((1, 4, 4))
    with pytest.raises(ConfigError, match=match):
        maxent_gradient(r, [path])


def test_bad_path_containers():
    r = np.zeros((2, 4, 4))
    ok = np.array([[0, 0], [-1, 0]])
    with pytest.raises(ConfigError, match="paths has 1 entries; there are 2 grids"):
        maxent_gradient(r, [ok])
    with pytest.raises(CHIRLTypeError, match="paths must be a sequence"):
        maxent_gradient(r, np.stack([ok, ok]))
    with pytest.raises(CHIRLTypeError, match=r"paths\[1\]\[0\]: a path must be an integer array"):
        maxent_gradient(r, [ok, [ok.astype(float)]])
    with pytest.raises(ConfigError, match=r"paths\[1\]\[1\] step 1"):
        maxent_gradient(r, [ok, [ok, np.array([[0, 0], [0, 2]])]])


# ---- sampling ----------------------------------------------------------------------------------
def test_sample_paths_follow_the_policy_and_are_reproducible():
    H, W = 6, 7
    rng = np.random.default_rng(9)
    r = 0.5 * rng.normal(size=(2, H, W)) - 4.0  # costly cells: paths leave the grid soon
    sol = soft_value_iteration(r, 0.9, tol=TIGHT)
    starts = np.array([[3, 3], [5, 0]])
    a = sample_paths(sol.log_policy, starts, 4000, seed=0)
    b = sample_paths(sol.log_policy, starts, 4000, seed=np.random.default_rng(0))
    assert len(a) == 2 and all(len(x) == 4000 for x in a)
    for pa, pb in zip(a[0], b[0], strict=True):
        np.testing.assert_array_equal(pa, pb)
    for g, ps in enumerate(a):
        # every path exits here (max_steps far above the typical length) and is a valid path
        nll = path_nll(sol.log_policy[g : g + 1], [ps])
        assert np.isfinite(nll).all()
        first = np.array([(p[1] - p[0]).tolist() for p in ps])
        freq = np.array([np.all(first == m, axis=1).mean() for m in MOVES])
        pi0 = np.exp(sol.log_policy[g][:, starts[g][0], starts[g][1]])
        assert np.abs(freq - pi0).max() < 0.03  # 4000 draws: sd <= 0.008
        # expected discounted visits: the occupancy from the start cell
        visits = np.zeros((H, W))
        for p in ps:
            cells = p[:-1]
            np.add.at(visits, (cells[:, 0], cells[:, 1]), 0.9 ** np.arange(len(cells)))
        start = np.zeros((1, H, W))
        start[0, starts[g][0], starts[g][1]] = 1.0
        d = occupancy(sol.log_policy[g : g + 1], start, 0.9)[0]
        assert np.abs(visits / len(ps) - d).max() < 0.05


def test_sample_paths_cut_at_max_steps_and_bad_inputs():
    lp = np.log(np.full((1, 8, 64, 64), 1 / 8))
    (ps,) = sample_paths(lp, np.array([[32, 32]]), 3, seed=1, max_steps=5)
    assert all(p.shape == (6, 2) for p in ps)  # a random walk from the centre needs 32 moves to exit
    with pytest.raises(ConfigError, match="inside the 64 x 64 grid"):
        sample_paths(lp, np.array([[64, 0]]), 1, seed=0)
    with pytest.raises(ConfigError, match=r"shape \(1, 2\)"):
        sample_paths(lp, np.array([1, 2]), 1, seed=0)
    with pytest.raises(CHIRLTypeError, match="starts must be an int array"):
        sample_paths(lp, np.array([[1.0, 2.0]]), 1, seed=0)
    with pytest.raises(ConfigError, match="n must be >= 1"):
        sample_paths(lp, np.array([[1, 2]]), 0, seed=0)
    with pytest.raises(CHIRLTypeError, match="seed"):
        sample_paths(lp, np.array([[1, 2]]), 1, seed="x")  # type: ignore[arg-type]


def test_vectorised_exp_and_log_rows_within_an_ulp_or_two():
    from chirl.roads import _softvi as K

    rng = np.random.default_rng(10)
    x = np.concatenate([-720 * rng.random(5000), -rng.random(5000), [0.0, -700.0, -1e-300]])
    out, tf, p = np.empty_like(x), np.empty_like(x), np.empty_like(x)
    K._exp_row(x, out, tf, tf.view(np.int64), p)
    ref = np.exp(np.maximum(x, -700.0))
    assert np.max(np.abs(out - ref) / ref) < 5e-16
    s = np.concatenate(
        [np.exp(rng.uniform(np.log(1e-280), np.log(8.0), 10_000)), [1e-280, 0.5, 1.0, 2.0, 8.0]]
    )
    s[-6] = np.sqrt(0.5)
    kf, mf, lo = np.empty_like(s), np.empty_like(s), np.empty_like(s)
    K._log_row(s, s.view(np.int64), kf, kf.view(np.int64), mf, mf.view(np.int64), lo)
    np.testing.assert_allclose(lo, np.log(s), rtol=5e-16, atol=3e-16)
