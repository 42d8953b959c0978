"""TabularMDP: construction paths agree, gymnasium toy-text models entry by entry, persistence, errors."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st

from hmdp import SMDP, FactoredSpace, ModelError, ModelTypeError, SpaceError, TabularMDP

# ---- a small hand-made model, built four ways ---------------------------------------------
# states (x, y), x in 0..2, y in {"lo", "hi"}; (2, "hi") is terminal; "jump" is unavailable at x = 0
SPACE = FactoredSpace([("x", 3), ("y", ["lo", "hi"])])
ACTIONS = ["stay", "right", "jump"]


def small_step(s, a):
    if a == "stay":
        yield 1.0, s, -1.0
    elif a == "right":
        nxt = (min(s.x + 1, 2), s.y)
        yield 0.7, nxt, 0.5
        yield 0.3, s, -0.5
    else:
        yield 0.5, (s.x, "hi"), 2.0
        yield 0.25, (0, "lo"), 0.0
        yield 0.25, (0, "lo"), 1.0  # a repeated successor: probabilities add up


def small_terminal(s):
    return s.x == 2 and s.y == "hi"


def small_available(s, a):
    return not (a == "jump" and s.x == 0)


def small_dense():
    S, A = SPACE.size, len(ACTIONS)
    P = np.zeros((A, S, S))
    R = np.zeros((S, A))
    for s in SPACE:
        i = SPACE.index(s)
        for a, name in enumerate(ACTIONS):
            for p, nxt, r in small_step(s, name):
                j = SPACE.index(nxt) if not isinstance(nxt, int) else nxt
                P[a, i, j] += p
                R[i, a] += p * r
    term = np.array([small_terminal(s) for s in SPACE])
    avail = np.array([[small_available(s, a) for a in ACTIONS] for s in SPACE])
    return P, R, term, avail


def test_from_step_arrays_table_agree():
    m1 = TabularMDP.from_step(
        SPACE, ACTIONS, small_step, 0.9, terminal=small_terminal, available=small_available
    )
    P, R, term, avail = small_dense()
    m2 = TabularMDP.from_arrays(P, R, 0.9, term, available=avail, space=SPACE, actions=ACTIONS)
    m3 = TabularMDP.from_arrays(
        [sp.csr_matrix(P[a]) for a in range(3)], R, 0.9, term, available=avail, space=SPACE, actions=ACTIONS
    )
    rows = [
        (SPACE.index(s), a, SPACE.index(n) if not isinstance(n, int) else n, p, r)
        for s in SPACE
        for a, name in enumerate(ACTIONS)
        for p, n, r in small_step(s, name)
    ]
    cols = [np.array(c) for c in zip(*rows, strict=True)]
    m4 = TabularMDP.from_table(
        SPACE,
        ACTIONS,
        state=cols[0],
        action=cols[1],
        next_state=cols[2],
        probability=cols[3],
        reward=cols[4],
        gamma=0.9,
        terminal=term,
        available=avail,
    )
    for m in (m2, m3, m4):
        assert abs(m.transitions - m1.transitions).max() < 1e-15
        np.testing.assert_allclose(m.rewards, m1.rewards, atol=1e-15)
        np.testing.assert_array_equal(m.terminal, m1.terminal)
        np.testing.assert_array_equal(m.available, m1.available)
        np.testing.assert_array_equal(m.initial, m1.initial)
        assert m.space == SPACE and m.actions == tuple(ACTIONS)
    # canonical form: terminal and unavailable rows are empty with zero reward
    t = SPACE.index((2, "hi"))
    assert m1.successors(t, 0)[0].size == 0 and (m1.rewards[t] == 0).all()
    x0 = SPACE.index((0, "lo"))
    assert m1.successors(x0, 2)[0].size == 0 and m1.rewards[x0, 2] == 0
    # the merged duplicate successor
    j = SPACE.index((1, "lo"))
    idx, p = m1.successors(j, 2)
    assert dict(zip(idx.tolist(), p.tolist(), strict=True)) == {
        SPACE.index((0, "lo")): 0.5,
        SPACE.index((1, "hi")): 0.5,
    }
    assert m1.rewards[j, 2] == pytest.approx(0.5 * 2.0 + 0.25 * 1.0)
    # default initial: uniform over non-terminal states
    np.testing.assert_allclose(m1.initial, np.where(term, 0, 1 / 5))
    assert m1.n_states == 6 and m1.n_actions == 3


def test_reward_forms_in_from_arrays():
    P, _, _, _ = small_dense()
    state_r = np.arange(6.0)
    m = TabularMDP.from_arrays(P, state_r, 0.9)
    np.testing.assert_array_equal(m.rewards, np.repeat(state_r[:, None], 3, axis=1))
    R3 = np.random.default_rng(0).normal(size=(3, 6, 6))
    m3 = TabularMDP.from_arrays(P, R3, 0.9)
    np.testing.assert_allclose(m3.rewards, np.einsum("aij,aij->ia", P, R3))


def test_rows_of_terminal_states_are_ignored_whatever_they_hold():
    P, R, term, _ = small_dense()
    t = np.flatnonzero(term)[0]
    P[:, t, :] = np.nan
    R[t] = np.inf
    m = TabularMDP.from_arrays(P, R, 0.9, term)
    assert m.successors(t, 1)[0].size == 0 and np.isfinite(m.transitions.data).all()
    assert (m.rewards[t] == 0).all()


def test_caller_matrix_is_not_modified():
    P, R, term, _ = small_dense()
    mats = [sp.csr_matrix(P[a]) for a in range(3)]
    T = sp.vstack(mats).tocsr()[(np.arange(6)[:, None] + 6 * np.arange(3)[None, :]).ravel()]
    before = T.toarray().copy()
    TabularMDP(T, R, 0.9, terminal=term)
    np.testing.assert_array_equal(T.toarray(), before)


def test_to_smdp_is_the_weight_form():
    m = TabularMDP.from_step(
        SPACE, ACTIONS, small_step, 0.8, terminal=small_terminal, available=small_available
    )
    w = m.to_smdp()
    assert isinstance(w, SMDP) and w is m.to_smdp()
    assert w.indptr.dtype == np.int64 and w.indices.dtype == np.int32
    np.testing.assert_allclose(w.weight_matrix().toarray(), 0.8 * m.transitions.toarray())
    assert w.max_discount() == pytest.approx(0.8)
    np.testing.assert_array_equal(w.terminal_values, 0.0)


def test_replace_and_indices():
    m = TabularMDP.from_step(
        SPACE, ACTIONS, small_step, 0.9, terminal=small_terminal, available=small_available
    )
    m2 = m.replace(rewards=np.ones(6), gamma=0.5)
    assert m2.gamma == 0.5 and m2.rewards[0, 0] == 1.0 and m2.rewards[0, 2] == 0.0  # unavailable: zeroed
    assert m.gamma == 0.9
    with pytest.raises(ModelTypeError, match="unknown field"):
        m.replace(discount=0.5)
    assert m.action_index("jump") == 2 and m.action_index(1) == 1
    assert m.state_index((1, "hi")) == 3 and m.state_index(4) == 4 and m.state_index(SPACE.state(5)) == 5
    with pytest.raises(ModelError, match=r"unknown action 'fly'; actions: stay, right, jump"):
        m.action_index("fly")
    with pytest.raises(ModelError, match=r"action index 3 out of range \[0, 3\)"):
        m.action_index(3)
    with pytest.raises(ModelError, match=r"state index 6 out of range \[0, 6\)"):
        m.state_index(6)
    with pytest.raises(SpaceError, match="unknown value 'mid'"):
        m.state_index((0, "mid"))
    assert "TabularMDP(n_states=6" in repr(m)


# ---- persistence -----------------------------------------------------------------------------
def assert_same(a: TabularMDP, b: TabularMDP) -> None:
    assert (a.transitions != b.transitions).nnz == 0
    np.testing.assert_array_equal(a.rewards, b.rewards)
    np.testing.assert_array_equal(a.terminal, b.terminal)
    np.testing.assert_array_equal(a.initial, b.initial)
    np.testing.assert_array_equal(a.available, b.available)
    assert a.gamma == b.gamma and a.actions == b.actions and a.space == b.space


def test_pickle_round_trip():
    m = TabularMDP.from_step(
        SPACE, ACTIONS, small_step, 0.9, terminal=small_terminal, available=small_available
    )
    m.to_smdp()
    m2 = pickle.loads(pickle.dumps(m))
    assert_same(m, m2)
    np.testing.assert_array_equal(m2.to_smdp().weights, m.to_smdp().weights)


def test_npz_round_trip(tmp_path):
    from hmdp.domains import taxi

    m = taxi.make(size=5, slip=0.2, fickle=True).mdp
    path = tmp_path / "taxi.npz"
    m.save(path)
    assert_same(m, TabularMDP.load(path))
    m.save(tmp_path / "bare")  # numpy adds .npz
    assert_same(m, TabularMDP.load(tmp_path / "bare"))
    small = TabularMDP.from_step(
        SPACE, ACTIONS, small_step, 0.9, terminal=small_terminal, available=small_available
    )
    small.save(str(tmp_path / "small.npz"))
    assert_same(small, TabularMDP.load(str(tmp_path / "small.npz")))
    # no pickle inside: loading with allow_pickle=False works and the file holds plain arrays
    with np.load(path, allow_pickle=False) as z:
        assert set(z.files) >= {"header", "indptr", "indices", "data", "rewards", "terminal", "initial"}
    np.savez(tmp_path / "other.npz", header=np.array('{"format": "x"}'))
    with pytest.raises(ModelError, match=r"is not an hmdp\.TabularMDP file"):
        TabularMDP.load(tmp_path / "other.npz")


# ---- gymnasium toy text, entry by entry -------------------------------------------------------------
gym = pytest.importorskip("gymnasium")


def check_against_P(mdp: TabularMDP, env) -> None:
    u = env.unwrapped
    P = u.P
    S, A = len(P), len(P[0])
    assert (mdp.n_states, mdp.n_actions) == (S, A)
    entered_done = {s2 for s in range(S) for a in range(A) for (p, s2, _, d) in P[s][a] if d and p > 0}
    np.testing.assert_array_equal(np.flatnonzero(mdp.terminal), sorted(entered_done))
    for s in range(S):
        for a in range(A):
            idx, probs = mdp.successors(s, a)
            if mdp.terminal[s]:
                assert idx.size == 0 and mdp.rewards[s, a] == 0.0
                continue
            expect: dict[int, float] = {}
            for p, s2, _, _ in P[s][a]:
                if p > 0:
                    expect[int(s2)] = expect.get(int(s2), 0.0) + p
            got = dict(zip(idx.tolist(), probs.tolist(), strict=True))
            assert got == pytest.approx(expect, abs=1e-15), (s, a)
            assert mdp.rewards[s, a] == pytest.approx(sum(p * r for p, _, r, _ in P[s][a]), abs=1e-12)
    init = np.asarray(u.initial_state_distrib, dtype=float)
    np.testing.assert_allclose(mdp.initial, init / init.sum())


@pytest.mark.parametrize(
    ("env_id", "kwargs", "actions"),
    [
        ("Taxi-v4", {}, ("south", "north", "east", "west", "pickup", "dropoff")),
        ("Taxi-v4", {"is_rainy": True}, ("south", "north", "east", "west", "pickup", "dropoff")),
        ("FrozenLake-v1", {"is_slippery": True}, ("left", "down", "right", "up")),
        ("FrozenLake-v1", {"map_name": "8x8", "is_slippery": True}, ("left", "down", "right", "up")),
        ("CliffWalking-v1", {}, ("up", "right", "down", "left")),
    ],
)
def test_from_gymnasium_entry_by_entry(env_id, kwargs, actions):
    env = gym.make(env_id, **kwargs)
    mdp = TabularMDP.from_gymnasium(env, gamma=0.99)
    check_against_P(mdp, env)
    assert mdp.actions == actions and mdp.gamma == 0.99


def test_from_gymnasium_spaces():
    taxi = TabularMDP.from_gymnasium(gym.make("Taxi-v4"), 0.9)
    assert taxi.space.names == ("row", "col", "passenger", "destination")
    assert taxi.space.state(17).passenger == "taxi"
    lake = TabularMDP.from_gymnasium(gym.make("FrozenLake-v1"), 0.9)
    assert lake.space.names == ("row", "col") and lake.space.shape == (4, 4)
    # holes and the goal are terminal
    desc = gym.make("FrozenLake-v1").unwrapped.desc.ravel()
    np.testing.assert_array_equal(lake.terminal, np.isin(desc, [b"H", b"G"]))
    cliff = TabularMDP.from_gymnasium(gym.make("CliffWalking-v1"), 0.9)
    assert cliff.space.shape == (4, 12)


def test_from_gymnasium_gamma_one_needs_proper_termination():
    # CliffWalking terminates properly: gamma = 1 is fine
    assert TabularMDP.from_gymnasium(gym.make("CliffWalking-v1"), 1.0).gamma == 1.0


def test_from_gymnasium_refuses_envs_without_P():
    with pytest.raises(ModelTypeError, match="needs an environment with a transition table"):
        TabularMDP.from_gymnasium(gym.make("CartPole-v1"), 0.9)


# ---- bad input: every message ------------------------------------------------------------------------
def two_state(P=None, R=None, gamma=0.9, **kw):
    if P is None:
        P = np.array([[[0.5, 0.5], [0.0, 1.0]], [[1.0, 0.0], [1.0, 0.0]]])
    if R is None:
        R = np.zeros((2, 2))
    return TabularMDP.from_arrays(P, R, gamma, space=FactoredSpace([("x", ["a", "b"]), ("y", 1)]), **kw)


def test_non_stochastic_row():
    P = np.array([[[0.5, 0.4], [0.0, 1.0]], [[1.0, 0.0], [1.0, 0.0]]])
    with pytest.raises(
        ModelError,
        match=r"state 0 State\(x='a', y=0\), action 'a0': transition probabilities "
        r"sum to 0.9, expected 1 \(1 such state-action pairs\)",
    ):
        two_state(P)
    P = np.zeros((2, 2, 2))  # an available pair with no successor at all
    with pytest.raises(ModelError, match="sum to 0, expected 1"):
        two_state(P)


@pytest.mark.parametrize("bad", [-0.5, float("nan"), float("inf")])
def test_bad_probability(bad):
    P = np.array([[[0.5, 0.5], [0.0, 1.0]], [[1.0, 0.0], [1.0 - bad if bad == -0.5 else 0.0, bad]]])
    with pytest.raises(
        ModelError,
        match=rf"state 1 State\(x='b', y=0\), action 'a1': transition probability "
        rf"to state 1 is {bad!r}",
    ):
        two_state(P)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_bad_reward(bad):
    R = np.zeros((2, 2))
    R[1, 0] = bad
    with pytest.raises(ModelError, match=rf"state 1 State\(x='b', y=0\), action 'a0': reward is {bad!r}"):
        two_state(R=R)


def test_bad_reward_in_from_table_and_from_step():
    with pytest.raises(
        ModelError, match=r"from_table: reward of state 0 State\(x=0, y='lo'\), action 'stay' is nan"
    ):
        TabularMDP.from_table(
            SPACE,
            ACTIONS,
            state=[0],
            action=[0],
            next_state=[0],
            probability=[1.0],
            reward=[float("nan")],
            gamma=0.9,
        )

    def step(s, a):
        yield 1.0, s, float("inf")

    with pytest.raises(ModelError, match=r"state 0 State\(x=0, y='lo'\), action 'stay': reward is inf"):
        TabularMDP.from_step(SPACE, ACTIONS, step, 0.9)


@pytest.mark.parametrize("gamma", [-0.1, 1.5, float("nan")])
def test_gamma_outside_unit_interval(gamma):
    with pytest.raises(ModelError, match=r"gamma must lie in \[0, 1\) \(1 only with proper termination\)"):
        two_state(gamma=gamma)


def test_gamma_type():
    with pytest.raises(ModelTypeError, match="gamma must be a number; got str"):
        two_state(gamma="0.9")
    with pytest.raises(ModelTypeError, match="gamma must be a number; got bool"):
        two_state(gamma=True)


def test_gamma_one_needs_proper_termination():
    with pytest.raises(
        ModelError, match=r"gamma = 1 needs terminal states \(proper termination\); this MDP has none"
    ):
        two_state(gamma=1.0)
    # state 'b' loops on itself under every action and cannot reach the terminal state 'a'
    P = np.array([[[1.0, 0.0], [0.0, 1.0]], [[1.0, 0.0], [0.0, 1.0]]])
    with pytest.raises(
        ModelError,
        match=r"gamma = 1 needs proper termination, but state 1 State\(x='b', y=0\) "
        r"cannot reach a terminal state under any policy \(1 such states\)",
    ):
        two_state(P, gamma=1.0, terminal=np.array([True, False]))
    # one action reaching the terminal state is enough
    P[1, 1] = [1.0, 0.0]
    assert two_state(P, gamma=1.0, terminal=np.array([True, False])).gamma == 1.0


def test_state_with_no_available_action():
    with pytest.raises(
        ModelError, match=r"state 1 State\(x='b', y=0\) is not terminal and has no available action"
    ):
        two_state(available=np.array([[True, True], [False, False]]))
    # terminal states need no action
    m = two_state(available=np.array([[True, True], [False, False]]), terminal=np.array([False, True]))
    assert m.terminal[1]


def test_single_variable_messages_name_the_state_index():
    P = np.array([[[0.5, 0.4], [0.0, 1.0]]])
    with pytest.raises(ModelError, match=r"^state 0, action 'a0': transition probabilities sum to 0.9"):
        TabularMDP.from_arrays(P, np.zeros(2), 0.9)


def test_shape_and_kind_errors():
    P, R, term, avail = small_dense()
    with pytest.raises(ModelError, match=r"dense P must have shape \(A, S, S\); got \(3, 6\)"):
        TabularMDP.from_arrays(P[:, 0], R, 0.9)
    with pytest.raises(ModelError, match=r"P\[1\] has shape \(5, 5\); expected \(6, 6\)"):
        TabularMDP.from_arrays([P[0], P[1][:5, :5]], R, 0.9)
    with pytest.raises(ModelError, match="P is empty"):
        TabularMDP.from_arrays([], R, 0.9)
    with pytest.raises(ModelTypeError, match="P must be an array"):
        TabularMDP.from_arrays("P", R, 0.9)
    with pytest.raises(ModelError, match=r"R must have shape \(S, A\) = \(6, 3\); got \(6, 2\)"):
        TabularMDP.from_arrays(P, R[:, :2], 0.9)
    with pytest.raises(ModelError, match=r"state reward R must have shape \(S,\) = \(6,\); got \(5,\)"):
        TabularMDP.from_arrays(P, R[:5, 0], 0.9)
    with pytest.raises(ModelError, match=r"terminal must have shape \(6,\); got \(5,\)"):
        TabularMDP.from_arrays(P, R, 0.9, term[:5])
    with pytest.raises(ModelTypeError, match="terminal must be a boolean mask; got dtype float64"):
        TabularMDP.from_arrays(P, R, 0.9, term * 0.5)
    with pytest.raises(ModelError, match=r"available must have shape \(6, 3\)"):
        TabularMDP.from_arrays(P, R, 0.9, available=avail[:, :2])
    with pytest.raises(ModelError, match="2 action names given for 3 actions"):
        TabularMDP.from_arrays(P, R, 0.9, actions=["a", "b"])
    with pytest.raises(ModelError, match="action names must be distinct strings"):
        TabularMDP.from_arrays(P, R, 0.9, actions=["a", "a", "b"])
    with pytest.raises(ModelError, match="space has 4 states but rewards have 6 rows"):
        TabularMDP.from_arrays(P, R, 0.9, space=FactoredSpace([("z", 4)]))
    with pytest.raises(
        ModelError, match=r"transitions must have shape \(S\*A, S\) = \(18, 6\); got \(6, 6\)"
    ):
        TabularMDP(sp.csr_matrix(P[0]), R, 0.9)
    with pytest.raises(ModelError, match=r"rewards must have shape \(S, A\); got shape \(6,\)"):
        TabularMDP(sp.csr_matrix((18, 6)), R[:, 0], 0.9)


def test_initial_errors():
    with pytest.raises(ModelError, match=r"initial distribution sums to 0.5, expected 1"):
        two_state(initial=np.array([0.25, 0.25]))
    with pytest.raises(ModelError, match=r"initial probability of state 1 State\(x='b', y=0\) is -0.5"):
        two_state(initial=np.array([1.5, -0.5]))
    with pytest.raises(ModelError, match=r"initial must have shape \(S,\) = \(2,\); got \(3,\)"):
        two_state(initial=np.ones(3) / 3)
    with pytest.raises(ModelError, match="every state is terminal"):
        two_state(terminal=np.array([True, True]))
    np.testing.assert_array_equal(two_state(initial=1).initial, [0.0, 1.0])
    np.testing.assert_array_equal(two_state(initial=("b", 0)).initial, [0.0, 1.0])


def test_from_table_errors():
    kw = dict(
        state=[0, 0], action=[0, 0], next_state=[1, 0], probability=[0.5, 0.5], reward=[0.0, 0.0], gamma=0.9
    )
    with pytest.raises(ModelError, match=r"from_table: next_state\[1\] = 6 out of range \[0, 6\)"):
        TabularMDP.from_table(SPACE, ACTIONS, **{**kw, "next_state": [1, 6]})
    with pytest.raises(ModelError, match=r"from_table: action\[0\] = 3 out of range \[0, 3\)"):
        TabularMDP.from_table(SPACE, ACTIONS, **{**kw, "action": [3, 0]})
    with pytest.raises(ModelError, match=r"from_table: state\[1\] = -1 out of range"):
        TabularMDP.from_table(SPACE, ACTIONS, **{**kw, "state": [0, -1]})
    with pytest.raises(ModelError, match="from_table: probability has 1 entries, state has 2"):
        TabularMDP.from_table(SPACE, ACTIONS, **{**kw, "probability": [1.0]})
    # the rows not given are empty: not stochastic
    with pytest.raises(
        ModelError,
        match=r"state 0 State\(x=0, y='lo'\), action 'right': transition "
        r"probabilities sum to 0",
    ):
        TabularMDP.from_table(SPACE, ACTIONS, **kw)


def test_from_step_errors():
    def bad_item(s, a):
        yield 1.0, s

    with pytest.raises(
        ModelTypeError,
        match=r"step\(State\(x=0, y='lo'\), 'stay'\) must yield "
        r"\(probability, next_state, reward\); got \(1.0, State",
    ):
        TabularMDP.from_step(SPACE, ACTIONS, bad_item, 0.9)

    def out_of_range(s, a):
        yield 1.0, 99, 0.0

    with pytest.raises(ModelError, match=r"next state index 99 out of range \[0, 6\)"):
        TabularMDP.from_step(SPACE, ACTIONS, out_of_range, 0.9)

    def unknown_value(s, a):
        yield 1.0, (0, "mid"), 0.0

    with pytest.raises(SpaceError, match=r"variable 'y': unknown value 'mid'; known: 'lo', 'hi'"):
        TabularMDP.from_step(SPACE, ACTIONS, unknown_value, 0.9)
    with pytest.raises(
        ModelTypeError, match=r"terminal\(State\(x=0, y='lo'\)\) must return a bool; got 'no'"
    ):
        TabularMDP.from_step(SPACE, ACTIONS, small_step, 0.9, terminal=lambda s: "no")
    with pytest.raises(ModelTypeError, match="space must be a FactoredSpace"):
        TabularMDP.from_step(6, ACTIONS, small_step, 0.9)


# ---- random models: the paths agree ----------------------------------------------------------------
@st.composite
def random_models(draw):
    S = draw(st.integers(1, 7))
    A = draw(st.integers(1, 3))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    P = rng.random((A, S, S)) * (rng.random((A, S, S)) < 0.5)
    P[:, np.arange(S), rng.integers(0, S, S)] += 0.1  # every row has some mass
    P /= P.sum(axis=2, keepdims=True)
    R = rng.normal(size=(S, A))
    term = rng.random(S) < 0.3
    if term.all():
        term[0] = False
    return P, R, term


@settings(max_examples=40, deadline=None)
@given(random_models())
def test_random_from_arrays_equals_from_table(case):
    P, R, term = case
    A, S, _ = P.shape
    m1 = TabularMDP.from_arrays(P, R, 0.9, term)
    a, s, s2 = np.nonzero(P)
    m2 = TabularMDP.from_table(
        FactoredSpace([("state", S)]),
        [f"a{i}" for i in range(A)],
        state=s,
        action=a,
        next_state=s2,
        probability=P[a, s, s2],
        reward=R[s, a],
        gamma=0.9,
        terminal=term,
    )
    np.testing.assert_allclose(m1.transitions.toarray(), m2.transitions.toarray(), atol=1e-15)
    np.testing.assert_allclose(m1.rewards, m2.rewards, atol=1e-12)
    dense = m1.transitions.toarray().reshape(S, A, S)
    np.testing.assert_allclose(dense[~term], P.transpose(1, 0, 2)[~term], atol=1e-15)
    assert (dense[term] == 0).all()
