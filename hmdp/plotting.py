"""Pictures of values, policies and call structure on grid domains (PNG).

A *grid domain* is a :class:`~hmdp.FactoredSpace` with two variables for the cell,
``row`` and ``col`` by default (Taxi, GoalNav, JctNav). A function of the state
(values, a policy) is drawn on the grid after fixing the other variables
(``fixed={"passenger": "R", "destination": "G"}``) or, for values, reducing over
them (``reduce="max"``). Abstract subtask states (Nav(t) over ``(row, col)``) are
grid spaces too, so per-subtask pictures use the same functions.

Every function returns a :class:`matplotlib.figure.Figure` (built without pyplot,
so it is safe in scripts, threads and notebooks) and writes a PNG when given
``path=``. matplotlib is an optional extra (``pip install hmdp-chirl[plot]``),
imported on first use.

Functions
---------
- :func:`value_grid`, :func:`grid_walls`: the numbers behind the pictures (no matplotlib).
- :func:`plot_values`: a heat map of a value function, with walls and landmark labels.
- :func:`plot_policy`: greedy moves as arrows (other actions as text), optionally over a value map.
- :func:`plot_episode`: an executed episode's path, coloured by the active subtask.
- :func:`plot_call_stack`: the call stack over time (which subtask is active at each depth).
- :func:`plot_task_graph`: the task graph, children below parents.
- :func:`plot_subtask_values`, :func:`plot_solution`, :func:`solution_panels`: one value map
  per subtask of a hierarchical solution, each over its abstract states.
- :func:`plot_subtask_policy`: one subtask's policy (e.g. Nav(R)) as arrows.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Hashable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from hmdp._errors import ModelError, ModelTypeError
from hmdp._mdp import TabularMDP
from hmdp._space import FactoredSpace

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = [
    "MOVE_DIRECTIONS",
    "grid_walls",
    "plot_call_stack",
    "plot_episode",
    "plot_policy",
    "plot_solution",
    "plot_subtask_policy",
    "plot_subtask_values",
    "plot_task_graph",
    "plot_values",
    "solution_panels",
    "value_grid",
]

#: (d_row, d_col) of move actions recognised by name; anything else is drawn as text.
MOVE_DIRECTIONS: dict[str, tuple[int, int]] = {
    "north": (-1, 0),
    "south": (1, 0),
    "east": (0, 1),
    "west": (0, -1),
    "up": (-1, 0),
    "down": (1, 0),
    "right": (0, 1),
    "left": (0, -1),
    "n": (-1, 0),
    "s": (1, 0),
    "e": (0, 1),
    "w": (0, -1),
    "north_east": (-1, 1),
    "north_west": (-1, -1),
    "south_east": (1, 1),
    "south_west": (1, -1),
    "northeast": (-1, 1),
    "northwest": (-1, -1),
    "southeast": (1, 1),
    "southwest": (1, -1),
    "ne": (-1, 1),
    "nw": (-1, -1),
    "se": (1, 1),
    "sw": (1, -1),
    "up_right": (-1, 1),
    "up_left": (-1, -1),
    "down_right": (1, 1),
    "down_left": (1, -1),
    "stay": (0, 0),
    "noop": (0, 0),
}


def _mpl() -> tuple[Any, Any]:
    try:
        figure = importlib.import_module("matplotlib.figure")
        colors = importlib.import_module("matplotlib.colors")
    except ModuleNotFoundError as exc:
        raise ImportError(
            "hmdp.plotting needs matplotlib (the optional 'plot' extra): pip install 'hmdp-chirl[plot]'"
        ) from exc
    return figure, colors


def _space_of(obj: TabularMDP | FactoredSpace) -> FactoredSpace:
    if isinstance(obj, TabularMDP):
        return obj.space
    if isinstance(obj, FactoredSpace):
        return obj
    raise ModelTypeError(f"expected a TabularMDP or a FactoredSpace; got {type(obj).__name__}")


def _grid_shape(space: FactoredSpace, row: str, col: str) -> tuple[int, int]:
    for name in (row, col):
        if name not in space.names:
            raise ModelError(
                f"not a grid domain: no variable {name!r} (variables: {', '.join(space.names)}); "
                f"name the cell variables with row= and col="
            )
    return space.variable(row).size, space.variable(col).size


def _slice_mask(space: FactoredSpace, codes: np.ndarray, fixed: Mapping[str, Hashable] | None) -> np.ndarray:
    """Bool (S,): states whose fixed variables hold the given values."""
    mask = np.ones(codes.shape[0], dtype=bool)
    for name, value in (fixed or {}).items():
        mask &= codes[:, space.position(name)] == space.code(name, value)
    return mask


def _free_variables(
    space: FactoredSpace, row: str, col: str, fixed: Mapping[str, Hashable] | None
) -> list[str]:
    return [
        n
        for n in space.names
        if n not in (row, col) and n not in (fixed or {}) and space.variable(n).size > 1
    ]


def value_grid(
    space: TabularMDP | FactoredSpace,
    values: np.ndarray,
    *,
    fixed: Mapping[str, Hashable] | None = None,
    reduce: str = "max",
    row: str = "row",
    col: str = "col",
) -> np.ndarray:
    """Project a function of the state onto the (row, col) grid.

    Parameters
    ----------
    space : TabularMDP or FactoredSpace
        The states ``values`` is indexed by.
    values : float array, shape (S,)
        One number per state; NaN marks states to leave out (e.g. inactive ones).
    fixed : dict, optional
        ``variable -> value`` for variables to hold fixed.
    reduce : {"max", "min", "mean"}
        How to combine the states of one cell that differ in the other free variables.
    row, col : str
        Names of the cell variables.

    Returns
    -------
    float array, shape (n_rows, n_cols)
        NaN in cells with no (finite) state.
    """
    sp = _space_of(space)
    H, W = _grid_shape(sp, row, col)
    v = np.asarray(values, dtype=np.float64)
    if v.shape != (sp.size,):
        raise ModelError(f"values must have shape (S,) = ({sp.size},); got {v.shape}")
    if reduce not in ("max", "min", "mean"):
        raise ModelError(f"reduce must be 'max', 'min' or 'mean'; got {reduce!r}")
    codes = sp.decode()
    keep = _slice_mask(sp, codes, fixed) & np.isfinite(v)
    cell = codes[keep, sp.position(row)] * W + codes[keep, sp.position(col)]
    vals = v[keep]
    count = np.bincount(cell, minlength=H * W)
    if reduce == "mean":
        out = np.bincount(cell, weights=vals, minlength=H * W) / np.maximum(count, 1)
    elif reduce == "max":
        out = np.full(H * W, -np.inf)
        np.maximum.at(out, cell, vals)
    else:
        out = np.full(H * W, np.inf)
        np.minimum.at(out, cell, vals)
    out[count == 0] = np.nan
    return out.reshape(H, W)


def grid_walls(
    mdp: TabularMDP,
    *,
    fixed: Mapping[str, Hashable] | None = None,
    row: str = "row",
    col: str = "col",
    directions: Mapping[str, tuple[int, int]] | None = None,
) -> set[tuple[tuple[int, int], tuple[int, int]]]:
    """Walls between neighbouring cells, read off the model.

    A wall separates cells ``c`` and ``c + d`` (both on the grid) when the move in
    direction ``d`` (N, S, E or W) leaves the taxi in ``c`` with probability at least
    1/2 from every state of ``c`` in the slice ``fixed``.

    Returns
    -------
    set of ((row, col), (row, col))
        Unordered pairs of cells, each stored with the smaller cell first.
    """
    sp = mdp.space
    H, W = _grid_shape(sp, row, col)
    dirs = _move_actions(mdp.actions, directions)
    codes = sp.decode()
    in_slice = _slice_mask(sp, codes, fixed) & ~mdp.terminal
    pr, pc = sp.position(row), sp.position(col)
    cell = codes[:, pr] * W + codes[:, pc]
    T = mdp.transitions
    A = mdp.n_actions
    walls: set[tuple[tuple[int, int], tuple[int, int]]] = set()
    for a, (dr, dc) in dirs.items():
        if abs(dr) + abs(dc) != 1:
            continue
        # stay[s] = probability that action a keeps s in its cell
        rows = np.flatnonzero(in_slice) * A + a
        stay = np.zeros(sp.size)
        blocked = np.ones(H * W, dtype=bool)
        seen = np.zeros(H * W, dtype=bool)
        for s, r in zip(np.flatnonzero(in_slice), rows, strict=True):
            if not mdp.available[s, a]:
                continue
            lo, hi = T.indptr[r], T.indptr[r + 1]
            stay[s] = T.data[lo:hi][cell[T.indices[lo:hi]] == cell[s]].sum()
            seen[cell[s]] = True
            blocked[cell[s]] &= stay[s] >= 0.5
        for c in np.flatnonzero(blocked & seen):
            r0, c0 = divmod(int(c), W)
            r1, c1 = r0 + dr, c0 + dc
            if 0 <= r1 < H and 0 <= c1 < W:
                pair = tuple(sorted([(r0, c0), (r1, c1)]))
                walls.add(pair)  # type: ignore[arg-type]  # a sorted pair of two cells
    return walls


Walls = set[tuple[tuple[int, int], tuple[int, int]]]


def _resolve_walls(
    walls: TabularMDP | Walls | None,
    space: Any,
    fixed: Mapping[str, Hashable] | None,
    row: str,
    col: str,
    directions: Mapping[str, tuple[int, int]] | None,
) -> Walls | None:
    """Walls to draw: given, read off a given model, or read off ``space`` when it is a model."""
    if isinstance(walls, TabularMDP):
        names = set(walls.space.names)
        keep = {k: v for k, v in (fixed or {}).items() if k in names}
        return grid_walls(walls, fixed=keep, row=row, col=col, directions=directions)
    if walls is not None:
        return set(walls)
    if isinstance(space, TabularMDP):
        return grid_walls(space, fixed=fixed, row=row, col=col, directions=directions)
    return None


def _move_actions(
    actions: Sequence[str], directions: Mapping[str, tuple[int, int]] | None
) -> dict[int, tuple[int, int]]:
    table = dict(MOVE_DIRECTIONS)
    if directions:
        table.update({k.lower(): v for k, v in directions.items()})
    return {a: table[n.lower()] for a, n in enumerate(actions) if n.lower() in table}


def _new_axes(
    ax: Axes | None, grid: tuple[int, int] | None = None, size: tuple[float, float] | None = None
) -> Axes:
    if ax is not None:
        return ax
    figure, _ = _mpl()
    if size is None:
        H, W = grid if grid is not None else (5, 5)
        scale = min(1.0, 12.0 / max(H, W, 1))
        size = (max(3.0, W * scale + 1.5), max(3.0, H * scale + 0.8))
    fig = figure.Figure(figsize=size, dpi=100, layout="constrained")
    return fig.add_subplot()


def _finish(ax: Axes, path: str | os.PathLike[str] | None) -> Figure:
    fig = ax.figure
    if path is not None:
        fig.savefig(os.fspath(path), format="png")  # type: ignore[union-attr]  # an Axes' figure
    return fig  # type: ignore[return-value]  # always a Figure for axes made here or by the caller


def _draw_grid(
    ax: Axes,
    H: int,
    W: int,
    walls: set[tuple[tuple[int, int], tuple[int, int]]] | None,
    labels: Mapping[tuple[int, int], str] | None,
) -> None:
    ax.set_xlim(-0.5, W - 0.5)
    ax.set_ylim(H - 0.5, -0.5)
    ax.set_aspect("equal")
    ax.set_xticks(range(W)) if W <= 30 else ax.set_xticks([])
    ax.set_yticks(range(H)) if H <= 30 else ax.set_yticks([])
    ax.set_xlabel("col")
    ax.set_ylabel("row")
    lw = 3.0 if max(H, W) <= 15 else 1.5
    for (r0, c0), (r1, c1) in walls or ():
        if r0 == r1:  # vertical wall between (r, c0) and (r, c0 + 1)
            x = (c0 + c1) / 2
            ax.plot([x, x], [r0 - 0.5, r0 + 0.5], color="black", lw=lw, solid_capstyle="butt")
        else:
            y = (r0 + r1) / 2
            ax.plot([c0 - 0.5, c0 + 0.5], [y, y], color="black", lw=lw, solid_capstyle="butt")
    for (r, c), text in _cell_labels(labels).items():
        ax.text(
            c - 0.42, r - 0.42, str(text), ha="left", va="top", fontsize=9, fontweight="bold", color="crimson"
        )


def _heat_map(ax: Axes, grid: np.ndarray, cmap: str) -> None:
    """Draw ``grid`` ``(H, W)`` as a heat map (NaN cells blank) with a "value" colour bar."""
    im = ax.imshow(np.ma.masked_invalid(grid), cmap=cmap, origin="upper", interpolation="nearest")
    ax.figure.colorbar(im, ax=ax, shrink=0.8, label="value")  # type: ignore[union-attr]  # an Axes' figure


def _cell_labels(labels: Mapping[Any, Any] | None) -> dict[tuple[int, int], str]:
    """Labels as cell -> text; a mapping text -> cell (a domain's ``landmarks``) is inverted."""
    out: dict[tuple[int, int], str] = {}
    for k, v in (labels or {}).items():
        if isinstance(k, tuple):
            out[(int(k[0]), int(k[1]))] = str(v)
        elif isinstance(v, tuple) and len(v) == 2:
            out[(int(v[0]), int(v[1]))] = str(k)
        else:
            raise ModelTypeError(
                f"labels must map (row, col) -> text or text -> (row, col); got {k!r}: {v!r}"
            )
    return out


def plot_values(
    space: TabularMDP | FactoredSpace,
    values: np.ndarray,
    *,
    fixed: Mapping[str, Hashable] | None = None,
    reduce: str = "max",
    row: str = "row",
    col: str = "col",
    walls: TabularMDP | set[tuple[tuple[int, int], tuple[int, int]]] | None = None,
    labels: Mapping[tuple[int, int], str] | None = None,
    annotate: bool | None = None,
    cmap: str = "viridis",
    title: str | None = None,
    ax: Axes | None = None,
    path: str | os.PathLike[str] | None = None,
) -> Figure:
    """Heat map of a value function on the grid.

    Parameters
    ----------
    space : TabularMDP or FactoredSpace
        States of ``values``; with a TabularMDP, walls are read off the model.
    values : float array, shape (S,)
        NaN for states to leave out.
    fixed, reduce, row, col
        As for :func:`value_grid`.
    walls : TabularMDP or set of cell pairs, optional
        Walls to draw; by default those of ``space`` when it is a TabularMDP.
    labels : dict (row, col) -> str, optional
        Text in the corner of some cells (landmarks).
    annotate : bool, optional
        Write each cell's number; by default on grids up to 12 x 12.
    cmap, title, ax, path
        Colour map, title, axes to draw on (a new figure by default), PNG file to write.

    Returns
    -------
    matplotlib.figure.Figure
    """
    sp = _space_of(space)
    grid = value_grid(sp, values, fixed=fixed, reduce=reduce, row=row, col=col)
    H, W = grid.shape
    ax = _new_axes(ax, (H, W))
    _heat_map(ax, grid, cmap)
    if annotate is None:
        annotate = max(H, W) <= 12
    if annotate and np.isfinite(grid).any():
        lo, hi = np.nanmin(grid), np.nanmax(grid)
        for r in range(H):
            for c in range(W):
                if np.isfinite(grid[r, c]):
                    light = (grid[r, c] - lo) < 0.6 * (hi - lo + 1e-12)
                    ax.text(
                        c,
                        r + 0.25,
                        f"{grid[r, c]:.3g}",
                        ha="center",
                        va="center",
                        fontsize=7,
                        color="white" if light else "black",
                    )
    _draw_grid(ax, H, W, _resolve_walls(walls, space, fixed, row, col, None), labels)
    if title is None:
        shown = ", ".join(f"{k}={v}" for k, v in (fixed or {}).items())
        free = _free_variables(sp, row, col, fixed)
        title = (
            "values"
            + (f" ({shown})" if shown else "")
            + (f", {reduce} over {', '.join(free)}" if free else "")
        )
    ax.set_title(title, fontsize=10)
    return _finish(ax, path)


def plot_policy(
    space: TabularMDP | FactoredSpace,
    policy: np.ndarray | Sequence[Any],
    *,
    actions: Sequence[str] | None = None,
    fixed: Mapping[str, Hashable] | None = None,
    values: np.ndarray | None = None,
    row: str = "row",
    col: str = "col",
    directions: Mapping[str, tuple[int, int]] | None = None,
    walls: TabularMDP | set[tuple[tuple[int, int], tuple[int, int]]] | None = None,
    labels: Mapping[tuple[int, int], str] | None = None,
    cmap: str = "Blues",
    title: str | None = None,
    ax: Axes | None = None,
    path: str | os.PathLike[str] | None = None,
) -> Figure:
    """Greedy policy on the grid: arrows for moves, text for other actions.

    Parameters
    ----------
    space : TabularMDP or FactoredSpace
        States the policy is indexed by.
    policy : int array (S,), float array (S, A), or sequence of action names (S,)
        Action index (into ``actions``), probabilities (the most likely action is drawn)
        or action names; ``-1`` / ``None`` for states without a choice (not drawn).
    actions : sequence of str, optional
        Action names for an index policy; ``mdp.actions`` by default. A subtask's
        children (``"north"``, ``"Nav(R)"``, ``"pickup"``) work the same way.
    fixed : dict, optional
        Values of every variable other than ``row`` and ``col`` of size > 1 (a policy
        cannot be reduced over a free variable).
    values : float array (S,), optional
        Drawn underneath as a heat map.
    directions : dict name -> (d_row, d_col), optional
        Extra move names; :data:`MOVE_DIRECTIONS` are known.
    walls, labels, cmap, title, ax, path
        As for :func:`plot_values`.

    Returns
    -------
    matplotlib.figure.Figure
    """
    sp = _space_of(space)
    H, W = _grid_shape(sp, row, col)
    free = _free_variables(sp, row, col, fixed)
    if free:
        raise ModelError(f"plot_policy needs fixed values for {', '.join(free)} (pass fixed={{...}})")
    names = _policy_names(
        sp,
        policy,
        actions if actions is not None else (space.actions if isinstance(space, TabularMDP) else None),
    )
    ax = _new_axes(ax, (H, W))
    if values is not None:
        _heat_map(ax, value_grid(sp, values, fixed=fixed, row=row, col=col), cmap)
    table = dict(MOVE_DIRECTIONS)
    if directions:
        table.update({k.lower(): v for k, v in directions.items()})
    codes = sp.decode()
    idx = np.flatnonzero(_slice_mask(sp, codes, fixed))
    pr, pc = sp.position(row), sp.position(col)
    xs, ys, us, vs = [], [], [], []
    for s in idx:
        name = names[s]
        if name is None:
            continue
        r, c = int(codes[s, pr]), int(codes[s, pc])
        d = table.get(name.lower())
        if d is None:
            ax.text(c, r, name, ha="center", va="center", fontsize=7, color="darkred", fontweight="bold")
        elif d == (0, 0):
            ax.plot([c], [r], marker="o", color="black", ms=4)
        else:
            xs.append(c)
            ys.append(r)
            us.append(d[1])
            vs.append(d[0])  # data coordinates; the row axis points down
    if xs:
        ax.quiver(
            xs,
            ys,
            us,
            vs,
            angles="xy",
            scale_units="xy",
            scale=2.2,
            pivot="middle",
            width=0.006,
            color="black",
        )
    _draw_grid(ax, H, W, _resolve_walls(walls, space, fixed, row, col, directions), labels)
    if title is None:
        shown = ", ".join(f"{k}={v}" for k, v in (fixed or {}).items())
        title = "policy" + (f" ({shown})" if shown else "")
    ax.set_title(title, fontsize=10)
    return _finish(ax, path)


def _policy_names(space: FactoredSpace, policy: Any, actions: Sequence[str] | None) -> list[str | None]:
    S = space.size
    if isinstance(policy, np.ndarray) and policy.dtype.kind in "f" and policy.ndim == 2:
        if policy.shape[0] != S:
            raise ModelError(f"policy probabilities must have shape (S, A) with S = {S}; got {policy.shape}")
        policy = np.where(
            np.isfinite(policy).all(axis=1), np.argmax(np.nan_to_num(policy, nan=-1.0), axis=1), -1
        )
    arr = policy if isinstance(policy, np.ndarray) else np.asarray(policy, dtype=object)
    if arr.shape != (S,):
        raise ModelError(f"policy must have shape (S,) = ({S},) or (S, A); got {arr.shape}")
    out: list[str | None] = []
    for p in arr.tolist():
        if p is None or (isinstance(p, (int, np.integer)) and not isinstance(p, bool) and p < 0):
            out.append(None)
        elif isinstance(p, str):
            out.append(p)
        elif isinstance(p, (int, np.integer)) and not isinstance(p, bool):
            if actions is None:
                raise ModelTypeError("an index policy needs action names: pass actions=[...]")
            if p >= len(actions):
                raise ModelError(f"policy action {p} out of range [0, {len(actions)})")
            out.append(actions[int(p)])
        else:
            raise ModelTypeError(f"policy entries must be action indices or names; got {p!r}")
    return out


def _subtask_colours(names: Sequence[str]) -> dict[str, Any]:
    _, colors = _mpl()
    cmap = importlib.import_module("matplotlib").colormaps["tab10" if len(names) <= 10 else "tab20"]
    return {n: colors.to_hex(cmap(i % cmap.N)) for i, n in enumerate(names)}


def plot_episode(
    episode: Any,
    *,
    mdp: TabularMDP | None = None,
    level: int = -1,
    row: str = "row",
    col: str = "col",
    walls: TabularMDP | set[tuple[tuple[int, int], tuple[int, int]]] | None = None,
    labels: Mapping[tuple[int, int], str] | None = None,
    title: str | None = None,
    ax: Axes | None = None,
    path: str | os.PathLike[str] | None = None,
) -> Figure:
    """Draw an executed episode's path on the grid, each step coloured by its active subtask.

    Parameters
    ----------
    episode : hmdp.execution.Episode
        Anything with ``states`` (State per step, one more than actions when the final
        state is included), ``actions`` and ``stacks`` (subtask names, root first, per step).
    mdp : TabularMDP, optional
        Used for walls.
    level : int
        Which stack entry colours a step: ``-1`` (default) the innermost subtask, ``1`` the
        root's child, and so on.
    row, col, walls, labels, title, ax, path
        As for :func:`plot_values`.

    Returns
    -------
    matplotlib.figure.Figure
    """
    states = list(episode.states)
    stacks = list(episode.stacks)
    if not states:
        raise ModelError("plot_episode: the episode has no states")
    sp = states[0].space
    H, W = _grid_shape(sp, row, col)
    if ax is None:  # room on the right for the legend
        scale = min(1.0, 12.0 / max(H, W, 1))
        ax = _new_axes(None, size=(max(3.0, W * scale + 1.5) + 2.0, max(3.0, H * scale + 0.8)))
    colour = _subtask_colours(_stack_names(stacks))
    pts = np.array([(getattr(s, col), getattr(s, row)) for s in states], dtype=np.float64)
    # small offsets so that repeated visits to a cell stay visible
    jitter = np.linspace(-0.18, 0.18, len(states)) if len(states) > 1 else np.zeros(1)
    pts_j = pts + np.stack([jitter, jitter], axis=1)
    drawn: set[str] = set()
    for t in range(min(len(stacks), len(states) - 1)):
        name = _level_name(stacks[t], level)
        (x0, y0), (x1, y1) = pts_j[t], pts_j[t + 1]
        if (x0, y0) == (x1, y1) or pts[t].tolist() == pts[t + 1].tolist():
            ax.plot(
                [x0],
                [y0],
                marker="*",
                ms=10,
                color=colour[name],
                zorder=3,
                label=None if name in drawn else name,
            )
            label = episode.actions[t] if t < len(episode.actions) else ""
            ax.annotate(
                str(label),
                (x0, y0),
                textcoords="offset points",
                xytext=(5, 5),
                fontsize=7,
                color=colour[name],
            )
        else:
            ax.annotate(
                "",
                xy=(x1, y1),
                xytext=(x0, y0),
                arrowprops={"arrowstyle": "->", "color": colour[name], "lw": 1.8},
                zorder=2,
            )
            if name not in drawn:
                ax.plot([], [], color=colour[name], lw=2, label=name)
        drawn.add(name)
    ax.plot(
        [pts_j[0, 0]], [pts_j[0, 1]], marker="o", ms=9, mfc="none", mec="black", color="black", label="start"
    )
    ax.plot(
        [pts_j[-1, 0]], [pts_j[-1, 1]], marker="s", ms=9, mfc="none", mec="black", color="black", label="end"
    )
    _draw_grid(ax, H, W, _resolve_walls(walls, mdp, None, row, col, None), labels)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    if title is None:
        total = float(np.sum(episode.rewards)) if len(episode.rewards) else 0.0
        title = f"episode: {len(episode.actions)} steps, return {total:g}"
    ax.set_title(title, fontsize=10)
    return _finish(ax, path)


def _stack_names(stacks: Sequence[Sequence[str]]) -> list[str]:
    """Subtask names in order of first appearance, root first (the colour order of every picture)."""
    names: list[str] = []
    for st in stacks:
        for n in st:
            if n not in names:
                names.append(n)
    return names


def _level_name(stack: Sequence[str], level: int) -> str:
    if not stack:
        return "?"
    if level >= len(stack):
        return stack[-1]
    return stack[level]


def plot_call_stack(
    episode: Any,
    *,
    title: str | None = None,
    ax: Axes | None = None,
    path: str | os.PathLike[str] | None = None,
) -> Figure:
    """Draw the call stack over time: one row per depth, a coloured bar per call.

    Parameters
    ----------
    episode : hmdp.execution.Episode
        Anything with ``stacks`` (subtask names, root first, per step) and ``actions``.
    title, ax, path
        Title, axes to draw on, PNG file to write.

    Returns
    -------
    matplotlib.figure.Figure
    """
    stacks = [tuple(s) for s in episode.stacks]
    if not stacks:
        raise ModelError("plot_call_stack: the episode has no steps")
    # a frame id per (step, depth): the Episode's call ids when present, else the stack prefix
    ids = getattr(episode, "call_ids", None)
    frames = (
        [tuple(i) for i in ids]
        if ids is not None
        else [tuple(st[: d + 1] for d in range(len(st))) for st in stacks]
    )
    depth = max(len(s) for s in stacks)
    names = _stack_names(stacks)
    colour = _subtask_colours(names)
    n_steps = len(stacks)
    ax = _new_axes(ax, size=(min(16.0, 2.5 + 0.25 * n_steps), 1.2 + 0.6 * (depth + 1)))
    for d in range(depth):
        t = 0
        while t < n_steps:
            if len(stacks[t]) <= d:
                t += 1
                continue
            u = t + 1
            while u < n_steps and len(frames[u]) > d and frames[u][d] == frames[t][d]:
                u += 1
            name = stacks[t][d]
            ax.broken_barh([(t, u - t)], (d - 0.4, 0.8), facecolors=colour[name], edgecolors="white")
            if u - t >= max(2, n_steps // 40):
                ax.text((t + u) / 2, d, name, ha="center", va="center", fontsize=7)
            t = u
    for t, a in enumerate(episode.actions):
        if n_steps <= 60:
            ax.text(t + 0.5, depth - 0.45, str(a), rotation=90, ha="center", va="top", fontsize=6)
    ax.set_ylim(depth + 0.35 if n_steps <= 60 else depth - 0.4, -0.6)
    ax.set_xlim(0, n_steps)
    ax.set_yticks(range(depth))
    ax.set_yticklabels(["root"] + [f"depth {d}" for d in range(1, depth)])
    ax.set_xlabel("primitive step")
    handles = [ax.bar(0, 0, color=colour[n], label=n) for n in names]
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    ax.set_title(title or "call stack", fontsize=10)
    return _finish(ax, path)


def plot_task_graph(
    graph: Any,
    *,
    title: str | None = None,
    ax: Axes | None = None,
    path: str | os.PathLike[str] | None = None,
) -> Figure:
    """Draw the task graph: root on top, children below their parents, primitives at the bottom.

    Parameters
    ----------
    graph : hmdp.taskgraph.TaskGraph or networkx.DiGraph
        A task graph (drawn through ``graph.to_networkx()``) or a DiGraph with parent -> child edges.
    title, ax, path
        Title, axes to draw on, PNG file to write.

    Returns
    -------
    matplotlib.figure.Figure
    """
    import networkx as nx

    G = graph.to_networkx() if hasattr(graph, "to_networkx") else graph
    if not isinstance(G, nx.DiGraph):
        raise ModelTypeError(
            f"plot_task_graph needs a TaskGraph or a networkx.DiGraph; got {type(graph).__name__}"
        )
    roots = [n for n in G.nodes if G.in_degree(n) == 0]
    depth: dict[Any, int] = {}
    for n in nx.topological_sort(G):  # longest path from a root: parents strictly above children
        preds = list(G.predecessors(n))
        depth[n] = 0 if not preds else 1 + max(depth[p] for p in preds)
    sinks = [n for n in G.nodes if G.out_degree(n) == 0]
    bottom = max(depth.values(), default=0)
    for n in sinks:
        depth[n] = bottom
    layers: dict[int, list[Any]] = {}
    for n, d in depth.items():
        layers.setdefault(d, []).append(n)
    pos: dict[Any, tuple[float, float]] = {}
    for d, members in layers.items():
        # keep the order of a depth-first walk from the roots, so siblings sit together
        rank = (
            {n: i for i, n in enumerate(nx.dfs_preorder_nodes(G, source=roots[0]))} if len(roots) == 1 else {}
        )
        members.sort(key=lambda n: (rank.get(n, len(rank)), str(n)))
        k = len(members)
        for i, n in enumerate(members):
            pos[n] = ((i + 0.5) / k, -float(d))
    widest = max(len(m) for m in layers.values())
    ax = _new_axes(ax, size=(max(5.0, 1.3 * widest), 1.2 + 1.3 * (bottom + 1)))
    for u, v in G.edges:
        (x0, y0), (x1, y1) = pos[u], pos[v]
        ax.annotate(
            "",
            xy=(x1, y1 + 0.18),
            xytext=(x0, y0 - 0.18),
            arrowprops={"arrowstyle": "->", "color": "gray", "lw": 1.0, "shrinkA": 0, "shrinkB": 0},
        )
    for n, (x, y) in pos.items():
        primitive = G.out_degree(n) == 0
        ax.text(
            x,
            y,
            str(n),
            ha="center",
            va="center",
            fontsize=8,
            bbox={
                "boxstyle": "round,pad=0.3" if not primitive else "square,pad=0.25",
                "fc": "white" if primitive else "lightsteelblue",
                "ec": "black",
            },
        )
    ax.set_xlim(-0.05, 1.05)
    ax.set_ylim(-bottom - 0.5, 0.5)
    ax.axis("off")
    ax.set_title(title or "task graph", fontsize=10)
    return _finish(ax, path)


def plot_subtask_values(
    panels: Mapping[str, tuple[TabularMDP | FactoredSpace, np.ndarray]],
    *,
    fixed: Mapping[str, Mapping[str, Hashable]] | None = None,
    walls: TabularMDP | set[tuple[tuple[int, int], tuple[int, int]]] | None = None,
    labels: Mapping[tuple[int, int], str] | None = None,
    reduce: str = "max",
    row: str = "row",
    col: str = "col",
    ncols: int = 4,
    path: str | os.PathLike[str] | None = None,
) -> Figure:
    """One value map per subtask, side by side.

    Parameters
    ----------
    panels : dict name -> (space, values)
        For each subtask, the space its values are indexed by (its abstract space or the
        full one) and the values ``(S_i,)``, NaN on inactive states.
    fixed : dict name -> dict, optional
        Per-subtask slice of the variables other than row and col.
    walls : TabularMDP or set of cell pairs, optional
        Walls drawn on every panel (read once from the flat model).
    labels, reduce, row, col
        As for :func:`plot_values`.
    ncols : int
        Panels per row.
    path : str, optional
        PNG file to write.

    Returns
    -------
    matplotlib.figure.Figure
    """
    if not panels:
        raise ModelError("plot_subtask_values: no panels")
    figure, _ = _mpl()
    n = len(panels)
    ncols = max(1, min(ncols, n))
    nrows = -(-n // ncols)
    fig = figure.Figure(figsize=(4.2 * ncols, 3.6 * nrows), dpi=100, layout="constrained")
    axes = np.atleast_1d(fig.subplots(nrows, ncols)).ravel()
    wall_set = grid_walls(walls, row=row, col=col) if isinstance(walls, TabularMDP) else walls
    for ax, (name, (space, values)) in zip(axes, panels.items(), strict=False):
        plot_values(
            space,
            values,
            fixed=(fixed or {}).get(name),
            reduce=reduce,
            row=row,
            col=col,
            walls=wall_set if wall_set is not None else set(),
            labels=labels,
            title=name,
            ax=ax,
        )
    for ax in axes[n:]:
        ax.axis("off")
    if path is not None:
        fig.savefig(os.fspath(path), format="png")
    return fig


# ---- hierarchical solutions -------------------------------------------------------------------------
def _contexts(solution: Any) -> tuple[FactoredSpace, list[tuple[tuple[str, ...], Any, FactoredSpace]]]:
    """(full space, [(path, subtask solution, abstract space)]) of a solve_hierarchy result or a saved one."""
    from hmdp.abstraction._projection import Projection

    sols = getattr(solution, "solutions", None)
    if not isinstance(sols, Mapping) or not sols:
        raise ModelTypeError(
            "expected a hierarchical solution (solve_hierarchy or load_solution); "
            f"got {type(solution).__name__}"
        )
    full: Any = getattr(solution, "space", None)
    out: list[tuple[tuple[str, ...], Any, FactoredSpace]] = []
    for path, sol in sols.items():
        proj = getattr(sol, "projection", None)
        if proj is None:
            if not isinstance(full, FactoredSpace):
                raise ModelTypeError("a saved solution needs its .space")
            proj = Projection(full, list(sol.abstraction))
        full = proj.full
        out.append((tuple(path), sol, proj.space))
    return full, out


def _pick(contexts: list[tuple[tuple[str, ...], Any, FactoredSpace]], key: str | tuple[str, ...]) -> Any:
    for path, sol, space in contexts:
        if path == key or (isinstance(key, str) and path[-1] == key):
            return path, sol, space
    raise ModelError(
        f"no subtask solution for {key!r}; contexts: {', '.join(' > '.join(p) for p, _, _ in contexts)}"
    )


def _abstract_values(sol: Any, space: FactoredSpace) -> np.ndarray:
    """Spread a subtask solution's values over its abstract space ``(space.size,)``, NaN where inactive."""
    vals = np.full(space.size, np.nan)
    vals[np.asarray(sol.states, dtype=np.int64)] = np.asarray(sol.values, dtype=np.float64)
    return vals


def solution_panels(
    solution: Any, subtasks: Sequence[str | tuple[str, ...]] | None = None
) -> dict[str, tuple[FactoredSpace, np.ndarray]]:
    """Per-subtask values over each subtask's abstract space, for :func:`plot_subtask_values`.

    Parameters
    ----------
    solution : HierarchySolution or SavedSolution
        A :func:`~hmdp.solvers.solve_hierarchy` result or a :func:`~hmdp.io.load_solution` one.
    subtasks : sequence of names or paths, optional
        Which subtasks (a name picks its first calling context); all contexts by default.

    Returns
    -------
    dict name -> (abstract space, values (n_abstract,) with NaN on inactive states)
    """
    _, contexts = _contexts(solution)
    chosen = contexts if subtasks is None else [_pick(contexts, k) for k in subtasks]
    out: dict[str, tuple[FactoredSpace, np.ndarray]] = {}
    for path, sol, space in chosen:
        vals = _abstract_values(sol, space)
        label = path[-1] if sum(1 for p, _, _ in chosen if p[-1] == path[-1]) == 1 else " > ".join(path)
        out[label] = (space, vals)
    return out


def plot_solution(
    solution: Any,
    *,
    subtasks: Sequence[str | tuple[str, ...]] | None = None,
    fixed: Mapping[str, Mapping[str, Hashable]] | None = None,
    walls: TabularMDP | set[tuple[tuple[int, int], tuple[int, int]]] | None = None,
    labels: Mapping[tuple[int, int], str] | None = None,
    reduce: str = "max",
    ncols: int = 4,
    path: str | os.PathLike[str] | None = None,
) -> Figure:
    """One value map per subtask of a hierarchical solution (each over its abstract states).

    Parameters
    ----------
    solution : HierarchySolution or SavedSolution
    subtasks : sequence of names or paths, optional
        Which panels; every calling context by default.
    fixed : dict panel name -> dict, optional
        Slices of the kept variables other than row and col (Get keeps ``passenger``);
        otherwise ``reduce`` combines them.
    walls, labels, reduce, ncols, path
        As for :func:`plot_subtask_values`.

    Returns
    -------
    matplotlib.figure.Figure
    """
    panels = solution_panels(solution, subtasks)
    return plot_subtask_values(
        panels, fixed=fixed, walls=walls, labels=labels, reduce=reduce, ncols=ncols, path=path
    )


def plot_subtask_policy(
    solution: Any,
    subtask: str | tuple[str, ...],
    *,
    fixed: Mapping[str, Hashable] | None = None,
    show_values: bool = True,
    walls: TabularMDP | set[tuple[tuple[int, int], tuple[int, int]]] | None = None,
    labels: Mapping[tuple[int, int], str] | None = None,
    directions: Mapping[str, tuple[int, int]] | None = None,
    ax: Axes | None = None,
    path: str | os.PathLike[str] | None = None,
) -> Figure:
    """Draw a subtask's policy over its abstract states: moves as arrows, other children as text.

    Parameters
    ----------
    solution : HierarchySolution or SavedSolution
    subtask : str or path
        The subtask (a name picks its first calling context), e.g. ``"Nav(R)"``.
    fixed : dict, optional
        Values of kept variables other than row and col.
    show_values : bool
        Draw the subtask's values underneath.
    walls, labels, directions, ax, path
        As for :func:`plot_policy`.

    Returns
    -------
    matplotlib.figure.Figure
    """
    _, contexts = _contexts(solution)
    p, sol, space = _pick(contexts, subtask)
    states = np.asarray(sol.states, dtype=np.int64)
    pol = np.full(space.size, -1, dtype=np.int64)
    pol[states] = np.asarray(sol.policy, dtype=np.int64)
    vals = _abstract_values(sol, space) if show_values else None
    return plot_policy(
        space,
        pol,
        actions=list(sol.children),
        fixed=fixed,
        values=vals,
        directions=directions,
        walls=walls if walls is not None else set(),
        labels=labels,
        title=f"{' > '.join(p)}: policy",
        ax=ax,
        path=path,
    )
