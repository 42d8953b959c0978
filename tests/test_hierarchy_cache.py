"""HierarchyCache: what repeated solve_hierarchy calls on one graph share, from one thread or several.

The reference is always a solve with no cache (a fresh private one: nothing carried over).
"""

from __future__ import annotations

import gc
import pickle
import threading
import weakref
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hmdp import ModelError, ModelTypeError
from hmdp.domains import taxi
from hmdp.solvers import HierarchyCache, SolverCache, solve_hierarchy

#: Taxi 10 x 4: a Nav subtask's abstract space is the 10 x 10 grid
_NAV = 100


def _overrides() -> list[dict | None]:
    """Reward overrides that change the exits reached (the callers' patterns) and those that do not."""
    ramp = np.linspace(-1.0, 0.0, _NAV)
    return [
        None,
        {f"Nav({t})": -2 * np.ones(_NAV) for t in "RGYB"},  # same exits, new weights
        {f"Nav({t})": np.ones(_NAV) for t in "RGYB"},  # every Nav wanders: empty exit kernels
        {"Nav(R)": -3 * np.ones(_NAV), ("Root", "Put", "Nav(G)"): -0.5 * np.ones(_NAV)},
        {"Nav(R)": ramp, "Nav(B)": ramp[::-1] - 1.0},
        {"Nav(Y)": np.ones(_NAV)},  # one Nav wanders: Get's and Put's patterns change
    ]


def _signature(hs) -> list[np.ndarray]:
    """The arrays a solve is judged by: root values (outside pass included), every context's tables."""
    out = [hs.values]
    for path in sorted(hs.solutions):
        sol = hs.solutions[path]
        out += [sol.values, sol.objective, sol.policy, sol.exit_keys, np.asarray(sol.iterations)]
        if sol.exit_kernel is not None:
            out.append(sol.exit_kernel.toarray())
    return out


def _assert_same(a: list[np.ndarray], b: list[np.ndarray]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)


@pytest.fixture(scope="module")
def graph():
    return taxi.make(10, 4, slip=0.2).graph


@pytest.fixture(scope="module")
def reference(graph) -> list[list[np.ndarray]]:
    return [_signature(solve_hierarchy(graph, rewards=r)) for r in _overrides()]


def test_reuse_gives_the_numbers_of_fresh_solves(graph, reference):
    cache = HierarchyCache()
    for _ in range(2):  # the second round: every plan and pattern already there
        for r, want in zip(_overrides(), reference, strict=True):
            _assert_same(_signature(solve_hierarchy(graph, rewards=r, cache=cache)), want)
    assert cache.graph is graph and len(cache.plans) > 0


def test_concurrent_solves_sharing_one_cache_equal_sequential_ones(graph, reference):
    overrides = _overrides()
    n_threads, rounds = 4, 6
    cache = HierarchyCache()
    barrier = threading.Barrier(n_threads)

    def work(t: int) -> list[tuple[int, list[np.ndarray]]]:
        got = []
        for k in range(rounds):
            barrier.wait()  # every thread starts each round together: the solves overlap
            i = (t + k) % len(overrides)  # different rewards at once, each thread through all of them
            got.append((i, _signature(solve_hierarchy(graph, rewards=overrides[i], cache=cache))))
        return got

    with ThreadPoolExecutor(n_threads) as pool:
        results = list(pool.map(work, range(n_threads)))
    assert sum(len(r) for r in results) == n_threads * rounds
    for got in results:
        for i, sig in got:
            _assert_same(sig, reference[i])


def test_concurrent_first_solves_analyse_once(graph, reference):
    cache = HierarchyCache()
    barrier = threading.Barrier(3)

    def work(_: int):
        barrier.wait()
        return solve_hierarchy(graph, cache=cache)

    with ThreadPoolExecutor(3) as pool:
        sols = list(pool.map(work, range(3)))
    for hs in sols:
        _assert_same(_signature(hs), reference[0])
    assert len(cache._analyses) == 1


def test_a_solve_without_cache_keeps_nothing_alive():
    d = taxi.make(5, 4, slip=0.2)
    graph = d.graph
    ref = weakref.ref(graph)
    hs = solve_hierarchy(graph, rewards={"Nav(R)": -2 * np.ones(25)})
    hs.values  # noqa: B018 - runs the full-state pass over the outside states too
    del d, graph, hs
    gc.collect()
    assert ref() is None


def test_a_cache_is_bound_to_one_graph():
    a, b = taxi.make(5, 4).graph, taxi.make(5, 4).graph
    cache = HierarchyCache()
    assert "unbound" in repr(cache)
    solve_hierarchy(a, cache=cache)
    with pytest.raises(ModelError, match="another task graph"):
        solve_hierarchy(b, cache=cache)
    text = repr(cache)
    assert "'Root' on 500 states" in text and "1 analysis" in text and "plans" in text
    cache.clear()
    assert cache.graph is None and not cache.plans and "unbound" in repr(cache)
    solve_hierarchy(b, cache=cache)  # cleared: free to bind again
    assert cache.graph is b
    with pytest.raises(ModelTypeError, match="HierarchyCache"):
        solve_hierarchy(a, cache=SolverCache())  # type: ignore[arg-type]


def test_a_pickled_cache_unpickles_empty():
    graph = taxi.make(5, 4).graph
    cache = HierarchyCache()
    solve_hierarchy(graph, cache=cache)
    back = pickle.loads(pickle.dumps(cache))
    assert back.graph is None and not back.plans
    solve_hierarchy(taxi.make(5, 4).graph, cache=back)  # usable, and for any graph


def test_outside_pass_in_the_callers_cache_equals_a_fresh_one():
    # gymnasium rules: some active states lie outside the checked scope (the lazy full-state pass)
    d = taxi.make(5, 4, rules="gymnasium")
    cache = HierarchyCache()
    r = {"Nav(G)": -2 * np.ones(25)}
    want = solve_hierarchy(d.graph, rewards=r, outside="solve")
    assert want.outside.any()
    for _ in range(2):
        got = solve_hierarchy(d.graph, rewards=r, cache=cache)
        np.testing.assert_array_equal(got.values, want.values)


#: one graph and one cache for every example: the cache carries over from one to the next
_SMALL: list = []
_SMALL_CACHE = HierarchyCache()


def _small_graph():
    """One 5 x 4 slippery Taxi graph for every example (the cache carries over between them)."""
    if not _SMALL:
        _SMALL.append(taxi.make(5, 4, slip=0.2).graph)
    return _SMALL[0]


@settings(max_examples=15, deadline=None)
@given(
    st.lists(st.floats(-3.0, 0.5, allow_nan=False), min_size=4, max_size=4),
    st.sampled_from(["R", "G", "Y", "B"]),
)
def test_cached_and_uncached_solves_agree_on_random_overrides(levels, target):
    graph = _small_graph()
    cache = _SMALL_CACHE
    rng = np.random.default_rng(int(1000 * abs(sum(levels))))
    rewards = {f"Nav({t})": lv + 0.1 * rng.standard_normal(25) for t, lv in zip("RGYB", levels, strict=True)}
    rewards[("Root", "Get", f"Nav({target})")] = np.full(25, levels[0] - 1.0)
    _assert_same(
        _signature(solve_hierarchy(graph, rewards=rewards, cache=cache)),
        _signature(solve_hierarchy(graph, rewards=rewards)),
    )
