"""JctNav (the CHIRL paper, section 4.3.2): driving through a cross junction, six contexts.

## Description
A vehicle drives on an N x N grid (N = 32 in the paper) crossed by two straight roads, one
horizontal and one vertical, that meet in a junction placed by a seed. The behaviour depends on
two context variables: the traffic *rule* (``RS``: drive on the right side, ``LS``: on the left
side) and the *intention* (``ST``: go straight, ``TL``: turn left, ``TR``: turn right), six
contexts in all (:data:`CONTEXTS`, the rule first: the context hierarchy is rule -> intention).

## Map (our choices where the paper is vague)
A road is 9 cells wide: 4 lanes in each direction and a centre divider of one cell between the
two directions. The horizontal road fills rows ``h .. h+8`` (divider row ``h+4``), the vertical
road columns ``v .. v+8`` (divider column ``v+4``). Their overlap, the 9 x 9 *junction box*, has
no divider and no lanes: it is plain road. ``(h, v)`` is drawn by ``numpy.random.default_rng(seed)``
(``h`` first, then ``v``), each uniformly from ``[4, N - 13]``, so each of the four *arms*
(the road outside the box: south, north, west, east) is at least 4 cells long. ``road_map``
holds, per cell, :data:`OFF_ROAD` 0, :data:`LANE` 1, :data:`DIVIDER` 2 or :data:`JUNCTION` 3.

The vehicle always enters from the bottom edge on the south arm, heading north (the map is
random, the approach is not; with it the cell alone makes the reward and the termination
Markov). Its route leaves the junction by the north arm (``ST``), the west arm (``TL``) or the
east arm (``TR``).

Lanes are numbered in the vehicle's *forward frame*: forward is north on the vertical road (both
arms), west on the west arm and east on the east arm (away from the entry, along any route);
seen facing forward, the lanes are numbered 0 .. 3 from the left edge to the divider and 4 .. 7
from the divider to the right edge. Under ``RS`` the lanes of forward traffic are 4 .. 7 (the
right half), under ``LS`` 0 .. 3. ``lane_map`` holds the label, :data:`NO_LANE` 8 off the lanes
(off-road, divider, junction box).

## State, actions, transitions
The state is the cell: variables ``row``, ``col``, index ``row * N + col`` (S = N^2). Nine actions
(:data:`ACTIONS`): ``stay`` and the eight moves (cardinal and diagonal, clockwise from north).
With ``slip`` (default 0.1) a move veers 45 degrees to either side with probability ``slip / 2``
each (``north`` goes northeast or northwest); ``stay`` never slips. A move that would leave the
grid stays put (possible only on the entry row).

## Termination
Leaving the map ends the episode: every border cell is terminal except the road cells of the
bottom row (the entry). So an episode ends at the top, left or right edge, or at the bottom edge
off the road.

## Rewards (per context, a state reward ``R(s)`` received in ``s``)
- 0 in a lane of the rule's forward traffic (``RS``: lanes 4 .. 7, ``LS``: 0 .. 3);
- -10 in a lane of the other half (against traffic) and off the road (not in a correct lane);
- -5 on the divider;
- 0 in the junction box (no lanes there);
- +1 for passing through the junction: the border cells of the intended exit arm in a correct
  lane (the vehicle leaves the map on the road of its intention) pay +1 instead of 0.

A terminal state's value is its own reward (the soft solvers' ``rewards=`` convention), so the
+1 counts once. In the flat
``TabularMDP`` of a context (:meth:`JctNavDomain.mdp_for`, whose terminal states have value 0)
that reward is paid on arrival: ``rewards[s, a] = R(s) + gamma * sum_{s' terminal} T(s, a, s') R(s')``,
so ``value_iteration(domain.mdp_for(c))`` gives exactly the state-reward values of
``soft_value_iteration(domain.mdp, rewards=domain.reward(c))``'s hard counterpart on every
non-terminal state.

The reward of every context is a function of the features below (tested): the lanes by their
label, the divider, the box and the off-road cells by the centre of the 3 x 3 map, the exit cells
by the side of the 3 x 3 map that lies outside the grid.

## Starting state
``initial(context)``: uniform over the 4 entry cells (bottom row) of the rule's forward lanes.
The shared ``domain.mdp.initial`` is uniform over all 8 entry lanes (both rules' starts).

## Features (the paper's two partial observations, one-hot, 36 columns)
- ``lane=0 .. lane=7, lane=none`` (9): coarse lane localisation, the label above;
- ``map[dr,dc]=off_road|on_road|divider`` (27): the local 3 x 3 road map, for each of the 9 cells
  ``(row + dr, col + dc)``, ``dr, dc`` in -1, 0, +1 in row-major order, three indicator columns.
  The junction box is on-road; a cell outside the grid is off-road.

## Expert and demonstrations
The expert of a context is the optimal policy of :meth:`JctNavDomain.mdp_for` (``hmdp.solvers
.value_iteration``; ties go to the first action in :data:`ACTIONS` order). :meth:`JctNavDomain
.demonstrations` rolls experts out from ``initial(context)`` with a seeded generator, at most
``max_steps`` steps a trajectory.

## Memory
``make`` refuses, with :class:`~hmdp.MemoryLimitError`, a size whose estimate
(:func:`memory_estimate`) exceeds the memory budget of :mod:`hmdp._space` (80% of
``MemAvailable``; ``HMDP_MEMORY_LIMIT`` overrides it), before allocating anything: with
``S = N^2`` and ``n = S (1 + 8 m)`` table entries (``m = 3`` outcomes a move with slip,
else 1), ``200 n + 32 * 9 S + 64 S`` bytes for the model (``table_build_bytes``) plus
``760 S`` for the layout maps and the 36 feature columns.

## Reference
"Context-Hierarchy Inverse Reinforcement Learning", section 4.3.2 (JctNav).
"""

from __future__ import annotations

import importlib
import itertools
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from hmdp._errors import ModelError, ModelTypeError
from hmdp._mdp import TabularMDP
from hmdp._space import FactoredSpace, check_allocation, table_build_bytes
from hmdp.domains._domain import Domain
from hmdp.domains._grid import check_int, check_probability
from hmdp.execution import rollouts as flat_rollouts
from hmdp.solvers import value_iteration

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = [
    "ACTIONS",
    "ARMS",
    "CONTEXTS",
    "DIVIDER",
    "EXIT_ARM",
    "INTENTIONS",
    "JUNCTION",
    "LANE",
    "LANES_PER_SIDE",
    "NO_LANE",
    "OFF_ROAD",
    "REWARD_DIVIDER",
    "REWARD_LANE",
    "REWARD_PASS",
    "REWARD_WRONG",
    "ROAD_WIDTH",
    "RULES",
    "Expert",
    "JctNavDomain",
    "Layout",
    "Rollouts",
    "layout",
    "make",
    "memory_estimate",
    "plot",
]

RULES: tuple[str, ...] = ("RS", "LS")
INTENTIONS: tuple[str, ...] = ("ST", "TL", "TR")
CONTEXTS: tuple[tuple[str, str], ...] = tuple(itertools.product(RULES, INTENTIONS))
ACTIONS: tuple[str, ...] = (
    "stay",
    "north",
    "northeast",
    "east",
    "southeast",
    "south",
    "southwest",
    "west",
    "northwest",
)
_DELTA = np.array(
    [(0, 0), (-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1)], dtype=np.int64
)

OFF_ROAD, LANE, DIVIDER, JUNCTION = 0, 1, 2, 3
LANES_PER_SIDE = 4
ROAD_WIDTH = 2 * LANES_PER_SIDE + 1
NO_LANE = 2 * LANES_PER_SIDE
MIN_ARM = 4
ARMS: tuple[str, ...] = ("south", "north", "west", "east")
_BOX = len(ARMS)  # arm_map code of the junction box; -1 off the roads
EXIT_ARM: dict[str, str] = {"ST": "north", "TL": "west", "TR": "east"}

REWARD_LANE = 0.0
REWARD_WRONG = -10.0
REWARD_DIVIDER = -5.0
REWARD_PASS = 1.0

_CATEGORIES = ("off_road", "on_road", "divider")
_MAX_STEPS = 200
_TIE = 1e-10


# ---- map ------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False, repr=False)
class Layout:
    """The road layout of one map (see the module docstring)."""

    size: int  # N
    junction: tuple[int, int]  # (h, v): top-left cell of the 9 x 9 junction box
    road_map: np.ndarray  # [N, N] int8: OFF_ROAD, LANE, DIVIDER, JUNCTION
    lane_map: np.ndarray  # [N, N] int8: forward-frame lane label 0..7, NO_LANE elsewhere
    arm_map: np.ndarray  # [N, N] int8: index into ARMS, 4 in the junction box, -1 off the roads
    terminal: np.ndarray  # [N, N] bool: border cells other than the entry (bottom-row road cells)

    def __repr__(self) -> str:
        return f"Layout(size={self.size}, junction={self.junction})"


def _lane_label(k: np.ndarray) -> np.ndarray:
    """Label of offset ``k`` (0..8) across a road counted from the forward-left edge."""
    return np.where(k < LANES_PER_SIDE, k, np.where(k == LANES_PER_SIDE, NO_LANE, k - 1))


def _check_size(size: object) -> int:
    return check_int(size, "size", ROAD_WIDTH + 2 * MIN_ARM)


def layout(
    seed: int | np.random.Generator = 0, size: int = 32, *, junction: tuple[int, int] | None = None
) -> Layout:
    """Build the road layout of a map.

    Parameters
    ----------
    seed : int or numpy.random.Generator
        Draws the junction: ``h = rng.integers(4, N - 12)``, then ``v`` likewise.
    size : int
        Grid side N (>= 17).
    junction : (int, int), optional
        ``(h, v)``, the top-left cell of the junction box, instead of drawing it (each in
        ``[4, N - 13]``).

    Returns
    -------
    Layout
    """
    n = _check_size(size)
    hi = n - ROAD_WIDTH - MIN_ARM
    if junction is None:
        rng = _rng(seed, "seed")
        h, v = int(rng.integers(MIN_ARM, hi + 1)), int(rng.integers(MIN_ARM, hi + 1))
    else:
        if not isinstance(junction, (tuple, list)) or len(junction) != 2:
            raise ModelTypeError(f"junction must be a pair (row, col); got {junction!r}")
        h = check_int(junction[0], "junction row", MIN_ARM, hi)
        v = check_int(junction[1], "junction col", MIN_ARM, hi)
    rows = np.arange(n)[:, None]
    cols = np.arange(n)[None, :]
    in_h = (rows >= h) & (rows < h + ROAD_WIDTH)  # [N, 1] the horizontal road's rows
    in_v = (cols >= v) & (cols < v + ROAD_WIDTH)  # [1, N] the vertical road's columns
    box = in_h & in_v
    vert = in_v & ~in_h
    west = in_h & (cols < v)
    east = in_h & (cols >= v + ROAD_WIDTH)
    divider = (vert & (cols == v + LANES_PER_SIDE)) | ((west | east) & (rows == h + LANES_PER_SIDE))
    road = in_h | in_v
    road_map = np.where(box, JUNCTION, np.where(divider, DIVIDER, np.where(road, LANE, OFF_ROAD)))
    # forward frame: north on the vertical road (left = west), west on the west arm (left = south),
    # east on the east arm (left = north)
    across_v = np.broadcast_to(cols - v, (n, n))
    across_h = np.broadcast_to(rows - h, (n, n))
    lane_map = np.full((n, n), NO_LANE)
    lane_map = np.where(vert, _lane_label(np.clip(across_v, 0, 8)), lane_map)
    lane_map = np.where(west, _lane_label(np.clip(ROAD_WIDTH - 1 - across_h, 0, 8)), lane_map)
    lane_map = np.where(east, _lane_label(np.clip(across_h, 0, 8)), lane_map)
    arm_map = np.full((n, n), -1)
    arm_map = np.where(vert & (rows >= h + ROAD_WIDTH), ARMS.index("south"), arm_map)
    arm_map = np.where(vert & (rows < h), ARMS.index("north"), arm_map)
    arm_map = np.where(west, ARMS.index("west"), arm_map)
    arm_map = np.where(east, ARMS.index("east"), arm_map)
    arm_map = np.where(box, _BOX, arm_map)
    border = (rows == 0) | (rows == n - 1) | (cols == 0) | (cols == n - 1)
    entry = (rows == n - 1) & in_v
    return Layout(
        size=n,
        junction=(h, v),
        road_map=_frozen(road_map.astype(np.int8)),
        lane_map=_frozen(lane_map.astype(np.int8)),
        arm_map=_frozen(arm_map.astype(np.int8)),
        terminal=_frozen(border & ~entry),
    )


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


def _rng(rng: int | np.random.Generator | None, what: str) -> np.random.Generator:
    if isinstance(rng, np.random.Generator):
        return rng
    if rng is None or (isinstance(rng, (int, np.integer)) and not isinstance(rng, bool)):
        return np.random.default_rng(rng)
    raise ModelTypeError(f"{what} must be an int, a numpy Generator or None; got {type(rng).__name__}")


def _features(lay: Layout) -> tuple[np.ndarray, tuple[str, ...]]:
    """Compute the 36 one-hot feature columns of every cell (module docstring), shape (N^2, 36)."""
    n = lay.size
    S = n * n
    lane = lay.lane_map.reshape(-1).astype(np.int64)
    lane_oh = np.zeros((S, NO_LANE + 1))
    lane_oh[np.arange(S), lane] = 1.0
    # 0 off-road, 1 on-road (lane or junction box), 2 divider; outside the grid: off-road
    cat = np.select([lay.road_map == DIVIDER, lay.road_map == OFF_ROAD], [2, 0], 1)
    padded = np.pad(cat, 1, constant_values=0)
    padded[-1, 1:-1] = cat[-1] * (lay.arm_map[-1] == ARMS.index("south"))  # the entry road goes on
    blocks = []
    names = [f"lane={k}" for k in range(NO_LANE)] + ["lane=none"]
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            window = padded[1 + dr : 1 + dr + n, 1 + dc : 1 + dc + n].reshape(-1)
            oh = np.zeros((S, len(_CATEGORIES)))
            oh[np.arange(S), window] = 1.0
            blocks.append(oh)
            names += [f"map[{dr:+d},{dc:+d}]={c}" for c in _CATEGORIES]
    return np.hstack([lane_oh, *blocks]), tuple(names)


def _transitions(lay: Layout, slip: float) -> tuple[np.ndarray, ...]:
    """Table (state, action, next_state, probability) of every move from every cell, vectorized."""
    n = lay.size
    s = np.arange(n * n, dtype=np.int64)
    row, col = s // n, s % n
    parts: list[tuple[np.ndarray, ...]] = []
    for a in range(len(ACTIONS)):
        if a == 0:
            outcomes = [(1.0, 0)]
        else:
            left, right = 1 + (a - 2) % 8, 1 + a % 8  # 45 degrees counter-clockwise / clockwise
            outcomes = [(1.0 - slip, a), (slip / 2, left), (slip / 2, right)]
        for p, m in outcomes:
            if p <= 0.0:
                continue
            r2, c2 = row + _DELTA[m, 0], col + _DELTA[m, 1]
            out = (r2 < 0) | (r2 >= n) | (c2 < 0) | (c2 >= n)
            nxt = np.where(out, s, r2 * n + c2)
            parts.append((s, np.full(s.size, a), nxt, np.full(s.size, p)))
    return tuple(np.concatenate([part[i] for part in parts]) for i in range(4))


# ---- results --------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Expert:
    """The optimal policy of one context (:meth:`JctNavDomain.expert`)."""

    context: tuple[str, str]  # (rule, intention)
    policy: np.ndarray  # [S] int64: action index (ties: the first in ACTIONS order)
    values: np.ndarray  # [S] float64: optimal state-reward values; a terminal state's is R(s)
    q: np.ndarray  # [S, A] float64: optimal Q of mdp_for(context) (0 on terminal states)
    iterations: int  # value-iteration sweeps
    converged: bool


@dataclass(frozen=True, eq=False)
class Rollouts:
    """Trajectories of the experts, as flat arrays of demonstration pairs plus episode bounds.

    Pair ``t`` is ``(states[t], actions[t])`` of episode ``episodes[t]`` in context
    ``contexts[t]`` (an index into :data:`CONTEXTS`). The state an episode ends in (terminal, or
    where ``max_steps`` cut it) has no action and is in ``final_states``.
    """

    states: np.ndarray  # [T] int64: state index of each pair
    actions: np.ndarray  # [T] int64: action index of each pair
    contexts: np.ndarray  # [T] int64: context index of each pair
    episodes: np.ndarray  # [T] int64: episode id of each pair (0 .. n-1, pairs in time order)
    offsets: np.ndarray  # [n + 1] int64: episode i has pairs offsets[i] .. offsets[i+1]-1
    episode_contexts: np.ndarray  # [n] int64: context index of each episode
    final_states: np.ndarray  # [n] int64: the state each episode ends in
    terminated: np.ndarray  # [n] bool: the episode reached a terminal state (not cut)
    context_labels: tuple[str, ...]  # [K] "RS/ST", ... the labels of the context indices

    @property
    def n_episodes(self) -> int:
        """Number of episodes."""
        return int(self.offsets.shape[0] - 1)

    @property
    def lengths(self) -> np.ndarray:
        """Number of pairs of each episode, shape (n,)."""
        return np.diff(self.offsets)

    def episode(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """States (with the final one: length + 1) and actions of episode ``i``."""
        if not 0 <= i < self.n_episodes:
            raise ModelError(f"episode {i} out of range [0, {self.n_episodes})")
        lo, hi = int(self.offsets[i]), int(self.offsets[i + 1])
        return np.append(self.states[lo:hi], self.final_states[i]), self.actions[lo:hi]


# ---- the domain -----------------------------------------------------------------------------
@dataclass(frozen=True, eq=False, repr=False)
class JctNavDomain(Domain):
    """The JctNav domain: shared dynamics, per-context rewards, starts and experts.

    ``mdp`` holds the dynamics with zero rewards (the reward is the context's:
    :meth:`reward`, :meth:`mdp_for`). Build with :func:`make`.

    Attributes
    ----------
    layout : Layout
        The map (``road_map``, ``lane_map``, ``arm_map``, ``junction``).
    contexts : tuple of (str, str)
        :data:`CONTEXTS`: ``(rule, intention)`` in hierarchy order (RS first, then ST, TL, TR).
    context_variables : dict
        ``{"rule": RULES, "intention": INTENTIONS}``, with the edge ``rule -> intention``
        (``context_edges``), for :class:`chirl.ContextHierarchy`.
    """

    layout: Layout | None = None
    contexts: tuple[tuple[str, str], ...] = CONTEXTS
    context_variables: dict[str, tuple[str, ...]] = field(
        default_factory=lambda: {"rule": RULES, "intention": INTENTIONS}
    )
    context_edges: tuple[tuple[str, str], ...] = (("rule", "intention"),)
    pass_reward: float = REWARD_PASS
    wrong_exit_reward: float | None = None
    _experts: dict[int, Expert] = field(default_factory=dict, repr=False)

    @property
    def road_map(self) -> np.ndarray:
        """Cell kinds, shape (N, N): OFF_ROAD 0, LANE 1, DIVIDER 2, JUNCTION 3."""
        return self._layout.road_map

    @property
    def lane_map(self) -> np.ndarray:
        """Forward-frame lane labels, shape (N, N): 0 .. 7, NO_LANE (8) elsewhere."""
        return self._layout.lane_map

    @property
    def junction(self) -> tuple[int, int]:
        """``(h, v)``, the top-left cell of the junction box."""
        return self._layout.junction

    @property
    def _layout(self) -> Layout:
        if self.layout is None:  # pragma: no cover - make() always sets it
            raise ModelError("JctNavDomain built without a layout; use hmdp.domains.jctnav.make")
        return self.layout

    @property
    def context_labels(self) -> tuple[str, ...]:
        """``"RS/ST", "RS/TL", ...``: the labels of the contexts, in order."""
        return tuple(f"{r}/{i}" for r, i in self.contexts)

    def context_index(self, context: Any) -> int:
        """Index into :attr:`contexts` of a context.

        Parameters
        ----------
        context : int, (rule, intention), "RS/ST" or "rule(RS)/intention(ST)"
        """
        if isinstance(context, (int, np.integer)) and not isinstance(context, bool):
            if not 0 <= int(context) < len(self.contexts):
                raise ModelError(f"context index {context} out of range [0, {len(self.contexts)})")
            return int(context)
        key: Any = context
        if isinstance(context, str):
            parts = [re.sub(r"^\w+\((.*)\)$", r"\1", p.strip()) for p in context.split("/")]
            key = tuple(parts)
        elif isinstance(context, (tuple, list)):
            key = tuple(str(c) for c in context)
        else:
            raise ModelTypeError(
                f"context must be an index, a (rule, intention) pair or a label; got {type(context).__name__}"
            )
        try:
            return self.contexts.index(key)
        except ValueError:
            raise ModelError(
                f"unknown context {context!r}; contexts: {', '.join(self.context_labels)}"
            ) from None

    def reward(self, context: Any) -> np.ndarray:
        """Return the true state reward ``R(s)`` of a context (module docstring), shape (S,)."""
        rule, intention = self.contexts[self.context_index(context)]
        lay = self._layout
        rm = lay.road_map.reshape(-1)
        lane = lay.lane_map.reshape(-1)
        on_lane = rm == LANE
        half = lane >= LANES_PER_SIDE if rule == "RS" else lane < LANES_PER_SIDE
        correct = on_lane & half
        r = np.full(rm.shape, REWARD_WRONG)  # off-road and wrong lanes
        r[rm == DIVIDER] = REWARD_DIVIDER
        r[(rm == JUNCTION) | correct] = REWARD_LANE
        exit_cells = lay.terminal.reshape(-1) & (lay.arm_map.reshape(-1) == ARMS.index(EXIT_ARM[intention]))
        passed = exit_cells & correct
        if self.wrong_exit_reward is not None:  # leaving the map anywhere but the intended exit
            r[lay.terminal.reshape(-1) & ~passed] = self.wrong_exit_reward
        r[passed] = self.pass_reward
        return r

    def pass_cells(self, context: Any) -> np.ndarray:
        """Where an episode of a context succeeds: the intended exit in a correct lane, bool (S,)."""
        k = self.context_index(context)
        return self.mdp.terminal & (self.reward(k) == self.pass_reward)

    def initial(self, context: Any) -> np.ndarray:
        """Start distribution of a context: the entry cells of the rule's forward lanes, shape (S,)."""
        rule, _ = self.contexts[self.context_index(context)]
        lay = self._layout
        n = lay.size
        lane = lay.lane_map[n - 1]
        half = (lane >= LANES_PER_SIDE) & (lane < NO_LANE) if rule == "RS" else lane < LANES_PER_SIDE
        d = np.zeros(n * n)
        d[(n - 1) * n + np.flatnonzero(half)] = 1.0
        return d / d.sum()

    def mdp_for(self, context: Any) -> TabularMDP:
        """Return the flat model of a context: the shared dynamics, its reward and its start.

        Terminal rewards are paid on arrival:

        ``rewards[s, a] = R(s) + gamma * sum_{s' terminal} T(s, a, s') R(s')``.
        """
        r = self.reward(context)
        mdp = self.mdp
        arrive = mdp.transitions @ np.where(mdp.terminal, r, 0.0)  # [S*A]
        rsa = r[:, None] + mdp.gamma * arrive.reshape(mdp.n_states, mdp.n_actions)
        return mdp.replace(rewards=rsa, initial=self.initial(context))

    def expert(self, context: Any, *, tol: float = 1e-11) -> Expert:
        """Solve for the optimal policy of a context by value iteration on :meth:`mdp_for` (cached).

        Actions whose Q is within ``_TIE`` (1e-10) of the best are ties, and the first of them
        in :data:`ACTIONS` order is chosen, so the policy does not depend on how the solver
        rounds (genuine ties differ by ~1e-14 here, the smallest real gaps are ~1e-8).
        """
        k = self.context_index(context)
        cached = self._experts.get(k)
        if cached is not None:
            return cached
        m = self.mdp_for(k)
        sol = value_iteration(m, tol=tol, n_threads=1)  # S = N^2 is small: threads only cost
        values = np.where(m.terminal, self.reward(k), np.asarray(sol.values, dtype=np.float64))
        q = np.asarray(sol.q, dtype=np.float64)
        # ties to the first action, independent of how the solver breaks them
        best = q.max(axis=1, keepdims=True)
        policy = np.argmax(q >= best - _TIE, axis=1).astype(np.int64)
        policy[m.terminal] = 0
        out = Expert(
            context=self.contexts[k],
            policy=_frozen(policy),
            values=_frozen(values),
            q=_frozen(q),
            iterations=int(sol.iterations),
            converged=bool(sol.converged),
        )
        self._experts[k] = out
        return out

    def demonstrations(
        self,
        n: int,
        rng: int | np.random.Generator | None = None,
        *,
        contexts: Any = None,
        max_steps: int = _MAX_STEPS,
    ) -> Rollouts:
        """Roll the experts out: ``n`` trajectories from their contexts' start distributions.

        Parameters
        ----------
        n : int
            Number of trajectories (>= 1).
        rng : int, numpy.random.Generator or None
            Seeds the starts and the slips; the same seed gives the same trajectories.
        contexts : context or sequence of contexts, optional
            Trajectory ``i`` has context ``contexts[i % len(contexts)]``; default all six in
            order (so ``n = 6 m`` gives ``m`` trajectories of each).
        max_steps : int
            Cap on the pairs of one trajectory (200).

        Returns
        -------
        Rollouts
        """
        n = check_int(n, "n", 1)
        max_steps = check_int(max_steps, "max_steps", 1)
        gen = _rng(rng, "rng")
        if contexts is None:
            ks = list(range(len(self.contexts)))
        elif isinstance(contexts, (str, int, np.integer)) or (
            isinstance(contexts, tuple) and len(contexts) == 2 and all(isinstance(c, str) for c in contexts)
        ):
            ks = [self.context_index(contexts)]
        elif isinstance(contexts, Sequence):
            ks = [self.context_index(c) for c in contexts]
            if not ks:
                raise ModelError("contexts is empty")
        else:
            raise ModelTypeError(
                f"contexts must be a context or a sequence of them; got {type(contexts).__name__}"
            )
        ep_ctx = np.array([ks[i % len(ks)] for i in range(n)], dtype=np.int64)
        S = self.mdp.n_states
        policies = np.stack([self.expert(k).policy for k in range(len(self.contexts))])  # [K, S]
        starts = np.stack([self.initial(k) for k in range(len(self.contexts))])  # [K, S]
        state = np.empty(n, dtype=np.int64)
        for k in np.unique(ep_ctx):
            idx = np.flatnonzero(ep_ctx == k)
            state[idx] = gen.choice(S, size=idx.size, p=starts[k])
        flat = flat_rollouts(self.mdp, policies, state, ep_ctx, gen, max_steps=max_steps)
        lengths = np.array([a.shape[0] for a in flat.actions], dtype=np.int64)  # [n]
        ss = np.concatenate([st[:-1] for st in flat.states])
        aa = np.concatenate(flat.actions)
        ep = np.repeat(np.arange(n, dtype=np.int64), lengths)
        offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        return Rollouts(
            states=ss,
            actions=aa,
            contexts=ep_ctx[ep],
            episodes=ep,
            offsets=offsets,
            episode_contexts=ep_ctx,
            final_states=np.array([st[-1] for st in flat.states], dtype=np.int64),
            terminated=flat.ended,
            context_labels=self.context_labels,
        )


# ---- construction ---------------------------------------------------------------------------
def memory_estimate(size: int = 32, slip: float = 0.1) -> int:
    """Estimate the peak bytes of :func:`make` (module docstring, Memory); nothing is allocated.

    Parameters
    ----------
    size, slip
        As for :func:`make`.

    Returns
    -------
    int
        Bytes.
    """
    n = _check_size(size)
    S = n * n
    m = 3 if check_probability(slip, "slip") > 0 else 1
    return table_build_bytes(S, len(ACTIONS), S * (1 + 8 * m)) + 760 * S


def make(
    seed: int | np.random.Generator = 0,
    size: int = 32,
    gamma: float = 0.95,
    *,
    slip: float = 0.1,
    junction: tuple[int, int] | None = None,
    pass_reward: float = REWARD_PASS,
    wrong_exit_reward: float | None = None,
) -> JctNavDomain:
    """Build the JctNav domain (see the module docstring).

    Parameters
    ----------
    seed : int or numpy.random.Generator
        Places the junction (:func:`layout`).
    size : int
        Grid side N (32 in the paper; >= 17).
    gamma : float
        Discount.
    slip : float
        Probability that a move veers 45 degrees (half to each side).
    junction : (int, int), optional
        ``(h, v)``, the junction box's top-left cell, overriding the seed.
    pass_reward : float
        The reward of the intended exit in a correct lane (the paper's +1).
    wrong_exit_reward : float, optional
        The reward of every other border cell where an episode ends (None: the cell's own reward,
        0 in a correct lane of another exit, as the paper). The IRL task (:mod:`chirl.tasks.jctnav`)
        uses ``pass_reward=20, wrong_exit_reward=-10``, so that failing to take the intended exit
        costs more than a success.

    Returns
    -------
    JctNavDomain
        ``.mdp`` (S = N^2, 9 actions, zero rewards), ``.features`` (S, 36), ``.reward(c)``,
        ``.mdp_for(c)``, ``.expert(c)``, ``.demonstrations(n, rng)``, ``.road_map``.

    Raises
    ------
    MemoryLimitError
        If :func:`memory_estimate` exceeds the memory budget (module docstring, Memory).
    """
    n = _check_size(size)
    check_allocation(
        memory_estimate(n, slip),
        what=f"jctnav.make(size={n})",
        size=f"{n * n:,} states x {len(ACTIONS)} actions",
    )
    lay = layout(seed, size, junction=junction)
    slip = check_probability(slip, "slip")
    n = lay.size
    space = FactoredSpace([("row", n), ("col", n)])
    s, a, s2, p = _transitions(lay, slip)
    entry = np.zeros(n * n)
    entry[(n - 1) * n + np.flatnonzero(lay.lane_map[n - 1] < NO_LANE)] = 1.0
    mdp = TabularMDP.from_table(
        space,
        ACTIONS,
        state=s,
        action=a,
        next_state=s2,
        probability=p,
        reward=np.zeros(s.size),
        gamma=gamma,
        terminal=lay.terminal.reshape(-1),
        initial=entry / entry.sum(),
    )
    feats, names = _features(lay)
    h, v = lay.junction
    return JctNavDomain(
        name="jctnav",
        mdp=mdp,
        features=feats,
        feature_names=names,
        landmarks={"junction": (h + LANES_PER_SIDE, v + LANES_PER_SIDE)},
        params=dict(
            seed=seed if isinstance(seed, (int, np.integer)) else None,
            size=n,
            gamma=float(gamma),
            slip=slip,
            junction=(h, v),
            pass_reward=float(pass_reward),
            wrong_exit_reward=None if wrong_exit_reward is None else float(wrong_exit_reward),
        ),
        layout=lay,
        pass_reward=float(pass_reward),
        wrong_exit_reward=None if wrong_exit_reward is None else float(wrong_exit_reward),
    )


# ---- picture --------------------------------------------------------------------------------
def plot(
    domain: JctNavDomain,
    context: Any = None,
    *,
    rollouts: Rollouts | None = None,
    ax: Axes | None = None,
    path: str | os.PathLike[str] | None = None,
) -> Figure:
    """Draw the map (and a context's reward, and trajectories) with matplotlib.

    Parameters
    ----------
    domain : JctNavDomain
    context : context, optional
        Shade cells by this context's reward instead of by road kind; mark its start cells.
    rollouts : Rollouts, optional
        Paths to draw (those of ``context`` when given, else all).
    ax : matplotlib Axes, optional
    path : path-like, optional
        Write a PNG there.

    Returns
    -------
    matplotlib.figure.Figure
    """
    try:
        figure = importlib.import_module("matplotlib.figure")
        colors = importlib.import_module("matplotlib.colors")
    except ModuleNotFoundError as exc:  # pragma: no cover - matplotlib is in the test extra
        raise ImportError("jctnav.plot needs matplotlib (the optional 'plot' extra)") from exc
    lay = domain._layout
    n = lay.size
    if ax is None:
        fig = figure.Figure(figsize=(6, 6), dpi=100, layout="constrained")
        ax = fig.add_subplot()
    if context is None:
        cmap = colors.ListedColormap(["#9dbf8a", "#5a5a5a", "#f2c744", "#8a8a8a"])
        ax.imshow(lay.road_map, cmap=cmap, vmin=-0.5, vmax=3.5, interpolation="nearest")
        title = f"JctNav {n}x{n}, junction at {lay.junction}"
    else:
        k = domain.context_index(context)
        r = domain.reward(k).reshape(n, n)
        cmap = colors.ListedColormap(["#b2182b", "#ef8a62", "#e0e0e0", "#2166ac"])
        norm = colors.BoundaryNorm([-10.5, -7.5, -2.5, 0.5, 1.5], 4)
        ax.imshow(r, cmap=cmap, norm=norm, interpolation="nearest")
        start = domain.initial(k).reshape(n, n) > 0
        ys, xs = np.nonzero(start)
        ax.scatter(xs, ys, marker="^", color="black", s=18, zorder=3)
        title = f"{domain.context_labels[k]}: reward -10 / -5 / 0 / +1"
    for rr in range(n):
        for cc in range(n):
            lab = int(lay.lane_map[rr, cc])
            if lab < NO_LANE and (rr in (1, n - 2) or cc in (1, n - 2)):
                ax.text(cc, rr, str(lab), ha="center", va="center", fontsize=5, color="white")
    if rollouts is not None:
        sel: list[int] = list(range(rollouts.n_episodes))
        if context is not None:
            k = domain.context_index(context)
            sel = [i for i in sel if rollouts.episode_contexts[i] == k]
        for i in sel:
            states, _ = rollouts.episode(i)
            ax.plot(states % n, states // n, color="black", lw=1.0, alpha=0.6)
    ax.set_xlim(-0.5, n - 0.5)
    ax.set_ylim(n - 0.5, -0.5)
    ax.set_title(title, fontsize=8)
    ax.set_xticks([])
    ax.set_yticks([])
    fig_out = ax.figure
    if path is not None:
        fig_out.savefig(os.fspath(path), format="png")  # type: ignore[union-attr]  # an Axes' figure
    return fig_out  # type: ignore[return-value]  # a Figure for axes made here or by the caller
