"""The grid layout shared by Taxi and GoalNav: Dietterich's 5x5 map, scaled to N x N.

Layout rule (deterministic, the same for every domain that uses it)
--------------------------------------------------------------------
Walls. Cell ``(r, c)`` of the N x N grid lies in block ``(5 r // N, 5 c // N)`` of
Dietterich's 5x5 map (gymnasium's ``Taxi`` map)::

    +---------+
    |R: | : :G|
    | : | : : |
    | : : : : |
    | | : | : |
    |Y| : |B: |
    +---------+

There is a wall between columns ``c`` and ``c + 1`` of row ``r`` exactly when the two
cells lie in different block columns and the 5x5 map has a wall between those block
columns in block row ``5 r // N``. At N = 5 this is the map itself; at N = 10 every wall
is two cells long, and so on. There are no horizontal walls (as in the 5x5 map), so
every cell can reach every other one. Sizes below 5 are refused.

Landmarks. The first four are placed as in the 5x5 map, scaled: R = (0, 0),
G = (0, N-1), Y = (N-1, 0), B = (N-1, ceil(3N/5)) (the first column of block column 3,
just east of the bottom wall, as B is at N = 5). Landmarks beyond the fourth are taken,
in row-major order, from the points of an m x m lattice, m = ceil(sqrt(k)), with
coordinates ``i (N-1) / (m-1)`` rounded half up, skipping cells already used (then from all cells
in row-major order, should the lattice run out). Names: R, G, Y, B, then the other
capital letters in alphabetical order (A, C, D, E, F, H, ...), 26 in all; beyond 26
landmarks, ``L26, L27, ...``.

Moves (``south, north, east, west``, gymnasium's action order). A move whose way is blocked
(the grid edge, or a wall for east/west) leaves the taxi where it is. With ``slip > 0``
(gymnasium's ``is_rainy``; slip 0.2 is its ``rainy_probability=0.8``), a move whose intended
direction is open goes there with probability ``1 - slip`` and to each of the two
perpendicular directions with ``slip / 2`` (a blocked perpendicular move stays put); a move
whose intended direction is blocked stays put with probability 1 (no lateral drift).
"""

from __future__ import annotations

import math

import numpy as np

from hmdp._errors import ModelError, ModelTypeError

__all__ = [
    "BASE_MAP",
    "MOVES",
    "check_int",
    "check_probability",
    "landmark_names",
    "landmarks",
    "move_outcomes",
    "render_map",
    "walls",
]

BASE_MAP: tuple[str, ...] = (
    "+---------+",
    "|R: | : :G|",
    "| : | : : |",
    "| : : : : |",
    "| | : | : |",
    "|Y| : |B: |",
    "+---------+",
)
_BASE = 5
# _BASE_WALL_EAST[r, c]: wall between columns c and c+1 of row r in the 5x5 map
_BASE_WALL_EAST = np.array(
    [[BASE_MAP[1 + r][2 * c + 2] == "|" for c in range(_BASE - 1)] for r in range(_BASE)]
)

MOVES: tuple[str, ...] = ("south", "north", "east", "west")
_DELTA = ((1, 0), (-1, 0), (0, 1), (0, -1))  # per move: (d_row, d_col)
_LATERAL = ((2, 3), (3, 2), (1, 0), (0, 1))  # per move: the two perpendicular moves
_FIRST_NAMES = ("R", "G", "Y", "B")
_LETTERS = _FIRST_NAMES + tuple(ch for ch in "ABCDEFGHIJKLMNOPQRSTUVWXYZ" if ch not in _FIRST_NAMES)


def check_int(value: object, name: str, lo: int, hi: int | None = None) -> int:
    """Validate an integer parameter in ``[lo, hi]``; raise our errors naming it."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ModelTypeError(f"{name} must be an integer; got {type(value).__name__} {value!r}")
    v = int(value)
    if v < lo or (hi is not None and v > hi):
        rng = f">= {lo}" if hi is None else f"in [{lo}, {hi}]"
        raise ModelError(f"{name} must be {rng}; got {v}")
    return v


def check_probability(value: object, name: str) -> float:
    """Validate a probability parameter in ``[0, 1]``."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ModelTypeError(f"{name} must be a number; got {type(value).__name__} {value!r}")
    v = float(value)
    if not 0.0 <= v <= 1.0:  # also refuses NaN
        raise ModelError(f"{name} must be a probability in [0, 1]; got {v!r}")
    return v


def _check_size(size: object) -> int:
    return check_int(size, "size", _BASE)


def walls(size: int = 5) -> np.ndarray:
    """Vertical walls of the N x N layout.

    Returns
    -------
    bool array, shape (N, N-1)
        ``out[r, c]`` is True when a wall separates ``(r, c)`` from ``(r, c + 1)``.
    """
    n = _check_size(size)
    block = (np.arange(n) * _BASE) // n  # [N] block index of each row / column
    differ = block[:-1] != block[1:]  # [N-1] the column boundary is a block boundary
    left = np.minimum(
        block[:-1], _BASE - 2
    )  # [N-1] block column west of each boundary (clipped where no boundary)
    return differ[None, :] & _BASE_WALL_EAST[block[:, None], left[None, :]]


def landmark_names(k: int) -> tuple[str, ...]:
    """Names of ``k`` landmarks: R, G, Y, B, A, C, D, ... (26 letters), then L26, L27, ..."""
    k = check_int(k, "terminals", 1)
    return tuple(_LETTERS[i] if i < len(_LETTERS) else f"L{i}" for i in range(k))


def landmarks(size: int = 5, terminals: int = 4) -> dict[str, tuple[int, int]]:
    """Landmark cells of the N x N layout, in landmark order (see the module docstring).

    Returns
    -------
    dict of str to (row, col)
    """
    n = _check_size(size)
    k = check_int(terminals, "terminals", 1, n * n)
    first = [(0, 0), (0, n - 1), (n - 1, 0), (n - 1, min(n - 1, -(-3 * n // 5)))]
    cells: list[tuple[int, int]] = []
    used: set[tuple[int, int]] = set()
    for cell in first[:k]:
        cells.append(cell)
        used.add(cell)
    if k > len(cells):
        m = max(2, math.isqrt(k - 1) + 1)  # ceil(sqrt(k))
        pts = sorted({(i * (n - 1) + (m - 1) // 2) // (m - 1) for i in range(m)})
        lattice = [(r, c) for r in pts for c in pts]
        everything = [(r, c) for r in range(n) for c in range(n)]
        for cell in lattice + everything:
            if len(cells) == k:
                break
            if cell not in used:
                cells.append(cell)
                used.add(cell)
    return dict(zip(landmark_names(k), cells, strict=True))


def render_map(size: int = 5, terminals: int = 4) -> list[str]:
    """Draw the layout as gymnasium draws Taxi's map (equal to it at size 5, 4 terminals).

    Single-letter landmarks are drawn by their letter, others (``L26``, ...) by ``*``.
    """
    n = _check_size(size)
    wall = walls(n)
    marks: dict[tuple[int, int], str] = {
        cell: (name if len(name) == 1 else "*") for name, cell in landmarks(n, terminals).items()
    }
    lines = ["+" + "-" * (2 * n - 1) + "+"]
    for r in range(n):
        chars = ["|"]
        for c in range(n):
            chars.append(marks.get((r, c), " "))
            chars.append("|" if c == n - 1 or wall[r, c] else ":")
        lines.append("".join(chars))
    lines.append(lines[0])
    return lines


def _target(
    row: np.ndarray, col: np.ndarray, move: int, wall: np.ndarray, n: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where ``move`` takes each ``(row, col)``, and whether it was blocked."""
    dr, dc = _DELTA[move]
    if dr == 1:
        blocked = row == n - 1
    elif dr == -1:
        blocked = row == 0
    elif dc == 1:
        blocked = (col == n - 1) | wall[row, np.minimum(col, n - 2)]
    else:
        blocked = (col == 0) | wall[row, np.maximum(col - 1, 0)]
    return np.where(blocked, row, row + dr), np.where(blocked, col, col + dc), blocked


def move_outcomes(
    row: np.ndarray, col: np.ndarray, move: int, slip: float, size: int
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Outcomes of a move from many cells at once.

    Parameters
    ----------
    row, col : int arrays, shape (n,)
        Cells the move starts from.
    move : int
        Index into :data:`MOVES`.
    slip : float
        Probability of a perpendicular move, split evenly (see the module docstring).
    size : int
        Grid size N.

    Returns
    -------
    list of (probability, new_row, new_col), each array of shape (n,)
        One outcome (slip 0) or three (intended, then the two perpendicular moves); the
        probabilities of the outcomes sum to 1 for every cell. Probabilities are computed
        as gymnasium computes them (lateral ``(1 - (1 - slip)) / 2``), so they are equal to
        its own bit for bit.
    """
    wall = walls(size)
    r1, c1, blocked = _target(row, col, move, wall, size)
    if slip == 0.0:
        return [(np.ones(row.shape), r1, c1)]
    forward = 1.0 - slip
    lateral = (1.0 - forward) / 2.0
    out = [(np.where(blocked, 1.0, forward), r1, c1)]
    for side in _LATERAL[move]:
        r2, c2, _ = _target(row, col, side, wall, size)
        out.append((np.where(blocked, 0.0, lateral), r2, c2))
    return out
