"""Taxi (Dietterich 2000) as a flat tabular MDP: N x N grids, k terminals, slip, Fickle Taxi.

At ``size=5, terminals=4`` with the default ``rules="gymnasium"`` the model is gymnasium's
``Taxi-v4`` exactly, state for state: the same state index, action order, walls, rewards,
terminal states and start distribution (``slip=0.2`` is ``Taxi-v4`` with
``is_rainy=True``), so an executor can drive gymnasium's own environment with our
policies. ``rules="dietterich"`` is Dietterich's (2000) reward rule, the CHIRL paper's
(see Rewards). Everything is built vectorized through
:meth:`hmdp.TabularMDP.from_table` (Taxi 50 x 50 with 16 terminals, 680,000 states x 6
actions, builds in a few seconds).

## Description
A taxi moves on an N x N grid with walls; k cells are landmarks (terminals, in
Dietterich's words "specially designated locations"). A passenger waits at one landmark
and wants to go to another; the taxi must drive to the passenger, pick them up, drive to
the destination and drop them off there. The episode ends on the delivery.

Map (size 5, 4 terminals; :func:`render_map` draws any size)::

    +---------+
    |R: | : :G|
    | : | : : |
    | : : : : |
    | | : | : |
    |Y| : |B: |
    +---------+

Larger grids scale this map: walls are stretched by the factor N / 5, R, G, Y, B keep
their places (B at column ceil(3N/5) of the bottom row) and landmarks beyond the fourth
lie on a regular lattice; the exact rule is in :mod:`hmdp.domains._grid` and
:func:`landmarks` / :func:`walls` return the result.

## Action Space
Six actions, in gymnasium's order: 0 ``south``, 1 ``north``, 2 ``east``, 3 ``west``,
4 ``pickup``, 5 ``dropoff``.

## Observation Space
A :class:`~hmdp.FactoredSpace` over ``row`` (0..N-1), ``col`` (0..N-1), ``passenger``
(the landmark names, then ``"taxi"``) and ``destination`` (the landmark names); Fickle
Taxi appends ``fickle`` (``"pending"``, ``"settled"``). The index is mixed radix, last
variable fastest: ``((row * N + col) * (k + 1) + passenger) * k + destination``, which is
gymnasium's ``((taxi_row * 5 + taxi_col) * 5 + passenger_location) * 4 + destination`` at
size 5. Landmarks are named R, G, Y, B, then A, C, D, E, ... (see
:func:`landmark_names`). ``S = N^2 (k + 1) k`` (times 2 for Fickle Taxi).

## Starting State
Uniform over the states where the passenger waits at a landmark and the destination is
another landmark (taxi anywhere): ``N^2 k (k - 1)`` states, gymnasium's 300 at size 5.
Fickle Taxi starts with ``fickle = "pending"``.

## Transitions
A move whose way is blocked (grid edge, or a wall for east/west) leaves the taxi in
place. With ``slip > 0`` a move goes in its intended direction with probability
``1 - slip`` and to each perpendicular direction with ``slip / 2`` (a blocked
perpendicular move stays put); a move whose intended direction is blocked stays put with
probability 1, with no lateral drift: gymnasium's ``is_rainy`` rule. ``pickup`` and
``dropoff`` are deterministic.

## Rewards
Two rule sets, chosen by ``rules``; both pay -1 per step unless another reward is triggered
(also for moves into walls), +20 for the dropoff at the destination with the passenger
aboard (the delivery) and -10 for an illegal ``pickup`` (no waiting passenger at the taxi's
cell: nothing changes). They differ in the ``dropoff`` away from the destination:

- ``rules="gymnasium"`` (the default; gymnasium's Taxi-v4): with the passenger aboard, a
  ``dropoff`` at a landmark other than the destination lets the passenger out there, for
  -1; the passenger then waits at that landmark. Any other ``dropoff`` (no passenger in
  the taxi, or the taxi not at a landmark) is illegal: -10, nothing changes.
- ``rules="dietterich"`` (Dietterich 2000 and the CHIRL paper): the only legal
  ``dropoff`` is the delivery; every other one is illegal, -10, and the passenger stays
  where it is (in the taxi, or waiting). The passenger's place therefore changes only by
  a pickup at its cell and by the delivery.

Moves, terminal states and the start distribution are the same under both.

## Episode End
Termination: the delivery. The terminal states are the k states reached by it (taxi at
the destination with the passenger there), exactly the states gymnasium enters with
``terminated=True``; their value is 0. The other states with the passenger at the
destination cannot occur in an episode (gymnasium's docstring counts 400 + 4 reachable
states) and keep gymnasium's transitions. Values therefore equal those of ``env.P`` on the 400
states an episode visits; on the other 100 they differ, because ``P`` values the delivered
states at ``-1 + 20 gamma`` (its episode ends on the delivery transition, not in the state).
``make_mdp(..., ended_copies=True)`` is the model that equals ``P`` at every state: it keeps
the delivered states live and sends each delivery to a terminal copy (1,000 states at size 5,
the layout of :func:`hmdp.envs.from_gymnasium`). Truncation (gymnasium's 200 steps) is not
part of the model.

## Fickle Taxi
``fickle=True`` is Dietterich's Fickle Taxi (2000, section 7.1) as a true MDP: the
destination changes with probability ``fickle_probability`` (0.3) after the taxi, with the
passenger aboard, has moved one square, at most once per episode, to one of the other
``k - 1`` landmarks uniformly. A state variable of its own, ``fickle``, records whether
that change is still ``"pending"`` or ``"settled"``: the first move that changes the
taxi's cell with the passenger aboard settles it (changing the destination with the
probability above); nothing else touches it. gymnasium's ``fickle_passenger=True`` applies
the same rule inside ``step()``, outside ``env.P`` (it tosses the 0.3 coin at ``reset``
and keeps it hidden), so ``TabularMDP.from_gymnasium`` cannot see it: its ``P`` is not the
whole environment there. The two agree in distribution on every trajectory.
Combine with ``slip=0.2`` for Dietterich's noisy moves.

## Memory
``make`` and ``make_mdp`` refuse, with :class:`~hmdp.MemoryLimitError`, a size whose
estimate (:func:`memory_estimate`) exceeds the memory budget of :mod:`hmdp._space` (80% of
``MemAvailable``; ``HMDP_MEMORY_LIMIT`` overrides it), before allocating anything. With
``S = N^2 (k + 1) k`` (``2 S`` for Fickle Taxi) and ``n = S (4 m f + 2)`` table entries
(``m = 3`` outcomes a move with slip, else 1; ``f = 1.5`` for Fickle Taxi's settling moves,
else 1), ``make_mdp`` peaks at ``200 n + 32 * 6 S + 64 S`` bytes; ``make`` at the larger of that
and the resident model plus its features and task-graph masks (``model_bytes(S, 6, n) +
S (8 + 24 v) + 8 S (2 k + 3)``, ``v`` state variables). Taxi 3000 x 3000 with 4 terminals
(180 million states) needs about 244 GiB. ``memory_estimate(..., solve=True)`` adds a
flat solve's working memory (``solve_bytes``) to the resident part: what ``hmdp solve`` checks.

## Arguments
``make(size=5, terminals=4, slip=0.0, fickle=False, gamma=0.95, *, fickle_probability=0.3,
rules="gymnasium")``; ``rules`` is one of :data:`RULES`, ``"gymnasium"`` or ``"dietterich"``
(see Rewards; the IRL experiments use ``rules="dietterich", slip=0.2``).

## References
T. G. Dietterich, "Hierarchical Reinforcement Learning with the MAXQ Value Function
Decomposition", Journal of Artificial Intelligence Research 13, 227-303, 2000.
gymnasium ``envs/toy_text/taxi.py`` (Taxi-v4, gymnasium 1.3 and later).
"""

from __future__ import annotations

import numpy as np

from hmdp._episodes import ended_layout
from hmdp._errors import ModelError, ModelTypeError
from hmdp._mdp import TabularMDP
from hmdp._space import FactoredSpace, check_allocation, model_bytes, solve_bytes, table_build_bytes
from hmdp.domains import taxi_graph
from hmdp.domains._domain import Domain
from hmdp.domains._grid import (
    BASE_MAP,
    MOVES,
    check_int,
    check_probability,
    landmark_names,
    landmarks,
    move_outcomes,
    render_map,
    walls,
)

__all__ = [
    "ACTIONS",
    "BASE_MAP",
    "FICKLE_VALUES",
    "RULES",
    "TAXI",
    "landmark_names",
    "landmarks",
    "make",
    "make_mdp",
    "memory_estimate",
    "render_map",
    "space",
    "walls",
]

ACTIONS: tuple[str, ...] = (*MOVES, "pickup", "dropoff")
TAXI = "taxi"  # the passenger value "in the taxi"
FICKLE_VALUES: tuple[str, str] = ("pending", "settled")
#: the reward rule sets: gymnasium's Taxi-v4, and Dietterich's (2000) as in the CHIRL paper
RULES: tuple[str, str] = ("gymnasium", "dietterich")

STEP_REWARD = -1.0
ILLEGAL_REWARD = -10.0
DELIVERY_REWARD = 20.0


def _check(size: object, terminals: object) -> tuple[int, int]:
    n = check_int(size, "size", 5)
    k = check_int(terminals, "terminals", 2, n * n)
    return n, k


def _check_rules(rules: object) -> str:
    if not isinstance(rules, str) or rules not in RULES:
        allowed = ", ".join(repr(r) for r in RULES)
        raise ModelError(f"rules must be one of {allowed}; got {rules!r}")
    return rules


def memory_estimate(
    size: int = 5,
    terminals: int = 4,
    slip: float = 0.0,
    fickle: bool = False,
    *,
    model_only: bool = False,
    solve: bool = False,
    ended_copies: bool = False,
) -> int:
    """Estimate the peak bytes of :func:`make` (``model_only``: of :func:`make_mdp`).

    The formula is in the module docstring (Memory); nothing is allocated.

    Parameters
    ----------
    size, terminals, slip, fickle
        As for :func:`make_mdp`.
    model_only : bool
        Estimate :func:`make_mdp` alone (no features, no task graph).
    solve : bool
        Add the working memory of a flat solve (``hmdp._space.solve_bytes``).
    ended_copies : bool
        As for :func:`make_mdp` (``model_only``): twice the states, the same entries.

    Returns
    -------
    int
        Bytes.
    """
    n, k = _check(size, terminals)
    S = n * n * (k + 1) * k * (2 if fickle else 1)
    m = 3 if float(slip) > 0 else 1
    entries = int(S * (4 * m * (1.5 if fickle else 1.0) + 2))
    build = table_build_bytes(2 * S if ended_copies else S, len(ACTIONS), entries)
    if model_only:
        return build
    v = 5 if fickle else 4
    resident = model_bytes(S, len(ACTIONS), entries) + S * (8 + 24 * v) + 8 * S * (2 * k + 3)
    if solve:
        resident += solve_bytes(S, len(ACTIONS), entries)
    return max(build, resident)


def _guard(
    n: int, k: int, slip: float, fickle: bool, *, model_only: bool, ended_copies: bool = False
) -> None:
    S = n * n * (k + 1) * k * (2 if fickle else 1)
    call = "make_mdp" if model_only else "make"
    check_allocation(
        memory_estimate(n, k, slip, fickle, model_only=model_only, ended_copies=ended_copies),
        what=f"taxi.{call}(size={n}, terminals={k}{', fickle=True' if fickle else ''})",
        size=f"{S:,} states x {len(ACTIONS)} actions",
    )


def space(size: int = 5, terminals: int = 4, fickle: bool = False) -> FactoredSpace:
    """Return the Taxi state space: ``row, col, passenger, destination`` (and ``fickle``)."""
    n, k = _check(size, terminals)
    names = landmark_names(k)
    variables: list[tuple[str, int | tuple[str, ...]]] = [
        ("row", n),
        ("col", n),
        ("passenger", (*names, TAXI)),
        ("destination", names),
    ]
    if fickle:
        variables.append(("fickle", FICKLE_VALUES))
    return FactoredSpace(variables)


def make_mdp(
    size: int = 5,
    terminals: int = 4,
    slip: float = 0.0,
    fickle: bool = False,
    gamma: float = 0.95,
    *,
    fickle_probability: float = 0.3,
    rules: str = "gymnasium",
    ended_copies: bool = False,
) -> TabularMDP:
    """Build the flat Taxi model (see the module docstring); :func:`make` wraps it in a :class:`Domain`.

    Parameters
    ----------
    size : int
        Grid side N (>= 5).
    terminals : int
        Number of landmarks k (2 <= k <= N^2).
    slip : float
        Probability that a move goes to a perpendicular direction instead (split evenly).
    fickle : bool
        Dietterich's Fickle Taxi (adds the state variable ``fickle``).
    gamma : float
        Discount.
    fickle_probability : float
        Probability that the destination changes on the first move with the passenger aboard.
    rules : {"gymnasium", "dietterich"}
        The reward rules (module docstring, Rewards): ``"gymnasium"`` lets a ``dropoff`` at
        a landmark other than the destination set the passenger down there for -1;
        ``"dietterich"`` counts every ``dropoff`` but the delivery as illegal (-10, the
        passenger stays where it is).
    ended_copies : bool
        gymnasium's episode ends on the delivery *transition*; the delivered state itself is live
        there (``P`` values it at ``-1 + 20 gamma``: pick up and deliver again), and so are the
        states that reach it by moves. With ``ended_copies`` the model says the same: the
        delivered states are live, every delivery enters the terminal copy of the state it
        reaches instead, and the space gets the first variable ``episode`` (``"running"``,
        ``"ended"``; the layout of :func:`hmdp.envs.from_gymnasium`, :mod:`hmdp._episodes`).
        Values of states ``0 .. S-1`` then equal those of gymnasium's ``P`` at *every* state
        (``size=5, terminals=4``: Taxi-v4, ``slip=0.2``: its ``is_rainy``). Without it (the
        MAXQ model, what :func:`make` and the task graph use) the delivered states are terminal
        with value 0, and the 100 states with the passenger waiting at its destination, which no
        episode visits, differ from ``P``.

    Returns
    -------
    TabularMDP
        ``S = N^2 (k+1) k`` states (twice that with ``fickle``), 6 actions; ``2 S`` states with
        ``ended_copies`` (the copies terminal, with no rows).

    Raises
    ------
    MemoryLimitError
        If :func:`memory_estimate` exceeds the memory budget (module docstring, Memory).
    """
    n, k = _check(size, terminals)
    slip = check_probability(slip, "slip")
    fickle_p = check_probability(fickle_probability, "fickle_probability")
    rules = _check_rules(rules)
    if not isinstance(fickle, (bool, np.bool_)):
        raise ModelTypeError(f"fickle must be a bool; got {type(fickle).__name__}")
    if not isinstance(ended_copies, (bool, np.bool_)):
        raise ModelTypeError(f"ended_copies must be a bool; got {type(ended_copies).__name__}")
    _guard(n, k, slip, bool(fickle), model_only=True, ended_copies=bool(ended_copies))
    sp_ = space(n, k, bool(fickle))
    S = sp_.size
    codes = sp_.decode()  # [S, 4 or 5]
    row, col, pas, dst = (codes[:, i] for i in range(4))
    flag = codes[:, 4] if fickle else None
    rad = sp_.radix  # [4 or 5] index weight of each variable
    s = np.arange(S, dtype=np.int64)

    locs = landmarks(n, k)
    loc_row = np.array([rc[0] for rc in locs.values()], dtype=np.int64)  # [k]
    loc_col = np.array([rc[1] for rc in locs.values()], dtype=np.int64)  # [k]
    cell_landmark = np.full((n, n), -1, dtype=np.int64)  # [N, N] landmark index of a cell, -1 if none
    cell_landmark[loc_row, loc_col] = np.arange(k)
    here = cell_landmark[row, col]  # [S]

    parts_s: list[np.ndarray] = []
    parts_a: list[np.ndarray] = []
    parts_s2: list[np.ndarray] = []
    parts_p: list[np.ndarray] = []
    parts_r: list[np.ndarray] = []

    def emit(src: np.ndarray, a: int, dst_: np.ndarray, p: np.ndarray, r: np.ndarray | float) -> None:
        keep = p > 0
        parts_s.append(src[keep])
        parts_a.append(np.full(int(keep.sum()), a, dtype=np.int64))
        parts_s2.append(dst_[keep])
        parts_p.append(p[keep])
        parts_r.append(np.broadcast_to(np.asarray(r, dtype=np.float64), p.shape)[keep])

    # ---- moves -----------------------------------------------------------------------------
    for a in range(len(MOVES)):
        for p, r2, c2 in move_outcomes(row, col, a, slip, n):
            nxt = s + (r2 - row) * rad[0] + (c2 - col) * rad[1]
            if flag is None:
                emit(s, a, nxt, p, STEP_REWARD)
                continue
            trig = (pas == k) & (flag == 0) & ((r2 != row) | (c2 != col))
            # no trigger: the flag is unchanged
            emit(s, a, nxt, np.where(trig, 0.0, p), STEP_REWARD)
            # trigger: the flag settles; the destination stays w.p. 1 - f or moves to each other one
            t = np.flatnonzero(trig & (p > 0))
            t_src, t_p, t_dst = s[t], p[t], dst[t]
            settled = nxt[t] + rad[4]
            emit(t_src, a, settled, t_p * (1.0 - fickle_p), STEP_REWARD)
            for j in range(1, k):
                new_dst = (t_dst + j) % k
                emit(t_src, a, settled + (new_dst - t_dst) * rad[3], t_p * (fickle_p / (k - 1)), STEP_REWARD)

    ones = np.ones(S)
    # ---- pickup: a waiting passenger at the taxi's cell boards --------------------------------
    waiting = pas < k
    ok = waiting & (here == np.where(waiting, pas, -2))
    emit(s, 4, np.where(ok, s + (k - pas) * rad[2], s), ones, np.where(ok, STEP_REWARD, ILLEGAL_REWARD))

    # ---- dropoff: at the destination delivers; elsewhere it depends on the rules ------------------
    aboard = pas == k
    deliver = aboard & (here == dst)
    if rules == "gymnasium":  # at another landmark the passenger gets out there, for -1
        legal = aboard & (here >= 0)
        reward = np.where(deliver, DELIVERY_REWARD, np.where(legal, STEP_REWARD, ILLEGAL_REWARD))
    else:  # dietterich: only the delivery is legal; the passenger stays where it is otherwise
        legal = deliver
        reward = np.where(deliver, DELIVERY_REWARD, ILLEGAL_REWARD)
    emit(s, 5, np.where(legal, s + (here - pas) * rad[2], s), ones, reward)

    terminal = (pas == dst) & (here == dst)
    start = (pas < k) & (pas != dst)
    if flag is not None:
        start &= flag == 0
    initial = start / start.sum()
    src, act, nxt_all = np.concatenate(parts_s), np.concatenate(parts_a), np.concatenate(parts_s2)
    rew = np.concatenate(parts_r)
    if ended_copies:
        # the delivery (the only dropoff that pays DELIVERY_REWARD) is gymnasium's done transition
        done = (act == 5) & (rew == DELIVERY_REWARD)
        sp_, nxt_all, terminal = ended_layout(sp_, nxt_all, done, np.zeros(S, dtype=bool))
        initial = np.concatenate([initial, np.zeros(S)])
    return TabularMDP.from_table(
        sp_,
        ACTIONS,
        state=src,
        action=act,
        next_state=nxt_all,
        probability=np.concatenate(parts_p),
        reward=rew,
        gamma=gamma,
        terminal=terminal,
        initial=initial,
    )


def make(
    size: int = 5,
    terminals: int = 4,
    slip: float = 0.0,
    fickle: bool = False,
    gamma: float = 0.95,
    *,
    fickle_probability: float = 0.3,
    rules: str = "gymnasium",
) -> Domain:
    """Build the Taxi domain (see the module docstring).

    Parameters
    ----------
    size, terminals, slip, fickle, gamma, fickle_probability, rules
        As for :func:`make_mdp`.

    Returns
    -------
    Domain
        ``.mdp`` the flat model; ``.features`` the value codes of the state variables as
        floats, shape (S, 4) (``row, col, passenger, destination``; 5 with ``fickle``);
        ``.landmarks`` the landmark cells; ``.graph`` the MAXQ task graph
        (:func:`hmdp.domains.taxi_graph.build`).

    Raises
    ------
    MemoryLimitError
        If :func:`memory_estimate` exceeds the memory budget (module docstring, Memory).
    """
    n, k = _check(size, terminals)
    if isinstance(fickle, (bool, np.bool_)) and isinstance(slip, (int, float, np.integer, np.floating)):
        _guard(n, k, float(slip), bool(fickle), model_only=False)
    mdp = make_mdp(size, terminals, slip, fickle, gamma, fickle_probability=fickle_probability, rules=rules)
    params: dict[str, object] = dict(
        size=int(size),
        terminals=int(terminals),
        slip=float(slip),
        fickle=bool(fickle),
        gamma=float(gamma),
        rules=str(rules),
    )
    if fickle:
        params["fickle_probability"] = float(fickle_probability)
    features = mdp.space.decode().astype(np.float64)  # [S, 4 or 5]
    return Domain(
        name="taxi",
        mdp=mdp,
        features=features,
        feature_names=mdp.space.names,
        graph=taxi_graph.build(mdp, landmarks(size, terminals)),
        landmarks=landmarks(size, terminals),
        params=params,
    )
