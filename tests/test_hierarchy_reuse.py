"""solve_hierarchy's fast paths: structure reused across solves, its Gauss-Seidel, its exact evaluation.

Every check is against an independent answer: a solve on a freshly built graph (nothing cached),
``value_iteration`` itself, or a dense linear solve. The repeated solves share one ``HierarchyCache``.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st

from hmdp import SMDP
from hmdp.domains import taxi
from hmdp.solvers import HierarchyCache, solve_hierarchy, value_iteration
from hmdp.solvers._hierarchy._evaluation import _evaluate, _gauss_seidel


def _assert_same_solution(a, b) -> None:
    """Two solve_hierarchy results agree in every table (same model, same overrides)."""
    np.testing.assert_allclose(a.values, b.values, rtol=0, atol=1e-12)
    assert set(a.solutions) == set(b.solutions)
    for path, x in a.solutions.items():
        y = b.solutions[path]
        for f in ("indptr", "indices", "available", "terminal"):
            np.testing.assert_array_equal(getattr(x.smdp, f), getattr(y.smdp, f), err_msg=f"{path} {f}")
        for f in ("weights", "rewards", "terminal_values"):
            np.testing.assert_allclose(getattr(x.smdp, f), getattr(y.smdp, f), rtol=0, atol=1e-12)
        np.testing.assert_array_equal(x.exit_keys, y.exit_keys)
        np.testing.assert_array_equal(x.policy, y.policy)
        for f in ("values", "objective", "q", "c", "child_values"):
            np.testing.assert_allclose(
                getattr(x, f), getattr(y, f), rtol=0, atol=1e-12, err_msg=f"{path} {f}"
            )
        assert (x.exit_kernel is None) == (y.exit_kernel is None)
        if x.exit_kernel is not None:
            np.testing.assert_allclose(x.exit_kernel.toarray(), y.exit_kernel.toarray(), rtol=0, atol=1e-12)
        assert x.stored_values == y.stored_values and x.iterations == y.iterations


@pytest.mark.parametrize("slip", [0.0, 0.2])
def test_resolves_reuse_structure_and_equal_fresh_solves(slip):
    d = taxi.make(10, 4, slip=slip)
    live = ~d.mdp.terminal
    flat = value_iteration(d.mdp, tol=1e-11).values
    # +1 a step: every Nav wanders forever (empty exit kernels: the callers' patterns change);
    # -2 a step: new weights and values on the same patterns; then the model's own rewards again
    overrides = [
        None,
        {f"Nav({t})": np.ones(100) for t in "RGYB"},
        {f"Nav({t})": -2 * np.ones(100) for t in "RGYB"},
        None,
        {"Nav(R)": -3 * np.ones(100), ("Root", "Put", "Nav(G)"): -0.5 * np.ones(100)},
        None,
    ]
    kept = []
    cache = HierarchyCache()
    for rewards in overrides:
        again = solve_hierarchy(d.graph, rewards=rewards, cache=cache)
        fresh = solve_hierarchy(taxi.make(10, 4, slip=slip).graph, rewards=rewards)
        _assert_same_solution(again, fresh)
        if rewards is None:
            np.testing.assert_allclose(again.values[live], flat[live], atol=1e-6)
        kept.append(again)
    # solutions of different solves share no writable array: a model with subtask children shares its
    # read-only structure, a leaf's model nothing
    a, b = kept[0].solution("Get"), kept[3].solution("Get")
    for f in ("weights", "rewards", "available", "terminal_values"):
        assert not np.shares_memory(getattr(a.smdp, f), getattr(b.smdp, f))
    for f in ("indptr", "indices"):
        assert not getattr(a.smdp, f).flags.writeable and not getattr(b.smdp, f).flags.writeable
    assert not np.shares_memory(a.exit_keys, b.exit_keys)
    a, b = kept[0].solution("Nav(R)"), kept[3].solution("Nav(R)")
    for f in ("indptr", "indices", "weights", "rewards", "available"):
        assert not np.shares_memory(getattr(a.smdp, f), getattr(b.smdp, f))
        assert not getattr(b.smdp, f).flags.writeable  # models are read-only values
    # the first solves' tables are unchanged by the later ones
    _assert_same_solution(kept[0], solve_hierarchy(taxi.make(10, 4, slip=slip).graph))


def test_models_built_on_first_use_are_the_models_solved():
    # a solve works in arrays the next solve of the graph overwrites; its SMDP is built on first use,
    # here only after two more solves with other rewards: value iteration on it must give the
    # solution's objective and policy, and a solve on a fresh graph the same tables
    d = taxi.make(10, 4)
    overrides = [{"Nav(R)": -2 * np.ones(100)}, None, {"Nav(G)": -3 * np.ones(100)}]
    cache = HierarchyCache()
    sols = [solve_hierarchy(d.graph, rewards=r, cache=cache) for r in overrides]
    working = [
        buf for plan in cache.plans.values() if plan.scratch is not None for buf in plan.scratch.bufs.values()
    ]
    assert working  # the plans kept their working arrays
    for hs in sols[:2]:
        for sol in hs.solutions.values():
            kernel = () if sol.exit_kernel is None else (sol.exit_kernel.data,)
            for arr in (sol.values, sol.objective, sol.policy, *kernel):
                assert not any(np.shares_memory(arr, buf) for buf in working)
    for hs, rewards in zip(sols, overrides, strict=True):
        for path, sol in hs.solutions.items():
            m = sol.smdp
            assert sol.smdp is m  # built once
            n = sol.n_states
            ref = value_iteration(m, tol=1e-11)
            np.testing.assert_allclose(ref.values[:n], sol.objective, rtol=0, atol=1e-8, err_msg=str(path))
            np.testing.assert_array_equal(sol.child_values, m.rewards[:n])
            assert sol.stored_values == int(m.available[:n].sum())
        _assert_same_solution(hs, solve_hierarchy(taxi.make(10, 4).graph, rewards=rewards))


def test_structure_is_reused_only_for_the_same_children_patterns():
    d = taxi.make(10, 4)
    cache = HierarchyCache()
    solve_hierarchy(d.graph, cache=cache)
    an = cache._analyses[(True, True)][0]
    get = an.nodes[an.path_key[("Root", "Get")]]
    nav = an.nodes[an.path_key[("Root", "Get", "Nav(R)")]]
    p_get, p_nav = cache.plans[get].pattern, cache.plans[nav].pattern
    solve_hierarchy(d.graph, rewards={"Nav(R)": -2 * np.ones(100)}, cache=cache)  # same exits, new weights
    assert cache.plans[get].pattern is p_get and cache.plans[nav].pattern is p_nav
    # Nav(R) never exits: Get's entries change
    solve_hierarchy(d.graph, rewards={"Nav(R)": np.ones(100)}, cache=cache)
    assert cache.plans[get].pattern is not p_get and cache.plans[nav].pattern is p_nav


def _random_model(rng: np.random.Generator, n: int, ne: int, C: int, gamma: float) -> SMDP:
    """A random subtask-shaped SMDP: ``n`` active states, then ``ne`` exits with values."""
    N = n + ne
    rows, cols, vals = [], [], []
    for s in range(n):
        for a in range(C):
            k = int(rng.integers(1, 4))
            succ = rng.choice(N, size=k, replace=False)
            p = rng.dirichlet(np.ones(k)) * gamma * rng.uniform(0.5, 1.0)
            rows += [s * C + a] * k
            cols += succ.tolist()
            vals += p.tolist()
    W = sp.csr_matrix((vals, (rows, cols)), shape=(N * C, N))
    R = rng.normal(size=(N, C))
    avail = rng.random((N, C)) < 0.8
    avail[np.arange(N), rng.integers(0, C, size=N)] = True
    term = np.zeros(N, dtype=bool)
    term[n:] = True
    tv = np.where(term, rng.normal(size=N), 0.0)
    R[n:] = 0.0
    return SMDP.from_arrays(W, R, terminal=term, terminal_values=tv, available=avail)


@pytest.mark.parametrize("seed", range(6))
def test_gauss_seidel_matches_value_iteration(seed):
    rng = np.random.default_rng(seed)
    m = _random_model(rng, n=int(rng.integers(5, 60)), ne=int(rng.integers(0, 5)), C=3, gamma=0.9)
    n = int((~m.terminal).sum())
    policy, values, sweeps, converged = _gauss_seidel(m, n, 1e-10, 10_000)
    ref = value_iteration(m, tol=1e-10, method="gauss-seidel")
    np.testing.assert_allclose(values, ref.values, rtol=0, atol=1e-12)
    assert sweeps == ref.iterations and converged == ref.converged
    np.testing.assert_array_equal(policy, ref.policy[:n])


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("acyclic", [True, False])
def test_exact_evaluation_against_a_dense_solve(seed, acyclic):
    rng = np.random.default_rng(seed)
    n, ne, C = 40, 3, 2
    m = _random_model(rng, n, ne, C, gamma=0.95)
    if acyclic:  # keep only the entries to later states (and exits) and self-loops: a DAG with loops
        W = m.weight_matrix().tocoo()
        keep = (W.col >= W.row // C) | (W.col >= n)
        W = sp.csr_matrix((W.data[keep], (W.row[keep], W.col[keep])), shape=W.shape)
        m = SMDP.from_arrays(
            W, m.rewards, terminal=m.terminal, terminal_values=m.terminal_values, available=m.available
        )
    policy = np.asarray([int(np.flatnonzero(m.available[s])[0]) for s in range(n)])
    real, extra, kernel = _evaluate(m, n, C, policy, True, "test")
    P = m.weight_matrix().toarray()[np.arange(n) * C + policy]
    A = np.eye(n) - P[:, :n]
    r = m.rewards[np.arange(n), policy]
    np.testing.assert_allclose(real, np.linalg.solve(A, r), rtol=1e-10, atol=1e-10)
    K = np.linalg.solve(A, P[:, n:])
    np.testing.assert_allclose(kernel.toarray(), K, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(extra, K @ m.terminal_values[n:], rtol=1e-10, atol=1e-10)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**16), st.integers(1, 12), st.integers(1, 4), st.integers(1, 3))
def test_bfs_order_against_scipy_shortest_paths(seed, n, n_exits, n_cols):
    # the Gauss-Seidel order of a subtask model: active states by BFS distance to the exits along
    # reversed available entries of positive weight, index order within a distance, unreachable last
    from scipy.sparse.csgraph import shortest_path

    from hmdp.solvers import _hkernels as hk

    rng = np.random.default_rng(seed)
    n_states = n + n_exits
    rows, cols, vals = [], [], []
    for row in range(n * n_cols):
        for j in rng.choice(n_states, size=int(rng.integers(0, 3)), replace=False):
            rows.append(row)
            cols.append(int(j))
            vals.append(float(rng.choice([0.0, 0.3])))  # zero weights must not count as edges
    W = sp.csr_matrix((vals, (rows, cols)), shape=(n * n_cols, n_states))
    W.sort_indices()
    avail = rng.random((n, n_cols)) < 0.7
    order = hk.bfs_order(
        W.indptr.astype(np.int64), W.indices.astype(np.int32), W.data, avail, n, n_states, n_cols
    )
    adj = np.zeros((n_states, n_states))
    for row, j, w in zip(rows, cols, vals, strict=True):
        if w > 0 and avail[row // n_cols, row % n_cols]:
            adj[j, row // n_cols] = 1.0  # reversed: from a successor back to its predecessor
    dist = shortest_path(sp.csr_matrix(adj), unweighted=True, indices=np.arange(n, n_states)).min(axis=0)
    expect = np.argsort(dist[:n], kind="stable")
    np.testing.assert_array_equal(order, expect)


def test_two_threads_solving_one_graph_get_the_serial_values():
    """One graph's solves from two threads at once, sharing one cache (more: test_hierarchy_cache.py)."""
    import threading

    graph = taxi.make(10, 4, slip=0.2).graph
    want = solve_hierarchy(graph, tol=1e-10)
    cache = HierarchyCache()
    s0 = graph.mdp.space.state(int(np.flatnonzero(graph.mdp.initial)[0]))
    results: list[float] = []
    errors: list[BaseException] = []

    def work() -> None:
        try:
            for _ in range(3):
                results.append(float(solve_hierarchy(graph, tol=1e-10, cache=cache).value(s0)))
        except BaseException as exc:  # reported below, not lost in the thread
            errors.append(exc)

    threads = [threading.Thread(target=work) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    assert len(results) == 6
    np.testing.assert_allclose(results, want.value(s0), rtol=0, atol=1e-9)
