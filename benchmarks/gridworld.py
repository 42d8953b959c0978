"""The slippery n x n gridworld shared by ``benchmarks/irl.py`` and its imitation side.

NumPy only, so that both virtual environments (ours and imitation's) can import it; the
benchmark still passes every array to the imitation side through one ``.npz`` file, so the
two sides see bit-identical grids, rewards, demonstrations and initial weights.

Model
-----
States are cells ``s = row * n + col``; four actions in the order north, south, east, west.
A move goes in the intended direction with probability ``1 - slip`` and to each of the two
perpendicular directions with probability ``slip / 2``; a move into the outer wall stays put.
The true reward is a state reward ``R*(s)``: ``+1`` at the goal (bottom-right corner), ``-1`` on
"lava" cells (a seeded fraction of the others, never the goal or the corner (0, 0)), ``0``
elsewhere. Episodes start uniformly at random over all cells and last ``horizon`` decisions
(``horizon = 4 n`` by default: 160 at n = 40).

Dense reference of imitation's tabular MCE IRL (Ziebart 2010, eqs. 9.1-9.3), finite horizon H,
undiscounted, written here from the equations and used as the oracle of the tests::

    Q_{H-1}(s, a) = r(s),           Q_t(s, a) = r(s) + sum_s' T(s, a, s') V_{t+1}(s')
    V_t(s) = log sum_a exp Q_t(s, a),   pi_t(a | s) = exp(Q_t(s, a) - V_t(s))
    D_0 = d0,   D_{t+1}(s') = sum_{s, a} D_t(s) pi_t(a | s) T(s, a, s'),   t = 0 .. H-1
    Dcum = sum_{t=0}^{H} D_t                                  (H + 1 terms, as imitation)
    grad_r = Dcum - mu_D,   mu_D(s) = (1/N) sum_i sum_{t=0}^{H} 1{s_t^i = s}

EVD (expected value difference) of a learned reward under the true one: the finite-horizon
optimal (time-dependent, greedy) policy of the learned reward, evaluated exactly under ``R*``
over the same horizon from ``d0``, subtracted from the optimal value ``V*``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "ACTIONS",
    "GridWorld",
    "dense_transitions",
    "discounted_values",
    "evd_discounted",
    "evd_finite",
    "finite_horizon_values",
    "make_grid",
    "occupancy_fh",
    "sample_demonstrations",
    "soft_vi_fh",
]

ACTIONS = ("north", "south", "east", "west")
_MOVES = np.array([[-1, 0], [1, 0], [0, 1], [0, -1]])  # [A, 2] (d_row, d_col)
_PERPENDICULAR = np.array([[2, 3], [2, 3], [0, 1], [0, 1]])  # [A, 2] the two lateral moves of each action


@dataclass(frozen=True, eq=False)
class GridWorld:
    """A slippery gridworld in compact successor form (three outcomes per state-action pair)."""

    n: int  # side length
    slip: float  # probability of a lateral move, split evenly
    horizon: int  # H: decisions per episode
    successors: np.ndarray  # [S, A, 3] int64: intended, left, right outcome cell
    probabilities: np.ndarray  # [S, A, 3] float64: 1 - slip, slip / 2, slip / 2
    reward: np.ndarray  # [S] float64: true state reward R*
    initial: np.ndarray  # [S] float64: start distribution d0 (uniform)

    @property
    def n_states(self) -> int:
        """Number of cells S = n * n."""
        return self.n * self.n

    @property
    def n_actions(self) -> int:
        """Number of actions A = 4."""
        return len(ACTIONS)


def make_grid(
    n: int, *, slip: float = 0.2, horizon: int | None = None, lava: float = 0.15, seed: int = 0
) -> GridWorld:
    """Build the n x n slippery gridworld.

    Parameters
    ----------
    n : int
        Side length (n >= 2).
    slip : float
        Probability that a move goes to one of the two perpendicular directions instead.
    horizon : int, optional
        Decisions per episode; ``4 * n`` by default.
    lava : float
        Fraction of cells (other than the goal and the corner (0, 0)) whose true reward is -1.
    seed : int
        Seed of the lava placement.
    """
    if n < 2:
        raise ValueError(f"n must be at least 2; got {n}")
    if not 0.0 <= slip < 1.0:
        raise ValueError(f"slip must lie in [0, 1); got {slip}")
    S = n * n
    rows, cols = np.divmod(np.arange(S), n)

    def target(d: np.ndarray) -> np.ndarray:  # [S] cell reached by move d from every cell
        r = rows + _MOVES[d, 0]
        c = cols + _MOVES[d, 1]
        inside = (r >= 0) & (r < n) & (c >= 0) & (c < n)
        return np.where(inside, r * n + c, np.arange(S))

    moved = np.stack([target(np.full(S, d)) for d in range(4)], axis=1)  # [S, 4]
    succ = np.empty((S, 4, 3), dtype=np.int64)
    for a in range(4):
        succ[:, a, 0] = moved[:, a]
        succ[:, a, 1] = moved[:, _PERPENDICULAR[a, 0]]
        succ[:, a, 2] = moved[:, _PERPENDICULAR[a, 1]]
    prob = np.broadcast_to(np.array([1.0 - slip, slip / 2, slip / 2]), (S, 4, 3)).copy()

    rng = np.random.default_rng(seed)
    reward = np.zeros(S)
    goal = S - 1
    others = np.arange(1, S - 1)
    n_lava = round(lava * others.size)
    reward[rng.choice(others, size=n_lava, replace=False)] = -1.0
    reward[goal] = 1.0
    return GridWorld(
        n=n,
        slip=float(slip),
        horizon=4 * n if horizon is None else int(horizon),
        successors=succ,
        probabilities=prob,
        reward=reward,
        initial=np.full(S, 1.0 / S),
    )


def dense_transitions(grid: GridWorld) -> np.ndarray:
    """Dense transition tensor T[s, a, s'] of shape (S, A, S), imitation's layout."""
    S, A = grid.n_states, grid.n_actions
    T = np.zeros((S, A, S))
    s_idx = np.broadcast_to(np.arange(S)[:, None, None], grid.successors.shape)
    a_idx = np.broadcast_to(np.arange(A)[None, :, None], grid.successors.shape)
    np.add.at(T, (s_idx, a_idx, grid.successors), grid.probabilities)
    return T


def soft_vi_fh(T: np.ndarray, r: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Finite-horizon soft value iteration, dense: V [H, S], Q [H, S, A], pi [H, S, A]."""
    S, A, _ = T.shape
    V = np.empty((horizon, S))
    Q = np.empty((horizon, S, A))
    Q[horizon - 1] = r[:, None]
    for t in range(horizon - 1, -1, -1):
        if t < horizon - 1:
            Q[t] = r[:, None] + T @ V[t + 1]
        m = Q[t].max(axis=1)
        V[t] = m + np.log(np.exp(Q[t] - m[:, None]).sum(axis=1))
    pi = np.exp(Q - V[:, :, None])
    return V, Q, pi


def occupancy_fh(T: np.ndarray, pi: np.ndarray, d0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Finite-horizon state visitation: D [H+1, S] (D_t = P(s_t = s)) and Dcum [S] = sum_t D_t."""
    H = pi.shape[0]
    D = np.empty((H + 1, T.shape[0]))
    D[0] = d0
    for t in range(H):
        D[t + 1] = np.einsum("s,sa,sap->p", D[t], pi[t], T)
    return D, D.sum(axis=0)


def finite_horizon_values(
    T: np.ndarray, r_true: np.ndarray, horizon: int, policy: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Exact finite-horizon value of a time-dependent deterministic policy (or the optimal one).

    Rewards are received in the states s_0 .. s_{H-1} (H rewards, as in :func:`soft_vi_fh`).

    Parameters
    ----------
    T : array, shape (S, A, S)
    r_true : array, shape (S,)
    horizon : int
    policy : int array, shape (H, S), optional
        Action per time and state; ``None`` evaluates the optimal policy.

    Returns
    -------
    values : array, shape (S,)
        Value at t = 0.
    greedy : int array, shape (H, S)
        The policy evaluated (the optimal one when ``policy`` is None).
    """
    S = T.shape[0]
    V = np.zeros(S)
    greedy = np.empty((horizon, S), dtype=np.int64)
    for t in range(horizon - 1, -1, -1):
        Q = r_true[:, None] + T @ V
        greedy[t] = Q.argmax(axis=1) if policy is None else policy[t]
        V = Q[np.arange(S), greedy[t]]
    return V, greedy


def evd_finite(
    T: np.ndarray, r_true: np.ndarray, r_learned: np.ndarray, horizon: int, d0: np.ndarray
) -> float:
    """Finite-horizon EVD: d0 . (V* - V^{pi_learned}) under the true reward."""
    v_star, _ = finite_horizon_values(T, r_true, horizon)
    _, pol = finite_horizon_values(T, r_learned, horizon)
    v_pol, _ = finite_horizon_values(T, r_true, horizon, pol)
    return float(d0 @ (v_star - v_pol))


def discounted_values(
    T: np.ndarray, r: np.ndarray, gamma: float, policy: np.ndarray | None = None
) -> np.ndarray:
    """Exact discounted value [S] of a stationary deterministic policy, or of the optimal one (VI)."""
    S = T.shape[0]
    if policy is not None:
        P = T[np.arange(S), policy]  # [S, S]
        return np.linalg.solve(np.eye(S) - gamma * P, r)
    V = np.zeros(S)
    for _ in range(100_000):
        V_new = (r[:, None] + gamma * (T @ V)).max(axis=1)
        if np.max(np.abs(V_new - V)) < 1e-12:
            return V_new
        V = V_new
    return V


def evd_discounted(
    T: np.ndarray, r_true: np.ndarray, r_learned: np.ndarray, gamma: float, d0: np.ndarray
) -> float:
    """Discounted EVD: d0 . (V* - V^{pi_learned}) under the true reward, pi_learned greedy for r_learned."""
    v_star = discounted_values(T, r_true, gamma)
    v_learned = discounted_values(T, r_learned, gamma)
    pol = (r_learned[:, None] + gamma * (T @ v_learned)).argmax(axis=1)
    v_pol = discounted_values(T, r_true, gamma, pol)
    return float(d0 @ (v_star - v_pol))


def sample_demonstrations(
    grid: GridWorld, n_trajectories: int, *, beta: float = 10.0, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Sample expert trajectories from the finite-horizon soft-optimal policy of ``beta * R*``.

    Returns
    -------
    states : int array, shape (N, H + 1)
        s_0 .. s_H of each trajectory.
    actions : int array, shape (N, H)
        a_0 .. a_{H-1}.
    """
    rng = np.random.default_rng(seed)
    T = dense_transitions(grid)
    _, _, pi = soft_vi_fh(T, beta * grid.reward, grid.horizon)
    H, S = grid.horizon, grid.n_states
    states = np.empty((n_trajectories, H + 1), dtype=np.int64)
    actions = np.empty((n_trajectories, H), dtype=np.int64)
    states[:, 0] = rng.choice(S, size=n_trajectories, p=grid.initial)
    for t in range(H):
        s = states[:, t]
        cum_pi = np.cumsum(pi[t, s], axis=1)
        a = np.minimum((rng.random(n_trajectories)[:, None] > cum_pi).sum(axis=1), grid.n_actions - 1)
        cum_p = np.cumsum(grid.probabilities[s, a], axis=1)
        k = np.minimum((rng.random(n_trajectories)[:, None] > cum_p).sum(axis=1), 2)
        actions[:, t] = a
        states[:, t + 1] = grid.successors[s, a, k]
    return states, actions
