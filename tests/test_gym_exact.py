"""Gymnasium-exact conversion: values equal value iteration on ``env.unwrapped.P`` at every state.

The reference is a dense value iteration written here from ``P`` alone (done per
transition: ``V(s) = max_a sum p (r + gamma (1 - done) V(s'))``), independent of hmdp.
"""

from __future__ import annotations

import numpy as np
import pytest

from hmdp.domains import taxi
from hmdp.envs import EPISODE, from_gymnasium, gymnasium_states
from hmdp.solvers import value_iteration

gym = pytest.importorskip("gymnasium")

GAMMA = 0.95


def p_value_iteration(P: dict, gamma: float, tol: float = 1e-12) -> np.ndarray:
    """Dense value iteration on a gymnasium transition table, done per transition."""
    S, A = len(P), len(P[0])
    n = sum(len(P[s][a]) for s in range(S) for a in range(A))
    row, nxt, p, r, cont = (
        np.zeros(n, dtype=int),
        np.zeros(n, dtype=int),
        np.zeros(n),
        np.zeros(n),
        np.zeros(n),
    )
    k = 0
    for s in range(S):
        for a in range(A):
            for prob, s2, rew, done in P[s][a]:
                row[k], nxt[k], p[k], r[k], cont[k] = s * A + a, s2, prob, rew, 0.0 if done else 1.0
                k += 1
    V = np.zeros(S)
    for _ in range(100_000):
        q = np.bincount(row, weights=p * (r + gamma * cont * V[nxt]), minlength=S * A).reshape(S, A)
        V2 = q.max(axis=1)
        if np.max(np.abs(V2 - V)) < tol:
            return V2
        V = V2
    raise AssertionError("reference value iteration did not converge")


ENVS = [
    ("Taxi-v4", {}),
    ("Taxi-v4", {"is_rainy": True}),
    ("FrozenLake-v1", {}),
    ("FrozenLake-v1", {"is_slippery": False}),
    ("CliffWalking-v1", {}),
]


@pytest.mark.parametrize(("env_id", "kwargs"), ENVS)
def test_from_gymnasium_equals_value_iteration_on_P_at_every_state(env_id, kwargs):
    env = gym.make(env_id, **kwargs)
    P = env.unwrapped.P
    ref = p_value_iteration(P, GAMMA)
    mdp = from_gymnasium(env, GAMMA)
    n = gymnasium_states(mdp)
    assert n == len(P)
    ours = value_iteration(mdp, tol=1e-11).values[:n]
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-9)


def test_ended_copies_only_where_needed():
    lake = from_gymnasium(gym.make("FrozenLake-v1"), GAMMA)
    assert lake.n_states == 16  # holes and goal are worth 0 in P: terminal as they stand
    np.testing.assert_array_equal(np.flatnonzero(lake.terminal), [5, 7, 11, 12, 15])
    cab = from_gymnasium(gym.make("Taxi-v4"), GAMMA)
    assert cab.n_states == 1000 and cab.space.names[0] == EPISODE
    assert cab.space.names[1:] == ("row", "col", "passenger", "destination")
    assert not cab.terminal[:500].any() and cab.terminal[500:].all()
    # gymnasium's own index order on the first 500 states, and its start distribution
    u = gym.make("Taxi-v4").unwrapped
    for s in (0, 17, 85, 499):
        st = cab.space.state(s)
        assert (st.row, st.col) == tuple(u.decode(s))[:2]
    np.testing.assert_array_equal(cab.initial[:500], u.initial_state_distrib)
    assert cab.initial[500:].sum() == 0


@pytest.mark.parametrize("rainy", [False, True])
def test_our_taxi_equals_gymnasium_on_every_state_an_episode_visits(rainy):
    """Our Taxi keeps 500 states; it equals P's values wherever the passenger is not at its destination.

    The other 100 states (passenger waiting at its destination) occur in no episode: the
    delivery ends it. Our model makes the 4 delivered states terminal (value 0, as
    gymnasium's ``terminated``), where P values them at -1 + 20 gamma (pick up and deliver
    again); the 96 others reach those 4 by moves, so their values differ too. The exact
    models with the ended copies are :func:`hmdp.envs.from_gymnasium` and
    ``taxi.make_mdp(ended_copies=True)`` (tested below).
    """
    P = gym.make("Taxi-v4", is_rainy=rainy).unwrapped.P
    ref = p_value_iteration(P, GAMMA)
    mdp = taxi.make(slip=0.2 if rainy else 0.0, gamma=GAMMA).mdp
    ours = value_iteration(mdp, tol=1e-11).values
    codes = mdp.space.decode()
    visited = codes[:, 2] != codes[:, 3]
    assert visited.sum() == 400
    np.testing.assert_allclose(ours[visited], ref[visited], rtol=0, atol=1e-9)
    delivered = np.flatnonzero(mdp.terminal)
    np.testing.assert_array_equal(delivered, [0, 85, 410, 475])
    np.testing.assert_allclose(ref[delivered], -1 + 20 * GAMMA, atol=1e-9)
    assert np.all(ours[delivered] == 0)


@pytest.mark.parametrize("rainy", [False, True])
def test_our_taxi_with_ended_copies_equals_gymnasium_at_every_state(rainy):
    """``make_mdp(ended_copies=True)``: the delivered states live, deliveries enter terminal copies."""
    P = gym.make("Taxi-v4", is_rainy=rainy).unwrapped.P
    ref = p_value_iteration(P, GAMMA)
    mdp = taxi.make_mdp(slip=0.2 if rainy else 0.0, gamma=GAMMA, ended_copies=True)
    assert mdp.n_states == 1000 and gymnasium_states(mdp) == 500
    assert not mdp.terminal[:500].any() and mdp.terminal[500:].all()
    ours = value_iteration(mdp, tol=1e-11).values[:500]
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-9)
    # the same model as the conversion of gymnasium's own table, entry for entry
    conv = from_gymnasium(gym.make("Taxi-v4", is_rainy=rainy), GAMMA)
    np.testing.assert_allclose(mdp.transitions.toarray(), conv.transitions.toarray(), rtol=0, atol=1e-15)
    np.testing.assert_allclose(mdp.rewards, conv.rewards, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(mdp.terminal, conv.terminal)
    np.testing.assert_allclose(mdp.initial, conv.initial, atol=1e-15)
    assert mdp.space.names == conv.space.names


def test_ended_copies_needs_a_bool_and_counts_its_memory():
    with pytest.raises(TypeError, match="ended_copies must be a bool"):
        taxi.make_mdp(ended_copies=1)
    plain = taxi.memory_estimate(50, 16, model_only=True)
    assert taxi.memory_estimate(50, 16, model_only=True, ended_copies=True) > plain
