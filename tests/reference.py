"""Dense numpy reference implementations of the flat solvers (small models only).

Written independently of :mod:`hmdp.solvers`: dense arrays, plain loops or
``numpy.linalg.solve``, no shared code beyond reading the model's weight form.
"""

from __future__ import annotations

import numpy as np
from scipy.special import logsumexp

from hmdp import SMDP, TabularMDP

__all__ = [
    "Dense",
    "dense",
    "fh_occupancy",
    "fh_soft_values",
    "occupancy",
    "optimal_values",
    "policy_values",
    "soft_values",
]


class Dense:
    """A model as dense arrays: W [S, A, S], R [S, A], terminal [S], tv [S], available [S, A]."""

    def __init__(self, model: TabularMDP | SMDP) -> None:
        smdp = model.to_smdp() if isinstance(model, TabularMDP) else model
        S, A = smdp.rewards.shape
        W = smdp.weight_matrix().toarray().reshape(S, A, S)
        self.terminal = smdp.terminal.copy()
        self.available = smdp.available.copy()
        keep = self.available & ~self.terminal[:, None]
        self.W = np.where(keep[:, :, None], W, 0.0)
        self.R = np.where(keep, smdp.rewards, 0.0)
        self.tv = np.where(self.terminal, smdp.terminal_values, 0.0)
        self.S, self.A = S, A

    def q(self, v: np.ndarray, R: np.ndarray | None = None) -> np.ndarray:
        """One-step look-ahead (S, A), -inf where unavailable, tv at terminal states."""
        R = self.R if R is None else R
        q = R + self.W @ v
        q = np.where(self.available, q, -np.inf)
        q[self.terminal] = self.tv[self.terminal, None]
        return q

    def policy_matrix(self, probs: np.ndarray) -> np.ndarray:
        """P_pi (S, S) with empty terminal rows."""
        P = np.einsum("sa,sat->st", probs, self.W)
        P[self.terminal] = 0.0
        return P


def dense(model: TabularMDP | SMDP) -> Dense:
    """Dense arrays of a model."""
    return Dense(model)


def _probs(d: Dense, policy: np.ndarray) -> np.ndarray:
    policy = np.asarray(policy)
    if policy.ndim == 1:
        p = np.zeros((d.S, d.A))
        p[np.arange(d.S), policy] = 1.0
        return p
    return np.asarray(policy, dtype=float)


def policy_values(model: TabularMDP | SMDP, policy: np.ndarray) -> np.ndarray:
    """Exact v_pi by a dense solve of (I - P_pi) v = r_pi (terminal states at their value)."""
    d = dense(model)
    p = _probs(d, policy)
    P = d.policy_matrix(p)
    r = (p * d.R).sum(axis=1)
    r[d.terminal] = d.tv[d.terminal]
    return np.linalg.solve(np.eye(d.S) - P, r)


def optimal_values(model: TabularMDP | SMDP, iters: int = 200_000) -> np.ndarray:
    """V* by dense value iteration to a fixed point, polished by exact evaluation of its greedy policy."""
    d = dense(model)
    v = np.where(d.terminal, d.tv, 0.0)
    for _ in range(iters):
        new = d.q(v).max(axis=1)
        if np.max(np.abs(new - v)) < 1e-13 * (1 + np.abs(v).max()):
            v = new
            break
        v = new
    pol = np.argmax(d.q(v), axis=1)
    exact = policy_values(model, pol)
    # exact evaluation of the greedy policy is V* when that policy is optimal (checked by the caller)
    return exact if np.max(np.abs(exact - v)) < 1e-6 * (1 + np.abs(v).max()) else v


def soft_values(
    model: TabularMDP | SMDP, R: np.ndarray, tv: np.ndarray, temperature: float = 1.0, iters: int = 200_000
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Soft fixed point by dense iteration: (V [S], Q [S, A], pi [S, A]); R (S, A), tv (S,)."""
    d = dense(model)
    R = np.where(d.available & ~d.terminal[:, None], R, 0.0)
    v = np.where(d.terminal, tv, 0.0)

    def backup(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q = np.where(d.available, R + d.W @ v, -np.inf)
        new = temperature * logsumexp(q / temperature, axis=1)
        new[d.terminal] = tv[d.terminal]
        return q, new

    for _ in range(iters):
        q, new = backup(v)
        if np.max(np.abs(new - v)) < 1e-14 * (1 + np.abs(v).max()):
            v = new
            break
        v = new
    q, _ = backup(v)
    pi = np.where(d.available, np.exp((q - v[:, None]) / temperature), 0.0)
    return v, q, pi


def fh_soft_values(
    model: TabularMDP | SMDP, r_state: np.ndarray, horizon: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Finite-horizon soft recursion of imitation's ``mce_partition_fh`` (no terminal states).

    V [H, S], Q [H, S, A], pi [H, S, A] with Q[H-1] = r and Q[t] = r + W V[t+1].
    """
    d = dense(model)
    H, S, A = horizon, d.S, d.A
    V = np.full((H, S), -np.inf)
    Q = np.zeros((H, S, A))
    Q[H - 1] = r_state[:, None]
    V[H - 1] = logsumexp(Q[H - 1], axis=1)
    for t in reversed(range(H - 1)):
        Q[t] = r_state[:, None] + np.einsum("sak,k->sa", d.W, V[t + 1])
        V[t] = logsumexp(Q[t], axis=1)
    return V, Q, np.exp(Q - V[:, :, None])


def occupancy(model: TabularMDP | SMDP, policy: np.ndarray, start: np.ndarray) -> np.ndarray:
    """mu = start (I - P_pi)^{-1} by a dense solve."""
    d = dense(model)
    P = d.policy_matrix(_probs(d, policy))
    return np.linalg.solve((np.eye(d.S) - P).T, start)


def fh_occupancy(model: TabularMDP | SMDP, pi: np.ndarray, start: np.ndarray) -> np.ndarray:
    """imitation's ``mce_occupancy_measures`` in weight form: D [H+1, S], D[t+1] = D[t] P_{pi_t}."""
    d = dense(model)
    H = pi.shape[0]
    D = np.zeros((H + 1, d.S))
    D[0] = start
    for t in range(H):
        for a in range(d.A):
            D[t + 1] += (D[t] * pi[t, :, a] * ~d.terminal) @ d.W[:, a, :]
    return D
