"""hmdp.domains.taxi against gymnasium's Taxi-v4 (plain, rainy, fickle) and an independent from_step model."""

from __future__ import annotations

import dataclasses
import functools
import math
import pickle
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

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
def test_taxi_50x50_16_terminals_builds():
    # its build time is measured in benchmarks/, not asserted here
    mdp = taxi.make(size=50, terminals=16).mdp
    assert mdp.n_states == 680_000 and mdp.n_actions == 6


# ---- rules="dietterich": Dietterich's (2000) and the CHIRL paper's reward rules ----------------------
def ref_dense_dietterich(
    n: int, k: int, slip: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Dietterich-rules Taxi written out by hand: P (A, S, S), R (S, A), terminal (S,), initial (S,).

    Independent of hmdp: the index is computed by its formula, the moves from ``ref_walls``;
    rows of terminal states are zero (the model ignores them).
    """
    wall = ref_walls(n)
    locs = ref_landmarks(n, k)
    S, A = n * n * (k + 1) * k, 6
    P = np.zeros((A, S, S))
    R = np.zeros((S, A))
    terminal = np.zeros(S, dtype=bool)
    initial = np.zeros(S)
    delta = [(1, 0), (-1, 0), (0, 1), (0, -1)]  # south, north, east, west
    lateral = [(2, 3), (3, 2), (1, 0), (0, 1)]

    def index(r: int, c: int, p: int, d: int) -> int:
        return ((r * n + c) * (k + 1) + p) * k + d

    def blocked(r: int, c: int, m: int) -> bool:
        return [r == n - 1, r == 0, c == n - 1 or wall[r][c], c == 0 or wall[r][c - 1]][m]

    def go(r: int, c: int, m: int) -> tuple[int, int]:
        return (r, c) if blocked(r, c, m) else (r + delta[m][0], c + delta[m][1])

    for r in range(n):
        for c in range(n):
            for p in range(k + 1):  # k: in the taxi
                for d in range(k):
                    s = index(r, c, p, d)
                    if p == d and locs[d] == (r, c):
                        terminal[s] = True
                        continue
                    initial[s] = float(p < k and p != d)
                    for m in range(4):
                        if slip == 0 or blocked(r, c, m):
                            outs = [(1.0, go(r, c, m))]
                        else:
                            side = (1 - (1 - slip)) / 2  # gymnasium's (and hmdp's) float expression
                            outs = [(1 - slip, go(r, c, m))] + [(side, go(r, c, x)) for x in lateral[m]]
                        for prob, (r2, c2) in outs:
                            P[m, s, index(r2, c2, p, d)] += prob
                        R[s, m] = -1.0
                    if p < k and locs[p] == (r, c):
                        P[4, s, index(r, c, k, d)], R[s, 4] = 1.0, -1.0
                    else:
                        P[4, s, s], R[s, 4] = 1.0, -10.0
                    if p == k and locs[d] == (r, c):
                        P[5, s, index(r, c, d, d)], R[s, 5] = 1.0, 20.0
                    else:
                        P[5, s, s], R[s, 5] = 1.0, -10.0
    return P, R, terminal, initial / initial.sum()


@pytest.mark.parametrize(("n", "k", "slip"), [(5, 4, 0.2), (6, 4, 0.0), (6, 3, 0.2)])
def test_dietterich_rules_equal_dense_reference_exactly(n, k, slip):
    mdp = taxi.make_mdp(size=n, terminals=k, slip=slip, rules="dietterich")
    P, R, terminal, initial = ref_dense_dietterich(n, k, slip)
    S = mdp.n_states
    assert S == P.shape[1] and mdp.actions == taxi.ACTIONS
    got = mdp.transitions.toarray().reshape(S, 6, S).transpose(1, 0, 2)
    np.testing.assert_array_equal(got, P)
    np.testing.assert_array_equal(mdp.rewards, R)
    np.testing.assert_array_equal(mdp.terminal, terminal)
    np.testing.assert_array_equal(mdp.initial, initial)


@pytest.mark.parametrize("fickle", [False, True])
def test_rules_differ_only_at_dropoffs_with_the_passenger_aboard_at_a_wrong_landmark(fickle):
    gym_ = taxi.make_mdp(size=6, terminals=5, slip=0.2, fickle=fickle)
    die = taxi.make_mdp(size=6, terminals=5, slip=0.2, fickle=fickle, rules="dietterich")
    assert_same_model(gym_, taxi.make_mdp(size=6, terminals=5, slip=0.2, fickle=fickle, rules="gymnasium"))
    S = gym_.n_states
    cols = gym_.space.decode()
    locs = list(taxi.landmarks(6, 5).values())
    here = np.array([locs.index((r, c)) if (r, c) in locs else -1 for r, c in cols[:, :2].tolist()])
    # the passenger aboard, the taxi at a landmark, not the destination
    wrong = (cols[:, 2] == 5) & (here >= 0) & (here != cols[:, 3])
    assert wrong.sum() == 5 * 4 * (2 if fickle else 1)  # k landmarks x (k - 1) other destinations
    same = np.ones((S, 6), dtype=bool)
    same[wrong, 5] = False
    rows = np.flatnonzero(same.ravel())  # row s * 6 + a of the (S * A, S) transitions
    assert (gym_.transitions[rows] != die.transitions[rows]).nnz == 0
    np.testing.assert_array_equal(gym_.rewards[same], die.rewards[same])
    np.testing.assert_array_equal(gym_.rewards[wrong, 5], -1.0)
    np.testing.assert_array_equal(die.rewards[wrong, 5], -10.0)
    stay = die.transitions[np.flatnonzero(wrong) * 6 + 5].toarray()
    np.testing.assert_array_equal(stay, np.eye(S)[wrong])  # the passenger stays aboard
    for name in ("terminal", "initial", "available"):
        np.testing.assert_array_equal(getattr(gym_, name), getattr(die, name))


def test_dietterich_rules_specific_transitions():
    mdp = taxi.make_mdp(rules="dietterich")
    gmdp = taxi.make_mdp()
    sp_ = mdp.space
    pickup, dropoff = taxi.ACTIONS.index("pickup"), taxi.ACTIONS.index("dropoff")

    def state(values):
        return sp_.state(sp_.index(values))

    def one(m, values, a):
        idx, probs = m.successors(sp_.index(values), a)
        assert probs.tolist() == [1.0]
        return sp_.state(int(idx[0])), float(m.rewards[sp_.index(values), a])

    # passenger aboard at R, destination G: Dietterich -10 and nothing changes; gymnasium lets it out at R
    assert one(mdp, (0, 0, "taxi", "G"), dropoff) == (state((0, 0, "taxi", "G")), -10.0)
    assert one(gmdp, (0, 0, "taxi", "G"), dropoff) == (state((0, 0, "R", "G")), -1.0)
    # at the destination G: +20 into a terminal state
    nxt, r = one(mdp, (0, 4, "taxi", "G"), dropoff)
    assert (nxt, r) == (state((0, 4, "G", "G")), 20.0) and mdp.terminal[sp_.index(nxt)]
    assert mdp.terminal[sp_.index((0, 4, "G", "G"))] and int(mdp.terminal.sum()) == 4
    # off a landmark, or with no passenger aboard: -10, nothing changes (both rules)
    for m in (mdp, gmdp):
        assert one(m, (2, 2, "taxi", "G"), dropoff) == (state((2, 2, "taxi", "G")), -10.0)
        assert one(m, (0, 0, "R", "G"), dropoff) == (state((0, 0, "R", "G")), -10.0)
    # pickup: legal only at the waiting passenger's cell
    assert one(mdp, (4, 0, "Y", "B"), pickup) == (state((4, 0, "taxi", "B")), -1.0)
    assert one(mdp, (4, 3, "Y", "B"), pickup) == (state((4, 3, "Y", "B")), -10.0)
    assert one(mdp, (4, 0, "taxi", "B"), pickup) == (state((4, 0, "taxi", "B")), -10.0)


@functools.cache
def _dietterich(n: int, slip: float) -> TabularMDP:
    return taxi.make_mdp(size=n, terminals=4, slip=slip, rules="dietterich")


@st.composite
def _taxi_states(draw):
    """A size, a slip, a state (the taxi at a landmark half the time) and an action."""
    n = draw(st.sampled_from([5, 6, 7]))
    cells = list(taxi.landmarks(n, 4).values())
    cell = draw(st.sampled_from(cells) | st.tuples(st.integers(0, n - 1), st.integers(0, n - 1)))
    names = taxi.landmark_names(4)
    values = (*cell, draw(st.sampled_from((*names, taxi.TAXI))), draw(st.sampled_from(names)))
    return n, draw(st.sampled_from([0.0, 0.2])), values, draw(st.integers(0, 5))


@settings(max_examples=200, deadline=None)
@given(case=_taxi_states())
def test_dietterich_passenger_moves_only_by_pickup_at_its_cell_and_the_delivery(case):
    n, slip, values, a = case
    mdp = _dietterich(n, slip)
    s = mdp.space.index(values)
    st_ = mdp.space.state(s)
    locs = taxi.landmarks(n, 4)
    idx, probs = mdp.successors(s, a)
    if mdp.terminal[s]:
        assert idx.size == 0
        return
    assert probs.sum() == pytest.approx(1.0, abs=1e-12)
    for s2 in idx.tolist():
        nxt = mdp.space.state(s2)
        assert nxt.destination == st_.destination
        if nxt.passenger == st_.passenger:
            # a dropoff with the passenger aboard at the destination always delivers
            assert not (a == 5 and nxt.passenger == "taxi" and locs[st_.destination] == (st_.row, st_.col))
            if a >= 4:  # an illegal pickup or dropoff: nothing changes, -10
                assert s2 == s and mdp.rewards[s, a] == -10.0
            continue
        assert (nxt.row, nxt.col) == (st_.row, st_.col)
        if a == 4:  # pickup at the waiting passenger's cell
            assert st_.passenger != "taxi" and locs[st_.passenger] == (st_.row, st_.col)
            assert nxt.passenger == "taxi" and mdp.rewards[s, a] == -1.0
        else:  # the delivery, into a terminal state
            assert a == 5 and st_.passenger == "taxi" and locs[st_.destination] == (st_.row, st_.col)
            assert nxt.passenger == st_.destination and mdp.terminal[s2] and mdp.rewards[s, a] == 20.0


@pytest.mark.parametrize("n", [5, 10])
@pytest.mark.parametrize("slip", [0.0, 0.2])
def test_dietterich_hierarchy_value_equals_flat_value(n, slip):
    """Recursively optimal = optimal: Put ends only by the delivery, WRONG_DROPOFF is never paid."""
    from hmdp.solvers import solve_hierarchy, value_iteration

    d = taxi.make(size=n, slip=slip, rules="dietterich")
    assert d.params["rules"] == "dietterich"
    assert d.graph.check_abstractions() == []
    hs = solve_hierarchy(d.graph, tol=1e-10)
    flat = value_iteration(d.mdp, tol=1e-10)
    assert hs.converged and flat.converged
    start = np.flatnonzero(d.mdp.initial > 0)
    assert start.size == n * n * 12
    np.testing.assert_allclose(hs.values_at(start), flat.values[start], rtol=0, atol=1e-8)


@pytest.mark.parametrize("bad", ["maxq", "Dietterich", "", None, 1])
def test_bad_rules(bad):
    match = rf"rules must be one of 'gymnasium', 'dietterich'; got {re.escape(repr(bad))}$"
    with pytest.raises(ModelError, match=match) as exc:
        taxi.make(rules=bad)
    assert isinstance(exc.value, ValueError)
    with pytest.raises(ModelError, match=match):
        taxi.make_mdp(rules=bad)


def test_rules_recorded_in_params():
    assert taxi.RULES == ("gymnasium", "dietterich")
    assert taxi.make().params["rules"] == "gymnasium"
    d = taxi.make(size=6, slip=0.2, rules="dietterich")
    assert d.params["rules"] == "dietterich" and "rules='dietterich'" in repr(d)
    again = taxi.make(**d.params)
    assert (again.mdp.transitions != d.mdp.transitions).nnz == 0
    np.testing.assert_array_equal(again.mdp.rewards, d.mdp.rewards)
