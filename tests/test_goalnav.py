"""hmdp.domains.goalnav against an independent from_step model; views, rewards and features."""

from __future__ import annotations

import numpy as np
import pytest

from hmdp import ModelError, SpaceError, TabularMDP
from hmdp.domains import Domain, goalnav, taxi

MAP5 = [
    "+---------+",
    "|R: | : :G|",
    "| : | : : |",
    "| : : : : |",
    "| | : | : |",
    "|Y| : |B: |",
    "+---------+",
]


def ref_goalnav(desc: list[str], slip: float, gamma: float) -> TabularMDP:
    """From the ASCII map alone, as gymnasium reads its own: walls are '|' between cells."""
    n = len(desc) - 2
    locs = {}
    for r in range(n):
        for c in range(n):
            ch = desc[1 + r][2 * c + 1]
            if ch.strip():
                locs[ch] = (r, c)
    space = goalnav.space(n, 4)

    def go(r, c, m):
        if m == "south":
            return (r + 1, c) if r < n - 1 else (r, c)
        if m == "north":
            return (r - 1, c) if r > 0 else (r, c)
        if m == "east":
            return (r, c + 1) if desc[1 + r][2 * c + 2] == ":" else (r, c)
        return (r, c - 1) if desc[1 + r][2 * c] == ":" else (r, c)

    side = {
        "south": ("east", "west"),
        "north": ("east", "west"),
        "east": ("north", "south"),
        "west": ("north", "south"),
    }

    def step(s, a):
        goal = locs[s.destination]
        intended = go(s.row, s.col, a)
        if intended == (s.row, s.col):
            outs = [(1.0, intended)]
        else:
            outs = [(1 - slip, intended)] + [(slip / 2, go(s.row, s.col, m)) for m in side[a]]
        for p, cell in outs:
            yield p, (*cell, s.destination), 5.0 if cell == goal else 0.0

    return TabularMDP.from_step(
        space, list(goalnav.ACTIONS), step, gamma, terminal=lambda s: (s.row, s.col) == locs[s.destination]
    )


@pytest.mark.parametrize(("n", "slip"), [(5, 0.2), (5, 0.0), (5, 0.5), (8, 0.2)])
def test_equals_independent_from_step(n, slip):
    desc = MAP5 if n == 5 else taxi.render_map(n, 4)
    ref = ref_goalnav(desc, slip, 0.9)
    ours = goalnav.make(gamma=0.9, size=n, slip=slip).mdp
    assert ours.space == ref.space and ours.actions == ref.actions == ("south", "north", "east", "west")
    np.testing.assert_array_equal(ours.terminal, ref.terminal)
    np.testing.assert_allclose(ours.transitions.toarray(), ref.transitions.toarray(), atol=1e-15)
    np.testing.assert_allclose(ours.rewards, ref.rewards, atol=1e-14)
    np.testing.assert_allclose(ours.initial, ref.initial, atol=1e-15)


def test_paper_setting_numbers():
    d = goalnav.make()
    m = d.mdp
    assert isinstance(d, Domain) and d.name == "goalnav"
    assert m.n_states == 100 and m.n_actions == 4 and m.gamma == 0.95
    assert d.landmarks == {"R": (0, 0), "G": (0, 4), "Y": (4, 0), "B": (4, 3)}
    assert int(m.terminal.sum()) == 4
    # from (1, 0) heading for R: north succeeds w.p. 0.8 (+5 on arrival); slips east (open) or west (edge)
    s = m.space.index((1, 0, "R"))
    idx, p = m.successors(s, m.action_index("north"))
    got = {m.space.state(i)[:2]: q for i, q in zip(idx.tolist(), p.tolist(), strict=True)}
    assert got == pytest.approx({(0, 0): 0.8, (1, 1): 0.1, (1, 0): 0.1})
    assert m.rewards[s, m.action_index("north")] == pytest.approx(4.0)
    # blocked intended direction (west into the grid edge): stays put w.p. 1, no lateral drift
    idx, p = m.successors(s, m.action_index("west"))
    assert idx.tolist() == [s] and p.tolist() == [1.0]
    np.testing.assert_array_equal(d.state_reward, np.where(m.terminal, 5.0, 0.0))
    assert d.features.shape == (100, 25) and (d.features.sum(axis=1) == 1).all()
    assert d.feature_names[:3] == ("r0c0", "r0c1", "r0c2")
    codes = m.space.decode()
    np.testing.assert_array_equal(d.features.argmax(axis=1), codes[:, 0] * 5 + codes[:, 1])


def test_views_are_the_blocks_of_the_flat_model():
    flat = goalnav.make(gamma=0.9).mdp
    T = flat.transitions.toarray().reshape(5, 5, 4, 4, 5, 5, 4)  # row, col, dest, action, row', col', dest'
    R = flat.rewards.reshape(5, 5, 4, 4)
    views = goalnav.views(gamma=0.9)
    assert list(views) == ["R", "G", "Y", "B"]
    rewards = goalnav.destination_rewards()
    for j, (name, v) in enumerate(views.items()):
        m = v.mdp
        assert m.n_states == 25 and m.space.names == ("row", "col") and v.landmarks == {name: d_loc(name)}
        np.testing.assert_allclose(m.transitions.toarray().reshape(5, 5, 4, 5, 5), T[:, :, j, :, :, :, j])
        np.testing.assert_allclose(m.rewards.reshape(5, 5, 4), R[:, :, j])
        np.testing.assert_array_equal(m.terminal, flat.terminal.reshape(5, 5, 4)[:, :, j].ravel())
        np.testing.assert_array_equal(v.state_reward, rewards[name])
        assert rewards[name].sum() == 5.0 and rewards[name][d_loc(name)[0] * 5 + d_loc(name)[1]] == 5.0
        np.testing.assert_array_equal(v.features, np.eye(25))
        np.testing.assert_allclose(m.initial, np.where(m.terminal, 0.0, 1 / 24))
    # the destination never changes
    moved = T.sum(axis=(4, 5))  # [row, col, dest, action, dest']
    live = ~flat.terminal.reshape(5, 5, 4)
    expect = np.eye(4)[np.nonzero(live)[2]][:, None, :]  # [live, 1, dest']
    np.testing.assert_allclose(moved[live], np.broadcast_to(expect, moved[live].shape), atol=1e-15)


def d_loc(name):
    return taxi.landmarks(5, 4)[name]


def test_flat_values_relate_to_the_state_reward_convention():
    """V_flat (reward on arrival, terminal value 0) = V_state / gamma off the goals (DESIGN.md convention)."""
    g = 0.9
    d = goalnav.make(gamma=g)
    m, r = d.mdp, d.state_reward
    S, A = m.n_states, m.n_actions
    P = m.transitions.toarray().reshape(S, A, S)
    v_flat = np.zeros(S)
    v_state = np.where(m.terminal, r, 0.0)
    for _ in range(3000):
        v_flat = np.where(m.terminal, 0.0, (m.rewards + g * P @ v_flat).max(axis=1))
        v_state = np.where(m.terminal, r, (r[:, None] + g * P @ v_state).max(axis=1))
    live = ~m.terminal
    np.testing.assert_allclose(v_flat[live], v_state[live] / g, rtol=1e-10)
    assert (v_flat[live] > 0).all() and (v_flat[live] < 5).all()


def test_bad_arguments():
    with pytest.raises(SpaceError, match=r"unknown destination 'X'; destinations: R, G, Y, B"):
        goalnav.view("X")
    with pytest.raises(ModelError, match=r"size must be >= 5; got 3"):
        goalnav.make(size=3)
    with pytest.raises(ModelError, match=r"slip must be a probability in \[0, 1\]; got 2.0"):
        goalnav.make(slip=2.0)
    with pytest.raises(ModelError, match=r"gamma must lie in \[0, 1\)"):
        goalnav.make(gamma=-1)
