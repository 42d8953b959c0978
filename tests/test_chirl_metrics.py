"""chirl.metrics: EVD against dense numpy, NLL, MHD against a brute-force reference."""

from __future__ import annotations

import math

import numpy as np
import pytest

from chirl.metrics import evd, mhd, random_policy
from tests.test_chirl_maxent import random_mdp


def brute_mhd(a, b):
    def d(x, y):
        return sum(min(math.dist(p, q) for q in y) for p in x) / len(x)

    return max(d(a, b), d(b, a))


@pytest.mark.parametrize("seed", range(5))
def test_mhd_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(int(rng.integers(1, 9)), 2))
    b = rng.normal(size=(int(rng.integers(1, 9)), 2))
    assert mhd(a, b) == pytest.approx(brute_mhd(a.tolist(), b.tolist()), rel=1e-12)
    assert mhd(a, b) == pytest.approx(mhd(b, a))
    assert mhd(a, a) == 0.0
    A = [rng.normal(size=(4, 2)) for _ in range(3)]
    B = [rng.normal(size=(5, 2)) for _ in range(3)]
    paired = np.mean([brute_mhd(x.tolist(), y.tolist()) for x, y in zip(A, B, strict=True)])
    assert mhd(A, B) == pytest.approx(paired, rel=1e-12)
    pooled = brute_mhd(np.concatenate(A).tolist(), np.concatenate(B).tolist())
    assert mhd(A, B, paired=False) == pytest.approx(pooled, rel=1e-12)
    assert mhd(A[:2], B, paired=False) == pytest.approx(
        brute_mhd(np.concatenate(A[:2]).tolist(), np.concatenate(B).tolist()), rel=1e-12
    )


def test_mhd_errors():
    with pytest.raises(ValueError, match="equal size"):
        mhd([np.zeros((2, 2))], [np.zeros((2, 2))] * 2, paired=True)
    with pytest.raises(ValueError, match="non-empty"):
        mhd(np.zeros((0, 2)), np.zeros((1, 2)))
    with pytest.raises(ValueError, match="two trajectories or two sets"):
        mhd([np.zeros((2, 2))], np.zeros((2, 2)))


def dense_values(mdp, r_state, policy_probs):
    S, A = mdp.n_states, mdp.n_actions
    P = np.stack([mdp.transitions[np.arange(S) * A + a].toarray() for a in range(A)], axis=1)  # (S, A, S)
    Ppi = np.einsum("sa,sat->st", policy_probs, P) * mdp.gamma
    Ppi[mdp.terminal] = 0.0
    return np.linalg.solve(np.eye(S) - Ppi, r_state)


def dense_optimal(mdp, r_state):
    S, A = mdp.n_states, mdp.n_actions
    P = np.stack([mdp.transitions[np.arange(S) * A + a].toarray() for a in range(A)], axis=1)
    V = np.zeros(S)
    for _ in range(3000):
        V = np.where(mdp.terminal, r_state, r_state + mdp.gamma * (P @ V).max(axis=1))
    return V


def test_evd_against_dense_reference():
    rng = np.random.default_rng(0)
    mdp = random_mdp(rng, S=10, A=3)
    r = rng.normal(size=10)
    learned = rng.normal(size=10)
    e = evd(mdp, r, learned_reward=learned)
    S, A = mdp.n_states, mdp.n_actions
    v_star = dense_optimal(mdp, r)
    P = np.stack([mdp.transitions[np.arange(S) * A + a].toarray() for a in range(A)], axis=1)
    V_l = dense_optimal(mdp, learned)
    greedy = np.argmax(learned[:, None] + mdp.gamma * P @ V_l, axis=1)
    onehot = np.eye(A)[greedy]
    v_pi = dense_values(mdp, r, onehot)
    v_rand = dense_values(mdp, r, np.full((S, A), 1 / A))
    nu0 = mdp.initial
    assert e.raw == pytest.approx(nu0 @ (v_star - v_pi), abs=1e-8)
    assert e.random == pytest.approx(nu0 @ (v_star - v_rand), abs=1e-8)
    assert e.normalized == pytest.approx(e.raw / np.abs(r).sum())
    assert e.fraction == pytest.approx(e.raw / e.random)
    # the optimal policy has EVD 0, the random policy fraction 1; values= gives the same numbers
    assert evd(mdp, r, learned_reward=r).raw == pytest.approx(0.0, abs=1e-8)
    assert evd(mdp, r, policy=random_policy(mdp)).fraction == pytest.approx(1.0)
    assert evd(mdp, r, values=v_pi).raw == pytest.approx(e.raw, abs=1e-8)
    # a state-action reward: normalised by sum |R*(s, a)| over available non-terminal pairs
    rsa = np.tile(r[:, None], (1, A))
    e2 = evd(mdp, rsa, policy=onehot)
    pairs = np.asarray(mdp.available) & ~np.asarray(mdp.terminal)[:, None]
    assert e2.normalized == pytest.approx(e2.raw / np.abs(rsa[pairs]).sum())
    assert e2.fraction >= 0
    assert math.isnan(evd(mdp, np.zeros((S, A)), policy=onehot).normalized)  # |R*|_1 = 0
    with pytest.raises(ValueError, match="exactly one"):
        evd(mdp, r)
