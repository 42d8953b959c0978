"""hmdp.domains.jctnav: map geometry, rewards, features, model, experts and demonstrations.

Independent references: the layout rule re-derived cell by cell, a pure-Python step function
built with ``TabularMDP.from_step``, a numpy value iteration in the state-reward convention,
exact absorption probabilities by a sparse solve, and Monte Carlo returns of the rollouts.
"""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.sparse.csgraph import breadth_first_order

from hmdp import FactoredSpace, ModelError, ModelTypeError, TabularMDP
from hmdp.domains import Domain, jctnav
from hmdp.domains.jctnav import ACTIONS, CONTEXTS, DIVIDER, JUNCTION, LANE, NO_LANE, OFF_ROAD

N = 32
W = 9  # road width: 4 lanes, divider, 4 lanes
MOVES = {
    "stay": (0, 0),
    "north": (-1, 0),
    "northeast": (-1, 1),
    "east": (0, 1),
    "southeast": (1, 1),
    "south": (1, 0),
    "southwest": (1, -1),
    "west": (0, -1),
    "northwest": (-1, -1),
}
CLOCKWISE = [a for a in ACTIONS if a != "stay"]


@pytest.fixture(scope="module")
def dom() -> jctnav.JctNavDomain:
    return jctnav.make(seed=0)


@pytest.fixture(scope="module")
def fixed() -> jctnav.JctNavDomain:
    """A hand-placed junction: box rows 10..18, columns 12..20."""
    return jctnav.make(junction=(10, 12))


def idx(r: int, c: int, n: int = N) -> int:
    return r * n + c


# ---- geometry ---------------------------------------------------------------------------
def test_junction_placement_follows_the_seed() -> None:
    for seed in range(20):
        rng = np.random.default_rng(seed)
        h, v = int(rng.integers(4, N - 12)), int(rng.integers(4, N - 12))
        d = jctnav.make(seed=seed)
        assert d.junction == (h, v)
        assert 4 <= h <= N - 13 and 4 <= v <= N - 13
        again = jctnav.make(seed=seed)
        assert np.array_equal(d.road_map, again.road_map)
        assert np.array_equal(d.features, again.features)
    assert len({jctnav.make(seed=s).junction for s in range(20)}) > 10
    g = jctnav.make(seed=np.random.default_rng(5))
    assert g.junction == jctnav.make(seed=5).junction


@pytest.mark.parametrize("seed", [0, 1, 7])
def test_road_geometry_cell_by_cell(seed: int) -> None:
    d = jctnav.make(seed=seed)
    h, v = d.junction
    rm, lm = d.road_map, d.lane_map
    assert rm.shape == (N, N) and lm.shape == (N, N)
    for r in range(N):
        for c in range(N):
            in_h, in_v = h <= r < h + W, v <= c < v + W
            if in_h and in_v:
                want, lane = JUNCTION, NO_LANE
            elif in_v:  # vertical road, forward = north, lanes from the west edge
                k = c - v
                want = DIVIDER if k == 4 else LANE
                lane = NO_LANE if k == 4 else (k if k < 4 else k - 1)
            elif in_h:
                k = r - h if c > v else (W - 1) - (r - h)  # east arm from the north edge, west from the south
                want = DIVIDER if k == 4 else LANE
                lane = NO_LANE if k == 4 else (k if k < 4 else k - 1)
            else:
                want, lane = OFF_ROAD, NO_LANE
            assert rm[r, c] == want, (r, c)
            assert lm[r, c] == lane, (r, c)


def test_each_arm_has_eight_lanes_and_a_divider(fixed: jctnav.JctNavDomain) -> None:
    h, v = fixed.junction
    south = fixed.road_map[N - 1]
    north = fixed.road_map[0]
    west = fixed.road_map[:, 0]
    east = fixed.road_map[:, N - 1]
    for line in (south, north, west, east):
        assert np.count_nonzero(line == LANE) == 8
        assert np.count_nonzero(line == DIVIDER) == 1
        on = np.flatnonzero(line != OFF_ROAD)
        assert np.array_equal(on, np.arange(on[0], on[0] + W))  # contiguous, 9 wide
        assert line[on[4]] == DIVIDER  # centre divider
    assert np.array_equal(fixed.lane_map[N - 1, v : v + W], [0, 1, 2, 3, NO_LANE, 4, 5, 6, 7])
    assert np.array_equal(fixed.lane_map[h : h + W, 0], [7, 6, 5, 4, NO_LANE, 3, 2, 1, 0])
    assert np.array_equal(fixed.lane_map[h : h + W, N - 1], [0, 1, 2, 3, NO_LANE, 4, 5, 6, 7])
    assert (fixed.road_map[h : h + W, v : v + W] == JUNCTION).all()
    assert np.count_nonzero(fixed.road_map == JUNCTION) == 81
    assert np.count_nonzero(fixed.road_map == DIVIDER) == 2 * (N - W)


def test_terminal_cells_are_the_border_but_the_entry(fixed: jctnav.JctNavDomain) -> None:
    _, v = fixed.junction
    term = fixed.mdp.terminal.reshape(N, N)
    border = np.zeros((N, N), dtype=bool)
    border[0, :] = border[-1, :] = border[:, 0] = border[:, -1] = True
    border[N - 1, v : v + W] = False
    assert np.array_equal(term, border)
    assert fixed.mdp.n_states == N * N and fixed.mdp.actions == ACTIONS


def test_bad_arguments_raise_our_errors() -> None:
    with pytest.raises(ModelError, match="size must be >= 17"):
        jctnav.make(size=16)
    with pytest.raises(ModelError, match="junction row must be in \\[4, 19\\]; got 20"):
        jctnav.make(junction=(20, 5))
    with pytest.raises(ModelError, match="junction col"):
        jctnav.make(junction=(5, 3))
    with pytest.raises(ModelTypeError, match="junction must be a pair"):
        jctnav.make(junction=5)  # type: ignore[arg-type]  # the wrong kind on purpose
    with pytest.raises(ModelError, match="slip must be a probability"):
        jctnav.make(slip=1.5)
    with pytest.raises(ModelTypeError, match="seed must be an int"):
        jctnav.make(seed="x")  # type: ignore[arg-type]  # the wrong kind on purpose
    d = jctnav.make(size=17, seed=3)
    assert d.junction == (4, 4) and d.mdp.n_states == 17 * 17


# ---- rewards ------------------------------------------------------------------------------
def test_reward_values_at_hand_picked_cells(fixed: jctnav.JctNavDomain) -> None:
    # box rows 10..18, cols 12..20; vertical divider col 16, horizontal divider row 14
    R = {c: fixed.reward(c).reshape(N, N) for c in CONTEXTS}
    for (rule, intention), r in R.items():
        rs = rule == "RS"
        assert r[25, 18] == (0.0 if rs else -10.0)  # south arm, east half (northbound under RS)
        assert r[25, 13] == (-10.0 if rs else 0.0)  # south arm, west half
        assert r[25, 16] == -5.0 and r[3, 16] == -5.0 and r[14, 5] == -5.0  # dividers
        assert r[25, 2] == -10.0 and r[0, 0] == -10.0  # off-road
        assert r[12, 14] == 0.0 and r[14, 16] == 0.0  # junction box, its centre
        assert r[3, 18] == (0.0 if rs else -10.0)  # north arm east half: RS northbound
        assert r[11, 5] == (0.0 if rs else -10.0)  # west arm north half: RS westbound
        assert r[17, 5] == (-10.0 if rs else 0.0)  # west arm south half: LS westbound
        assert r[17, 25] == (0.0 if rs else -10.0)  # east arm south half: RS eastbound
        assert r[11, 25] == (-10.0 if rs else 0.0)
        # exits: +1 only on the intended arm's border, in a correct lane
        assert r[0, 18] == (1.0 if rs and intention == "ST" else (0.0 if rs else -10.0))
        assert r[0, 13] == (1.0 if not rs and intention == "ST" else (-10.0 if rs else 0.0))
        assert r[11, 0] == (1.0 if rs and intention == "TL" else (0.0 if rs else -10.0))
        assert r[17, 0] == (1.0 if not rs and intention == "TL" else (-10.0 if rs else 0.0))
        assert r[17, N - 1] == (1.0 if rs and intention == "TR" else (0.0 if rs else -10.0))
        assert r[11, N - 1] == (1.0 if not rs and intention == "TR" else (-10.0 if rs else 0.0))
        assert r[N - 1, 18] == (0.0 if rs else -10.0)  # the entry row pays no +1
        assert np.count_nonzero(r == 1.0) == 4  # the four correct exit lanes
        assert set(np.unique(r)) <= {-10.0, -5.0, 0.0, 1.0}


def test_rule_halves_and_intentions_differ(fixed: jctnav.JctNavDomain) -> None:
    r = np.stack([fixed.reward(c) for c in CONTEXTS])
    assert len({row.tobytes() for row in r}) == 6
    lanes = fixed.lane_map.reshape(-1)
    on = fixed.road_map.reshape(-1) == LANE
    not_exit = ~fixed.mdp.terminal
    for k, (rule, _) in enumerate(CONTEXTS):
        good = on & not_exit & ((lanes >= 4) if rule == "RS" else (lanes < 4))
        bad = on & not_exit & ~((lanes >= 4) if rule == "RS" else (lanes < 4))
        assert (r[k, good] == 0).all() and (r[k, bad] == -10).all()


@pytest.mark.parametrize("seed", [0, 4, 11])
def test_reward_is_a_function_of_the_features(seed: int) -> None:
    d = jctnav.make(seed=seed)
    _, group = np.unique(d.features, axis=0, return_inverse=True)
    group = group.ravel()
    for c in CONTEXTS:
        r = d.reward(c)
        lo = np.full(group.max() + 1, np.inf)
        hi = np.full(group.max() + 1, -np.inf)
        np.minimum.at(lo, group, r)
        np.maximum.at(hi, group, r)
        assert np.array_equal(lo, hi), c


# ---- features -----------------------------------------------------------------------------
def test_features_are_one_hot_blocks(dom: jctnav.JctNavDomain) -> None:
    F = dom.features
    assert F.shape == (N * N, 36) and F.dtype == np.float64
    assert len(dom.feature_names) == 36
    assert dom.feature_names[:9] == (*(f"lane={k}" for k in range(8)), "lane=none")
    assert set(np.unique(F)) == {0.0, 1.0}
    assert (F[:, :9].sum(axis=1) == 1).all()
    for j in range(9):
        assert (F[:, 9 + 3 * j : 12 + 3 * j].sum(axis=1) == 1).all()
    assert np.array_equal(F[:, :9].argmax(axis=1), dom.lane_map.reshape(-1))
    centre = F[:, 9 + 3 * 4 : 12 + 3 * 4].argmax(axis=1)  # map[+0,+0]
    kind = dom.road_map.reshape(-1)
    want = np.select([kind == OFF_ROAD, kind == DIVIDER], [0, 2], 1)
    assert np.array_equal(centre, want)


def test_window_by_hand(fixed: jctnav.JctNavDomain) -> None:
    names = fixed.feature_names

    def window(r: int, c: int) -> list[str]:
        row = fixed.features[idx(r, c)]
        return [names[j].split("=")[1] for j in np.flatnonzero(row[9:]) + 9]

    # south arm next to the divider (col 16) on its east side
    assert window(25, 17) == ["divider", "on_road", "on_road"] * 3
    # west-arm exit cell in the north edge lane: top row off-road, left column off the grid
    off, on = "off_road", "on_road"
    assert window(10, 0) == [off, off, off, off, on, on, off, on, on]
    # the entry road continues below the bottom edge; off-road below the other bottom cells
    assert window(N - 1, 18) == ["on_road"] * 9
    assert window(N - 1, 2) == ["off_road"] * 9


# ---- the model ----------------------------------------------------------------------------
def reference_mdp(d: jctnav.JctNavDomain, slip: float) -> TabularMDP:
    n = d.layout.size if d.layout is not None else N
    space = FactoredSpace([("row", n), ("col", n)])

    def step(s, action):  # type: ignore[no-untyped-def]
        if action == "stay":
            return [(1.0, (s.row, s.col), 0.0)]
        i = CLOCKWISE.index(action)
        out = []
        for p, m in ((1 - slip, action), (slip / 2, CLOCKWISE[i - 1]), (slip / 2, CLOCKWISE[(i + 1) % 8])):
            dr, dc = MOVES[m]
            r, c = s.row + dr, s.col + dc
            if not (0 <= r < n and 0 <= c < n):
                r, c = s.row, s.col
            out.append((p, (r, c), 0.0))
        return out

    return TabularMDP.from_step(space, ACTIONS, step, 0.95, terminal=d.mdp.terminal, initial=d.mdp.initial)


@pytest.mark.parametrize("slip", [0.0, 0.1, 0.3])
def test_dynamics_match_a_step_function(slip: float) -> None:
    d = jctnav.make(seed=2, slip=slip)
    ref = reference_mdp(d, slip)
    diff = d.mdp.transitions - ref.transitions
    assert abs(diff).max() < 1e-15
    assert np.array_equal(d.mdp.terminal, ref.terminal)
    sums = np.asarray(d.mdp.transitions.sum(axis=1)).ravel().reshape(N * N, 9)
    assert np.allclose(sums[~d.mdp.terminal], 1.0) and (sums[d.mdp.terminal] == 0).all()
    assert (d.mdp.rewards == 0).all()


def test_start_distributions(fixed: jctnav.JctNavDomain) -> None:
    bottom = (N - 1) * N
    rs = fixed.initial("RS/ST")
    ls = fixed.initial(("LS", "TR"))
    assert np.array_equal(np.flatnonzero(rs), bottom + np.arange(17, 21))
    assert np.array_equal(np.flatnonzero(ls), bottom + np.arange(12, 16))
    assert np.allclose(rs[rs > 0], 0.25)
    assert np.allclose(fixed.mdp.initial, (rs + ls) / 2)
    m = fixed.mdp_for(4)
    assert np.array_equal(m.initial, fixed.initial(4))


def state_reward_vi(
    d: jctnav.JctNavDomain, r: np.ndarray, tol: float = 1e-12
) -> tuple[np.ndarray, np.ndarray]:
    """Value iteration in the state-reward convention: V = max_a R(s) + gamma T V; V(terminal) = R."""
    m = d.mdp
    S, A = m.n_states, m.n_actions
    v = np.where(m.terminal, r, 0.0)
    for _ in range(100_000):
        q = r[:, None] + m.gamma * (m.transitions @ v).reshape(S, A)
        new = np.where(m.terminal, r, q.max(axis=1))
        if np.abs(new - v).max() < tol:
            return new, q
        v = new
    raise AssertionError("reference value iteration did not converge")


@pytest.mark.parametrize("k", range(6))
def test_expert_is_optimal_for_the_state_reward(dom: jctnav.JctNavDomain, k: int) -> None:
    e = dom.expert(k)
    assert e.converged and e.context == CONTEXTS[k]
    v, q = state_reward_vi(dom, dom.reward(k), tol=1e-13)
    live = ~dom.mdp.terminal
    assert np.allclose(e.values, v, atol=1e-8)
    # the expert's action is optimal, and the first optimal one
    best = q.max(axis=1)
    chosen = q[np.arange(q.shape[0]), e.policy]
    assert np.allclose(chosen[live], best[live], atol=1e-8)
    gap = (best[:, None] - q)[live]
    assert not ((gap > 1e-11) & (gap < 1e-9)).any()  # ties (~1e-14) and real gaps are well apart
    first = np.argmax(q >= best[:, None] - 1e-10, axis=1)
    assert np.array_equal(e.policy[live], first[live])
    # the solver's model agrees: mdp_for pays terminal rewards on arrival
    from hmdp.solvers import policy_evaluation

    pe = policy_evaluation(dom.mdp_for(k), e.policy)
    assert np.allclose(pe[live], v[live], atol=1e-8)
    assert dom.expert(k) is e  # cached


def expert_chain(d: jctnav.JctNavDomain, k: int) -> tuple[sp.csr_matrix, np.ndarray]:
    m = d.mdp
    S, A = m.n_states, m.n_actions
    P = sp.csr_matrix(m.transitions[np.arange(S) * A + d.expert(k).policy])
    start = np.flatnonzero(d.initial(k))
    G = sp.bmat(
        [[P, None], [sp.csr_matrix((np.ones(start.size), (np.zeros(start.size), start)), shape=(1, S)), None]]
    )
    G = sp.csr_matrix(sp.hstack([G, sp.csr_matrix((S + 1, 1))]))
    reach = np.zeros(S + 1, dtype=bool)
    reach[breadth_first_order(G, S, directed=True, return_predecessors=False)] = True
    return P, reach[:S]


@pytest.mark.parametrize("slip", [0.0, 0.1, 0.2])
@pytest.mark.parametrize("seed", [0, 3])
def test_expert_reaches_the_intended_exit_in_correct_lanes(seed: int, slip: float) -> None:
    d = jctnav.make(seed=seed, slip=slip)
    arm = d.layout.arm_map.reshape(-1) if d.layout is not None else None
    assert arm is not None
    term = d.mdp.terminal
    for k, (_, intention) in enumerate(CONTEXTS):
        r = d.reward(k)
        P, reach = expert_chain(d, k)
        # every state the expert can visit pays >= 0; every end is an intended exit (+1)
        assert (r[reach] >= 0).all(), CONTEXTS[k]
        ends = np.flatnonzero(reach & term)
        assert ends.size and (r[ends] == 1.0).all()
        assert (arm[ends] == jctnav.ARMS.index(jctnav.EXIT_ARM[intention])).all()
        # exact absorption probability into the intended exit: 1 (no stay loops)
        live = np.flatnonzero(~term)
        Q = P[live][:, live]
        b = np.asarray(P[live][:, ends].sum(axis=1)).ravel()
        h = spla.spsolve(sp.identity(live.size, format="csc") - Q.tocsc(), b)
        start = np.searchsorted(live, np.flatnonzero(d.initial(k)))
        assert np.allclose(h[start], 1.0, atol=1e-10)


# ---- demonstrations -------------------------------------------------------------------
def test_demonstrations_follow_the_experts(dom: jctnav.JctNavDomain) -> None:
    ro = dom.demonstrations(60, rng=1)
    assert ro.n_episodes == 60
    assert np.array_equal(ro.episode_contexts, np.arange(60) % 6)
    assert ro.terminated.all()
    assert ro.states.shape == ro.actions.shape == ro.contexts.shape == ro.episodes.shape
    assert ro.offsets[-1] == ro.states.size and (ro.lengths >= 1).all()
    pol = np.stack([dom.expert(k).policy for k in range(6)])
    assert np.array_equal(ro.actions, pol[ro.contexts, ro.states])
    assert np.array_equal(ro.contexts, ro.episode_contexts[ro.episodes])
    R = np.stack([dom.reward(k) for k in range(6)])
    assert (R[ro.episode_contexts, ro.final_states] == 1.0).all()
    m = dom.mdp
    for i in range(ro.n_episodes):
        states, actions = ro.episode(i)
        k = ro.episode_contexts[i]
        assert dom.initial(k)[states[0]] > 0
        for t, a in enumerate(actions):
            nxt, p = m.successors(int(states[t]), int(a))
            assert states[t + 1] in nxt[p > 0]
        assert not m.terminal[states[:-1]].any() and m.terminal[states[-1]]
    assert ro.context_labels == ("RS/ST", "RS/TL", "RS/TR", "LS/ST", "LS/TL", "LS/TR")


def test_demonstrations_are_seeded(dom: jctnav.JctNavDomain) -> None:
    a = dom.demonstrations(12, rng=7)
    b = dom.demonstrations(12, rng=np.random.default_rng(7))
    c = dom.demonstrations(12, rng=8)
    assert np.array_equal(a.states, b.states) and np.array_equal(a.actions, b.actions)
    assert not (a.states.size == c.states.size and np.array_equal(a.states, c.states))
    one = dom.demonstrations(5, rng=0, contexts="LS/TL")
    assert (one.episode_contexts == 4).all()
    two = dom.demonstrations(4, rng=0, contexts=[("RS", "TR"), 3])
    assert np.array_equal(two.episode_contexts, [2, 3, 2, 3])
    cut = dom.demonstrations(3, rng=0, max_steps=5)
    assert (cut.lengths == 5).all() and not cut.terminated.any()
    with pytest.raises(ModelError, match="n must be >= 1"):
        dom.demonstrations(0)
    with pytest.raises(ModelError, match="unknown context 'XX/ST'"):
        dom.demonstrations(1, contexts="XX/ST")


def test_monte_carlo_returns_match_expert_values(dom: jctnav.JctNavDomain) -> None:
    ro = dom.demonstrations(600, rng=3)
    g = dom.mdp.gamma
    R = np.stack([dom.reward(k) for k in range(6)])
    for k in range(6):
        rets = []
        for i in np.flatnonzero(ro.episode_contexts == k):
            states, _ = ro.episode(i)
            rets.append(np.sum(R[k, states] * g ** np.arange(states.size)))
        v0 = dom.initial(k) @ dom.expert(k).values
        assert abs(np.mean(rets) - v0) < 4 * np.std(rets) / np.sqrt(len(rets)) + 1e-9


# ---- contexts, pickling, picture ------------------------------------------------------------
def test_context_lookup(dom: jctnav.JctNavDomain) -> None:
    assert dom.contexts == CONTEXTS and len(CONTEXTS) == 6
    assert dom.context_index("RS/TL") == 1
    assert dom.context_index("rule(LS)/intention(TR)") == 5
    assert dom.context_index(("LS", "ST")) == 3
    assert dom.context_index(2) == 2
    assert dom.context_variables == {"rule": ("RS", "LS"), "intention": ("ST", "TL", "TR")}
    with pytest.raises(ModelError, match="context index 6 out of range"):
        dom.context_index(6)
    with pytest.raises(ModelTypeError, match="context must be"):
        dom.context_index(1.5)
    with pytest.raises(ModelError, match="unknown context"):
        dom.reward(("RS", "UT"))


def test_domain_contract_and_pickle(dom: jctnav.JctNavDomain) -> None:
    assert isinstance(dom, Domain) and dom.name == "jctnav"
    assert dom.graph is None and dom.state_reward is None
    assert dom.params["junction"] == dom.junction and dom.params["slip"] == 0.1
    assert "jctnav" in repr(dom)
    back = pickle.loads(pickle.dumps(dom))
    assert np.array_equal(back.features, dom.features)
    assert np.array_equal(back.reward(3), dom.reward(3))
    assert (back.mdp.transitions != dom.mdp.transitions).nnz == 0


def test_plot_writes_a_png(dom: jctnav.JctNavDomain, tmp_path) -> None:  # type: ignore[no-untyped-def]
    pytest.importorskip("matplotlib")
    out = tmp_path / "map.png"
    jctnav.plot(dom, path=out)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    fig = jctnav.plot(dom, "RS/TL", rollouts=dom.demonstrations(6, rng=0))
    assert fig.axes
