"""hmdp.domains.taxi against gymnasium's Taxi-v4 (plain, rainy, fickle) and an independent from_step model."""

from __future__ import annotations

import dataclasses
import math
import pickle
import time

import numpy as np
import pytest

from hmdp import ModelError, ModelTypeError, TabularMDP
from hmdp.domains import Domain, taxi

gym = pytest.importorskip("gymnasium")


# ---- an independent reference: the layout rule and the dynamics written out with loops --------
BASE = [
    "+---------+",
    "|R: | : :G|",
    "| : | : : |",
    "| : : : : |",
    "| | : | : |",
    "|Y| : |B: |",
    "+---------+",
]


def ref_walls(n: int) -> list[list[bool]]:
    """wall[r][c]: wall between (r, c) and (r, c + 1), by the documented scaling rule."""
    out = []
    for r in range(n):
        br = 5 * r // n
        line = []
        for c in range(n - 1):
            b0, b1 = 5 * c // n, 5 * (c + 1) // n
            line.append(b0 != b1 and BASE[1 + br][2 * b0 + 2] == "|")
        out.append(line)
    return out


def ref_landmarks(n: int, k: int) -> list[tuple[int, int]]:
    cells = [(0, 0), (0, n - 1), (n - 1, 0), (n - 1, math.ceil(3 * n / 5))][:k]
    m = math.ceil(math.sqrt(k))
    pts = sorted({round(i * (n - 1) / (m - 1) + 1e-9) if m > 1 else 0 for i in range(m)})
    for cell in [(r, c) for r in pts for c in pts] + [(r, c) for r in range(n) for c in range(n)]:
        if len(cells) == k:
            break
        if cell not in cells:
            cells.append(cell)
    return cells


def ref_model(n: int, k: int, slip: float, fickle: bool, gamma: float, f: float = 0.3) -> TabularMDP:
    wall = ref_walls(n)
    locs = ref_landmarks(n, k)
    space = taxi.space(n, k, fickle)
    names = space.variable("destination").values
    delta = {"south": (1, 0), "north": (-1, 0), "east": (0, 1), "west": (0, -1)}
    lateral = {
        "south": ("east", "west"),
        "north": ("west", "east"),
        "east": ("north", "south"),
        "west": ("south", "north"),
    }

    def blocked(r: int, c: int, m: str) -> bool:
        if m == "south":
            return r == n - 1
        if m == "north":
            return r == 0
        if m == "east":
            return c == n - 1 or wall[r][c]
        return c == 0 or wall[r][c - 1]

    def go(r: int, c: int, m: str) -> tuple[int, int]:
        if blocked(r, c, m):
            return r, c
        return r + delta[m][0], c + delta[m][1]

    def step(st, action):
        r, c, p, d = st.row, st.col, st.passenger, st.destination
        flag = st.fickle if fickle else None
        extra = (flag,) if fickle else ()
        if action in delta:
            if slip == 0 or blocked(r, c, action):
                outs = [(1.0, go(r, c, action))]
            else:
                outs = [(1 - slip, go(r, c, action))] + [(slip / 2, go(r, c, m)) for m in lateral[action]]
            for prob, (r2, c2) in outs:
                if fickle and flag == "pending" and p == "taxi" and (r2, c2) != (r, c):
                    yield prob * (1 - f), (r2, c2, p, d, "settled"), -1
                    for d2 in names:
                        if d2 != d:
                            yield prob * f / (k - 1), (r2, c2, p, d2, "settled"), -1
                else:
                    yield prob, (r2, c2, p, d, *extra), -1
        elif action == "pickup":
            if p != "taxi" and locs[names.index(p)] == (r, c):
                yield 1.0, (r, c, "taxi", d, *extra), -1
            else:
                yield 1.0, st, -10
        else:  # dropoff
            if p == "taxi" and (r, c) == locs[names.index(d)]:
                yield 1.0, (r, c, d, d, *extra), 20
            elif p == "taxi" and (r, c) in locs:
                yield 1.0, (r, c, names[locs.index((r, c))], d, *extra), -1
            else:
                yield 1.0, st, -10

    def terminal(st):
        return st.passenger == st.destination and (st.row, st.col) == locs[names.index(st.destination)]

    init = np.array(
        [
            st.passenger != "taxi"
            and st.passenger != st.destination
            and (not fickle or st.fickle == "pending")
            for st in space
        ],
        dtype=float,
    )
    return TabularMDP.from_step(
        space, taxi.ACTIONS, step, gamma, terminal=terminal, initial=init / init.sum()
    )


def assert_same_model(a: TabularMDP, b: TabularMDP, atol: float = 0.0) -> None:
    assert a.space == b.space
    assert a.actions == b.actions
    assert a.gamma == b.gamma
    np.testing.assert_array_equal(a.terminal, b.terminal)
    np.testing.assert_array_equal(a.available, b.available)
    np.testing.assert_allclose(a.initial, b.initial, rtol=0, atol=1e-15)
    np.testing.assert_allclose(a.rewards, b.rewards, rtol=0, atol=atol)
    diff = abs(a.transitions - b.transitions)
    assert diff.nnz == 0 or diff.max() <= atol


# ---- gymnasium's Taxi-v4 ---------------------------------------------------------------------
@pytest.mark.parametrize("rainy", [False, True])
def test_equals_gymnasium_taxi_v4_exactly(rainy):
    env = gym.make("Taxi-v4", is_rainy=rainy)
    ours = taxi.make(size=5, terminals=4, slip=0.2 if rainy else 0.0).mdp
    ref = TabularMDP.from_gymnasium(env, gamma=0.95)
    assert_same_model(ours, ref, atol=0.0)  # bit for bit
    assert ours.n_states == 500 and ours.n_actions == 6
    assert ours.actions == ("south", "north", "east", "west", "pickup", "dropoff")
    assert np.count_nonzero(ours.initial) == 300
    np.testing.assert_array_equal(ours.initial, env.unwrapped.initial_state_distrib)
    np.testing.assert_array_equal(np.flatnonzero(ours.terminal), [0, 85, 410, 475])


@pytest.mark.parametrize("rainy", [False, True])
def test_every_entry_of_gymnasium_P(rainy):
    """Entry by entry against env.unwrapped.P itself (not through from_gymnasium)."""
    u = gym.make("Taxi-v4", is_rainy=rainy).unwrapped
    mdp = taxi.make(slip=0.2 if rainy else 0.0).mdp
    for s in range(500):
        row, col, p, d = u.decode(s)
        assert mdp.space.index(mdp.space.state(s)) == s
        st = mdp.space.state(s)
        assert (st.row, st.col) == (row, col)
        assert mdp.space.code("passenger", st.passenger) == p
        assert mdp.space.code("destination", st.destination) == d
        done = {s2 for a in range(6) for (_, s2, _, t) in u.P[s][a] if t}
        for a in range(6):
            entries = u.P[s][a]
            if mdp.terminal[s]:
                assert mdp.successors(s, a)[0].size == 0 and mdp.rewards[s, a] == 0
                continue
            expect: dict[int, float] = {}
            for prob, s2, _, _ in entries:
                expect[s2] = expect.get(s2, 0.0) + prob
            idx, probs = mdp.successors(s, a)
            assert dict(zip(idx.tolist(), probs.tolist(), strict=True)) == pytest.approx(expect, abs=0)
            assert mdp.rewards[s, a] == sum(prob * r for prob, _, r, _ in entries)
            for s2 in done:
                assert mdp.terminal[s2]


def test_map_and_landmarks_are_gymnasiums():
    u = gym.make("Taxi-v4").unwrapped
    assert taxi.render_map(5, 4) == [
        line.decode() for line in u.desc.tobytes().splitlines()
    ] or taxi.render_map(5, 4) == ["".join(c.decode() for c in row) for row in u.desc]
    assert list(taxi.landmarks(5, 4).values()) == u.locs
    assert list(taxi.landmarks(5, 4)) == ["R", "G", "Y", "B"]
    d = taxi.make()
    assert d.landmarks == {"R": (0, 0), "G": (0, 4), "Y": (4, 0), "B": (4, 3)}


def test_policy_driven_in_gymnasium_gets_our_values():
    """Optimal values of our model equal the mean return of its greedy policy in gymnasium's env."""
    mdp = taxi.make(gamma=0.9).mdp
    # plain value iteration with scipy (independent of hmdp.solvers), to 1e-13
    T = mdp.transitions
    V = np.zeros(500)
    for _ in range(5000):
        new = (mdp.rewards + 0.9 * (T @ V).reshape(500, 6)).max(axis=1)
        done = np.abs(new - V).max() < 1e-13
        V = new
        if done:
            break
    pi = (mdp.rewards + 0.9 * (T @ V).reshape(500, 6)).argmax(axis=1)
    env = gym.make("Taxi-v4")
    total = 0.0
    for ep in range(300):
        obs, _ = env.reset(seed=ep)
        v0, g, ret, done = V[obs], 1.0, 0.0, False
        while not done:
            obs, r, term, trunc, _ = env.step(int(pi[obs]))
            ret += g * r
            g *= 0.9
            done = term or trunc
        assert ret == pytest.approx(v0, abs=1e-6)  # deterministic Taxi: the return is V exactly
        total += ret
    assert total / 300 == pytest.approx(float(mdp.initial @ V), abs=1.0)


# ---- fickle Taxi against gymnasium's step() ----------------------------------------------------
class _StubRandom:
    """Drives gymnasium's step(): random() picks the P entry, choice() the new destination."""

    def __init__(self, u: float, pick: int) -> None:
        self.u, self.pick = u, pick

    def random(self) -> float:
        return self.u

    def choice(self, options):
        return options[self.pick]


@pytest.mark.parametrize("rainy", [False, True])
def test_fickle_equals_gymnasium_step_in_distribution(rainy):
    """Our flag 'pending' = gymnasium's hidden coin not yet revealed: mix its two step() laws 0.3 / 0.7."""
    mdp = taxi.make(slip=0.2 if rainy else 0.0, fickle=True).mdp
    env = gym.make("Taxi-v4", is_rainy=rainy, fickle_passenger=True)
    u = env.unwrapped
    space = mdp.space
    for s in range(mdp.n_states):
        if mdp.terminal[s]:
            continue
        st = space.state(s)
        gs = space.index((st.row, st.col, st.passenger, st.destination, "pending")) // 2
        for a in range(6):
            entries = u.P[gs][a]
            cum = np.cumsum([e[0] for e in entries])
            lows = np.concatenate([[0.0], cum[:-1]])
            expect: dict[int, float] = {}
            coins = [(True, 0.3), (False, 0.7)] if st.fickle == "pending" else [(False, 1.0)]
            for coin, pc in coins:
                for i, (prob, _, r, _) in enumerate(entries):
                    if prob == 0:
                        continue
                    for pick in range(3):
                        u.s, u.fickle_step = gs, coin
                        u.np_random = _StubRandom((lows[i] + cum[i]) / 2, pick)
                        s2, r2, *_ = env.unwrapped.step(a)
                        assert r2 == r
                        changed_dest = coin and not u.fickle_step
                        w = pc * prob * (1 / 3 if changed_dest else 1.0)
                        gr, gc, _, _ = u.decode(s2)
                        moved = (gr, gc) != (st.row, st.col)
                        settle = st.fickle == "settled" or (st.passenger == "taxi" and moved)
                        key = 2 * int(s2) + int(settle)
                        expect[key] = expect.get(key, 0.0) + w
                        if not changed_dest:
                            break  # choice() unused: one pass is enough
            idx, probs = mdp.successors(s, a)
            got = dict(zip(idx.tolist(), probs.tolist(), strict=True))
            assert got == pytest.approx({k: v for k, v in expect.items() if v > 0}, abs=1e-12), (st, a)


def test_fickle_with_zero_probability_projects_to_plain_taxi():
    plain = taxi.make(size=6, terminals=5, slip=0.2).mdp
    fick = taxi.make(size=6, terminals=5, slip=0.2, fickle=True, fickle_probability=0.0).mdp
    T = fick.transitions.toarray().reshape(plain.n_states, 2, 6, plain.n_states, 2).sum(axis=4)
    for flag in range(2):
        np.testing.assert_allclose(
            T[:, flag], plain.transitions.toarray().reshape(plain.n_states, 6, -1), atol=1e-15
        )
        np.testing.assert_array_equal(fick.rewards.reshape(-1, 2, 6)[:, flag], plain.rewards)


# ---- larger grids: the layout rule and an independent from_step model ----------------------------
@pytest.mark.parametrize("n", [5, 6, 7, 9, 10, 13, 20, 50])
def test_layout_rule(n):
    np.testing.assert_array_equal(taxi.walls(n), np.array(ref_walls(n)))
    for k in (2, 3, 4, 5, 8, 9, 16, 17):
        got = list(taxi.landmarks(n, k).values())
        assert got == ref_landmarks(n, k)
        assert len(set(got)) == k
    lines = taxi.render_map(n, 4)
    assert len(lines) == n + 2 and all(len(line) == 2 * n + 1 for line in lines)


def test_landmark_names():
    assert taxi.landmark_names(4) == ("R", "G", "Y", "B")
    assert taxi.landmark_names(8) == ("R", "G", "Y", "B", "A", "C", "D", "E")
    names = taxi.landmark_names(30)
    assert len(set(names)) == 30 and names[25] == "Z" and names[26:] == ("L26", "L27", "L28", "L29")
    assert taxi.make(size=10, terminals=8).mdp.space.variable("passenger").values[-1] == "taxi"


def test_large_layout_has_every_cell_reachable():
    mdp = taxi.make(size=10, terminals=8).mdp
    sp_ = mdp.space
    # from the start cell (0, 0), with the passenger waiting at R going to G, drive anywhere
    start = sp_.index((0, 0, "R", "G"))
    seen, todo = {start}, [start]
    while todo:
        s = todo.pop()
        for a in range(4):
            for s2 in mdp.successors(s, a)[0].tolist():
                if s2 not in seen:
                    seen.add(s2)
                    todo.append(s2)
    assert len(seen) == 100


@pytest.mark.parametrize(
    ("n", "k", "slip", "fickle"),
    [(5, 4, 0.0, False), (6, 3, 0.3, False), (10, 8, 0.2, False), (7, 5, 0.0, True), (8, 4, 0.2, True)],
)
def test_vectorized_equals_from_step(n, k, slip, fickle):
    ours = taxi.make(size=n, terminals=k, slip=slip, fickle=fickle, gamma=0.9).mdp
    assert_same_model(ours, ref_model(n, k, slip, fickle, 0.9), atol=1e-12)


def test_domain_features_and_params():
    d = taxi.make(size=6, terminals=5, slip=0.1)
    assert isinstance(d, Domain) and d.name == "taxi" and d.graph.root.name == "Root"
    assert d.features.shape == (d.mdp.n_states, 4) and d.features.dtype == np.float64
    assert d.feature_names == ("row", "col", "passenger", "destination")
    np.testing.assert_array_equal(d.features, d.mdp.space.decode())
    assert d.params["size"] == 6 and d.params["slip"] == 0.1
    assert d.space is d.mdp.space
    f = taxi.make(fickle=True)
    assert f.features.shape == (1000, 5) and f.feature_names[-1] == "fickle"
    assert f.mdp.space.variable("fickle").values == ("pending", "settled")
    assert np.count_nonzero(f.mdp.initial) == 300
    assert "taxi" in repr(d)
    assert taxi.make(**d.params).mdp.n_states == d.mdp.n_states
    assert f.params["fickle_probability"] == 0.3 and "fickle_probability" not in d.params


def test_domain_pickles():
    # the model, features and layout; the task graph's own pickling is tested with hmdp.taskgraph
    d = dataclasses.replace(taxi.make(size=6, terminals=5, slip=0.2, fickle=True), graph=None)
    d2 = pickle.loads(pickle.dumps(d))
    assert (d2.mdp.transitions != d.mdp.transitions).nnz == 0
    np.testing.assert_array_equal(d2.features, d.features)
    assert d2.landmarks == d.landmarks and d2.params == d.params and d2.mdp.space == d.mdp.space


def test_sizes_and_counts():
    for n, k in [(5, 4), (10, 8), (20, 16)]:
        mdp = taxi.make(size=n, terminals=k).mdp
        assert mdp.n_states == n * n * (k + 1) * k
        assert int(mdp.terminal.sum()) == k
        assert np.count_nonzero(mdp.initial) == n * n * k * (k - 1)
        sums = np.asarray(mdp.transitions.sum(axis=1)).reshape(-1, 6)
        np.testing.assert_allclose(sums[~mdp.terminal], 1.0, atol=1e-12)


# ---- bad input -------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("kwargs", "exc", "match"),
    [
        (dict(size=4), ModelError, r"size must be >= 5; got 4"),
        (dict(size=5.0), ModelTypeError, r"size must be an integer; got float"),
        (dict(terminals=1), ModelError, r"terminals must be in \[2, 25\]; got 1"),
        (dict(terminals=26), ModelError, r"terminals must be in \[2, 25\]; got 26"),
        (dict(slip=1.5), ModelError, r"slip must be a probability in \[0, 1\]; got 1.5"),
        (dict(slip=float("nan")), ModelError, r"slip must be a probability"),
        (dict(slip="0.2"), ModelTypeError, r"slip must be a number; got str"),
        (dict(fickle=1), ModelTypeError, r"fickle must be a bool; got int"),
        (dict(fickle=True, fickle_probability=-0.1), ModelError, r"fickle_probability must be a probability"),
        (dict(gamma=1.5), ModelError, r"gamma must lie in \[0, 1\)"),
    ],
)
def test_bad_arguments(kwargs, exc, match):
    with pytest.raises(exc, match=match):
        taxi.make(**kwargs)


def test_gamma_one_is_accepted_taxi_terminates_properly():
    assert taxi.make(gamma=1.0).mdp.gamma == 1.0


# ---- scale -----------------------------------------------------------------------------------
@pytest.mark.slow
def test_taxi_50x50_16_terminals_builds_in_seconds():
    t0 = time.perf_counter()
    mdp = taxi.make(size=50, terminals=16).mdp
    elapsed = time.perf_counter() - t0
    assert mdp.n_states == 680_000 and mdp.n_actions == 6
    assert elapsed < 20.0  # ~2 s on an idle core; generous for a loaded 2-core machine
