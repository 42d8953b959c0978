"""GoalNav (the CHIRL paper, section 4.3.1) as a flat tabular MDP, with per-destination views.

## Description
A robot navigates the Taxi map (5 x 5 with its walls; :func:`hmdp.domains.taxi.render_map`)
to one of the landmarks R, G, Y, B, the *destination*: the single context variable of the
task. Larger grids use Taxi's scaled layout (:mod:`hmdp.domains._grid`).

## Action Space
Four moves, in Taxi's order: 0 ``south``, 1 ``north``, 2 ``east``, 3 ``west``.

## Transitions
A move goes in its intended direction with probability 0.8 and to each perpendicular
direction with 0.1 (``slip=0.2``). A move that would leave the grid or cross a wall stays
put; as in Taxi (gymnasium's ``is_rainy`` rule), when the *intended* direction is blocked
the robot stays put with probability 1 (no lateral drift), and a blocked perpendicular
move also stays put.

## Observation Space
The flat model has the state variables ``row``, ``col``, ``destination`` (the landmark
names), index ``(row * N + col) * k + destination``: ``S = 100`` at size 5. The
destination never changes. :func:`view` gives the navigation MDP of one destination on
the ``(row, col)`` cells alone (25 states), the model a learner of that context sees.

## Rewards
The true reward is a state reward: ``R(s) = +5`` in the goal cell (the cell of the
state's destination), 0 elsewhere (``domain.state_reward``; per destination on the cells,
:func:`destination_rewards`). Reaching the goal ends the episode: goal states are terminal.
In the flat ``TabularMDP`` (whose terminal states have value 0) the +5 is paid on
arrival: ``mdp.rewards[s, a] = 5 * P(goal | s, a)``. So a solve of ``mdp`` gives
``V_flat(s) = E[gamma^(N - 1)] * 5`` for a non-terminal start, ``N`` the arrival step,
while the state-reward convention of the soft solvers' ``rewards=`` (``V = E[R(s_0) + gamma R(s_1) + ...]``,
a terminal state's value its own reward: what ``soft_value_iteration(mdp,
rewards=state_reward)`` uses) gives ``V(s) = gamma * V_flat(s)`` on non-terminal states
and ``5`` on goal states. Both rank policies the same.

## Starting State
Uniform over the non-terminal states (all destinations alike); a view starts uniformly in
the cells other than its goal. The paper does not say; this is our choice.

## Features
One-hot of the cell ``(row, col)``: shape (S, N^2), columns ``"r{row}c{col}"``; the
destination is the context, not a feature (the per-context reward is a function of the
cell). A view's features are the N^2 x N^2 identity.

## Memory
``make``, ``make_mdp``, ``view`` and ``views`` refuse, with :class:`~hmdp.MemoryLimitError`,
a size whose estimate (:func:`memory_estimate`) exceeds the memory budget of
:mod:`hmdp._space` (80% of ``MemAvailable``; ``HMDP_MEMORY_LIMIT`` overrides it), before
allocating anything. With ``S`` states (``N^2 k`` flat, ``N^2`` a view) and ``n = 4 m S``
table entries (``m = 3`` outcomes a move with slip, else 1), the model peaks at
``200 n + 32 * 4 S + 64 S`` bytes (``table_build_bytes``); ``make`` and ``view`` add the
one-hot features, ``8 S N^2`` bytes (``8 N^4 k`` flat: 51 GB at N = 200 with 4
destinations, which dominates from N = 10 on). ``memory_estimate(..., solve=True)`` adds a
flat solve's working memory (``solve_bytes``): what ``hmdp solve`` checks.

## Reference
"Context-Hierarchy Inverse Reinforcement Learning", section 4.3.1 (GoalNav).
"""

from __future__ import annotations

import numpy as np

from hmdp._errors import ModelError, SpaceError
from hmdp._mdp import TabularMDP
from hmdp._space import FactoredSpace, check_allocation, solve_bytes, table_build_bytes
from hmdp.domains import goalnav_graph
from hmdp.domains._domain import Domain
from hmdp.domains._grid import MOVES, check_int, check_probability, landmark_names, landmarks, move_outcomes

__all__ = [
    "ACTIONS",
    "EPISODE_ENDS",
    "GOAL_REWARD",
    "destination_rewards",
    "make",
    "make_mdp",
    "memory_estimate",
    "space",
    "view",
    "views",
]

ACTIONS: tuple[str, ...] = MOVES
GOAL_REWARD = 5.0


def _check(size: object, terminals: object, slip: object) -> tuple[int, int, float]:
    n = check_int(size, "size", 5)
    k = check_int(terminals, "terminals", 1, n * n)
    return n, k, check_probability(slip, "slip")


def memory_estimate(
    size: int = 5,
    terminals: int = 4,
    slip: float = 0.2,
    *,
    model_only: bool = False,
    view: bool = False,
    solve: bool = False,
) -> int:
    """Estimate the peak bytes of :func:`make` (``model_only``: of :func:`make_mdp`).

    The formula is in the module docstring (Memory); nothing is allocated.

    Parameters
    ----------
    size, terminals, slip
        As for :func:`make_mdp`.
    model_only : bool
        The model alone (no features).
    view : bool
        One :func:`view` (``N^2`` states) instead of the flat domain.
    solve : bool
        Add the working memory of a flat solve (``hmdp._space.solve_bytes``).

    Returns
    -------
    int
        Bytes.
    """
    n, k, slip = _check(size, terminals, slip)
    S = n * n * (1 if view else k)
    m = 3 if slip > 0 else 1
    build = table_build_bytes(S, len(ACTIONS), 4 * m * S)
    extra = solve_bytes(S, len(ACTIONS), 4 * m * S) if solve else 0
    return build + extra if model_only else build + 8 * S * n * n + extra


def _guard(n: int, k: int, slip: float, what: str, *, model_only: bool = False, view: bool = False) -> None:
    S = n * n * (1 if view else k)
    check_allocation(
        memory_estimate(n, k, slip, model_only=model_only, view=view),
        what=what,
        size=f"{S:,} states x {len(ACTIONS)} actions"
        + ("" if model_only else f", {n * n:,} one-hot feature columns"),
    )


def space(size: int = 5, terminals: int = 4) -> FactoredSpace:
    """Return the flat GoalNav state space ``row, col, destination``."""
    n, k, _ = _check(size, terminals, 0.0)
    return FactoredSpace([("row", n), ("col", n), ("destination", landmark_names(k))])


def _cell_features(n: int, row: np.ndarray, col: np.ndarray) -> tuple[np.ndarray, tuple[str, ...]]:
    feats = np.zeros((row.shape[0], n * n))  # [S, N^2]
    feats[np.arange(row.shape[0]), row * n + col] = 1.0
    return feats, tuple(f"r{r}c{c}" for r in range(n) for c in range(n))


def _build(
    sp_: FactoredSpace,
    n: int,
    goal_row: np.ndarray,
    goal_col: np.ndarray,
    slip: float,
    gamma: float,
    ends: np.ndarray | None = None,
) -> TabularMDP:
    """Vectorized navigation model on ``sp_`` (first two variables row, col); goal per state.

    ``ends`` (N, N) bool marks the cells where an episode ends (default: the goal cell only).
    """
    S = sp_.size
    codes = sp_.decode()
    row, col = codes[:, 0], codes[:, 1]
    rad = sp_.radix
    s = np.arange(S, dtype=np.int64)
    parts: list[tuple[np.ndarray, ...]] = []
    for a in range(len(MOVES)):
        for p, r2, c2 in move_outcomes(row, col, a, slip, n):
            keep = p > 0
            nxt = s + (r2 - row) * rad[0] + (c2 - col) * rad[1]
            arrive = (r2 == goal_row) & (c2 == goal_col)
            parts.append(
                (
                    s[keep],
                    np.full(int(keep.sum()), a),
                    nxt[keep],
                    p[keep],
                    np.where(arrive, GOAL_REWARD, 0.0)[keep],
                )
            )
    terminal = (row == goal_row) & (col == goal_col) if ends is None else ends[row, col]
    initial = ~terminal / np.count_nonzero(~terminal)
    cat = [np.concatenate([part[i] for part in parts]) for i in range(5)]
    return TabularMDP.from_table(
        sp_,
        ACTIONS,
        state=cat[0],
        action=cat[1],
        next_state=cat[2],
        probability=cat[3],
        reward=cat[4],
        gamma=gamma,
        terminal=terminal,
        initial=initial,
    )


EPISODE_ENDS: tuple[str, ...] = ("destination", "landmark")


def _ends(episode_end: object, n: int, k: int) -> np.ndarray | None:
    """Cells where an episode ends for ``episode_end`` (None: at the state's own destination)."""
    if episode_end not in EPISODE_ENDS:
        raise ModelError(
            f"episode_end must be one of {', '.join(map(repr, EPISODE_ENDS))}; got {episode_end!r}"
        )
    if episode_end == "destination":
        return None
    ends = np.zeros((n, n), dtype=bool)
    for r, c in landmarks(n, k).values():
        ends[r, c] = True
    return ends


def make_mdp(
    gamma: float = 0.95,
    size: int = 5,
    *,
    slip: float = 0.2,
    terminals: int = 4,
    episode_end: str = "destination",
) -> TabularMDP:
    """Build the flat GoalNav model over ``(row, col, destination)`` (see the module docstring).

    Parameters
    ----------
    gamma : float
        Discount.
    size : int
        Grid side N (>= 5).
    slip : float
        Probability of a perpendicular move (0.2: the paper's 0.8 / 0.1 / 0.1).
    terminals : int
        Number of destinations (landmarks), 4 in the paper.
    episode_end : {"destination", "landmark"}
        Where an episode ends: at the state's own destination (the goal alone is terminal), or
        at any landmark (every context then shares one dynamics and one set of episode ends; the
        +5 is still paid only at the destination).

    Raises
    ------
    MemoryLimitError
        If :func:`memory_estimate` exceeds the memory budget (module docstring, Memory).
    """
    n, k, slip = _check(size, terminals, slip)
    _guard(n, k, slip, f"goalnav.make_mdp(size={n}, terminals={k})", model_only=True)
    ends = _ends(episode_end, n, k)
    sp_ = space(n, k)
    dst = sp_.decode()[:, 2]
    locs = np.array(list(landmarks(n, k).values()), dtype=np.int64)  # [k, 2]
    return _build(sp_, n, locs[dst, 0], locs[dst, 1], slip, gamma, ends)


def make(
    gamma: float = 0.95,
    size: int = 5,
    *,
    slip: float = 0.2,
    terminals: int = 4,
    episode_end: str = "destination",
) -> Domain:
    """Build the flat GoalNav domain.

    Parameters
    ----------
    gamma, size, slip, terminals, episode_end
        As for :func:`make_mdp`.

    Returns
    -------
    Domain
        ``.mdp`` (S = N^2 k states, 4 actions), ``.features`` one-hot cells (S, N^2),
        ``.state_reward`` (S,) +5 in goal states, ``.landmarks`` the destinations' cells,
        ``.graph`` the task graph Root -> Nav(t) (:func:`hmdp.domains.goalnav_graph.build`).

    Raises
    ------
    MemoryLimitError
        If :func:`memory_estimate` exceeds the memory budget (module docstring, Memory).
    """
    n, k, slip_ = _check(size, terminals, slip)
    _guard(n, k, slip_, f"goalnav.make(size={n}, terminals={k})")
    mdp = make_mdp(gamma, size, slip=slip, terminals=terminals, episode_end=episode_end)
    n = mdp.space.variable("row").size
    codes = mdp.space.decode()
    feats, names = _cell_features(n, codes[:, 0], codes[:, 1])
    locs = np.array(list(landmarks(n, terminals).values()), dtype=np.int64)  # [k, 2]
    at_goal = (codes[:, 0] == locs[codes[:, 2], 0]) & (codes[:, 1] == locs[codes[:, 2], 1])
    return Domain(
        name="goalnav",
        mdp=mdp,
        features=feats,
        feature_names=names,
        graph=goalnav_graph.build(mdp),
        landmarks=landmarks(n, terminals),
        state_reward=np.where(at_goal, GOAL_REWARD, 0.0),
        params=dict(
            gamma=float(gamma), size=n, slip=float(slip), terminals=int(terminals), episode_end=episode_end
        ),
    )


def destination_rewards(size: int = 5, terminals: int = 4) -> dict[str, np.ndarray]:
    """Return the true state reward of each destination (context) on the cells.

    Returns
    -------
    dict of str to float64 array, shape (N^2,)
        ``out[d][row * N + col]`` is +5 at the cell of destination ``d``, 0 elsewhere:
        the ``state_reward`` of ``view(d)``.
    """
    n, k, _ = _check(size, terminals, 0.0)
    out = {}
    for name, (r, c) in landmarks(n, k).items():
        v = np.zeros(n * n)
        v[r * n + c] = GOAL_REWARD
        out[name] = v
    return out


def view(
    destination: str,
    gamma: float = 0.95,
    size: int = 5,
    *,
    slip: float = 0.2,
    terminals: int = 4,
    episode_end: str = "destination",
) -> Domain:
    """Build the navigation MDP of one destination on the ``(row, col)`` cells alone.

    Its model equals the block of the flat model where ``destination`` is fixed (same
    transitions, arrival rewards, terminal goal cell); its start is uniform over the other cells.

    Parameters
    ----------
    destination : str
        A landmark name (``"R"``, ``"G"``, ``"Y"``, ``"B"``).
    gamma, size, slip, terminals, episode_end
        As for :func:`make_mdp` (``"landmark"``: every view has the same model, ending at any
        landmark; only ``state_reward`` tells the destinations apart).

    Returns
    -------
    Domain
        ``.mdp`` with N^2 states and 4 actions, ``.features`` the identity (N^2, N^2),
        ``.state_reward`` +5 at the goal cell, ``.landmarks`` ``{destination: cell}``.
    """
    n, k, slip = _check(size, terminals, slip)
    _guard(n, k, slip, f"goalnav.view({destination!r}, size={n})", view=True)
    locs = landmarks(n, k)
    if destination not in locs:
        raise SpaceError(f"unknown destination {destination!r}; destinations: {', '.join(locs)}")
    r, c = locs[destination]
    sp_ = FactoredSpace([("row", n), ("col", n)])
    mdp = _build(sp_, n, np.asarray(r), np.asarray(c), slip, gamma, _ends(episode_end, n, k))
    return Domain(
        name=f"goalnav[{destination}]",
        mdp=mdp,
        features=np.eye(n * n),
        feature_names=_cell_features(n, np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64))[1],
        landmarks={destination: (r, c)},
        state_reward=destination_rewards(n, k)[destination],
        params=dict(
            destination=destination,
            gamma=float(gamma),
            size=n,
            slip=float(slip),
            terminals=int(terminals),
            episode_end=episode_end,
        ),
    )


def views(
    gamma: float = 0.95,
    size: int = 5,
    *,
    slip: float = 0.2,
    terminals: int = 4,
    episode_end: str = "destination",
) -> dict[str, Domain]:
    """:func:`view` for every destination, in landmark order.

    Raises
    ------
    MemoryLimitError
        If the ``k`` views together exceed the memory budget (module docstring, Memory).
    """
    n, k, slip_ = _check(size, terminals, slip)
    check_allocation(
        k * memory_estimate(n, k, slip_, view=True),
        what=f"goalnav.views(size={n}, terminals={k})",
        size=f"{k} views of {n * n:,} states, {n * n:,} one-hot feature columns",
    )
    return {
        d: view(d, gamma, size, slip=slip, terminals=terminals, episode_end=episode_end)
        for d in landmark_names(terminals)
    }
