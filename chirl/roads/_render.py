"""Headless top-down rendering of a highway-env road and its traffic, ego-centric and heading up.

The image convention of :mod:`chirl.roads` (see :mod:`chirl.roads._dataset` for the layout):
256 x 256 RGB uint8, 4 pixels per metre (the image spans 64 m), the ego vehicle at the continuous
pixel point (row 208, col 128) and heading up (towards row 0). The ego's reference point lies on the
image's vertical centre line, the boundary between grid columns 31 and 32; points on a cell boundary
belong to the cell below / to the right (:func:`pixel_to_cell`), so the ego cell is (52, 32).

World coordinates are highway-env's screen coordinates: x to the right, y down (``WorldSurface``
maps (x, y) to pixel (col, row) without a flip). Roads of the intersection scene are axis aligned,
so the ego's initial heading is a whole number k of quarter turns from "up", and the view is made
exact by drawing the world unrotated and turning the array with ``np.rot90(image, k)``: one
counter-clockwise quarter turn maps a displacement (dx, dy) to (dy, -dx), which takes a heading
east (1, 0) to up (0, -1).

highway-env's ``RoadGraphics.display`` fills everything grey and draws only the lane markings, so
road and off-road look alike. Here the off-road ground is :data:`OFFROAD` (dark green), each lane's
ground is filled in :data:`ROAD` (grey) from its own geometry sampled every 0.5 m, then the
markings (highway-env's ``LaneGraphics``) and the vehicles (its ``VehicleGraphics``: the ego green,
others yellow / blue) go on top.

``env.render()`` gave black frames headless here; drawing onto our own ``WorldSurface`` works once
``SDL_VIDEODRIVER=dummy`` is set before pygame is imported and the display is initialised with a
1 x 1 mode. :func:`init_pygame` does that once per process.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from .._errors import RoadsError

__all__ = [
    "EGO_PIXEL",
    "IMAGE_SIZE",
    "OFFROAD",
    "PIXELS_PER_METRE",
    "ROAD",
    "ego_frame_pixels",
    "init_pygame",
    "pixel_to_cell",
    "quarter_turns",
    "render_topdown",
]

IMAGE_SIZE = 256
"""Side of the square image [px]."""
PIXELS_PER_METRE = 4.0
"""Image scale [px / m]; with 4 px per cell this is 1 m per cell."""
EGO_PIXEL = (208.0, 128.0)
"""Continuous (row, col) pixel point of the ego vehicle's reference point in every image."""
CELL_PIXELS = 4
"""Side of one grid cell [px]."""
OFFROAD = (34, 92, 34)
"""RGB of off-road ground."""
ROAD = (100, 100, 100)
"""RGB of lane ground (highway-env's grey)."""

_BOUNDARY_EPS = 1e-3  # [px] a point on a cell boundary (up to float noise) goes to the cell below / right
_GROUND_STEP = 0.5  # [m] sampling of a lane's edges when its ground polygon is filled

_pygame: Any = None


def init_pygame() -> Any:
    """Set pygame up for headless drawing (once per process) and return the module.

    Returns
    -------
    module
        :mod:`pygame`, imported after ``SDL_VIDEODRIVER=dummy`` with a 1 x 1 display mode set.

    Raises
    ------
    RoadsError
        If pygame cannot be imported or its dummy display cannot be opened.
    """
    global _pygame
    if _pygame is not None:
        return _pygame
    # The dummy driver must be chosen before pygame is first imported; an explicit choice by the
    # user (e.g. a real display for debugging) is kept.
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    try:
        import pygame

        pygame.display.init()
        pygame.display.set_mode((1, 1))
    except Exception as exc:  # pygame raises its own error kinds; ours names the cause
        raise RoadsError(f"could not start headless pygame for rendering: {exc!r}") from exc
    _pygame = pygame
    return pygame


def quarter_turns(heading: float) -> int:
    """Count the counter-clockwise quarter turns k that bring a heading to "up".

    Parameters
    ----------
    heading : float
        Heading [rad] in world (screen) coordinates: 0 is east (+x), pi/2 is south (+y).

    Returns
    -------
    int
        k in {0, 1, 2, 3} with ``np.rot90(image, k)`` turning the heading to up (-y).

    Raises
    ------
    RoadsError
        If the heading is more than 1e-6 rad from a multiple of 90 degrees (the rotation by
        ``np.rot90`` would not be exact).
    """
    turns = (float(heading) + np.pi / 2) / (np.pi / 2)
    k = round(turns)
    if abs(turns - k) * np.pi / 2 > 1e-6:
        raise RoadsError(
            f"ego heading {heading!r} rad is not axis aligned; the view turns by multiples of 90 degrees"
        )
    return k % 4


def _rotate(d: np.ndarray, k: int) -> np.ndarray:
    """Apply k counter-clockwise quarter turns to displacements ``d`` (..., 2) of (dx, dy)."""
    out = np.array(d, dtype=np.float64, copy=True)
    for _ in range(k % 4):
        out = np.stack([out[..., 1], -out[..., 0]], axis=-1)
    return out


def ego_frame_pixels(points: np.ndarray, origin: np.ndarray, k: int, *, mirror: bool = False) -> np.ndarray:
    """Continuous image coordinates of world points in the view of an ego at ``origin``.

    Parameters
    ----------
    points : np.ndarray
        (T, 2) world positions (x, y) [m].
    origin : np.ndarray
        (2,) world position of the ego when the image was taken [m].
    k : int
        Quarter turns from :func:`quarter_turns` of the ego's heading then.
    mirror : bool
        Mirror left-right about the image's vertical centre line (the left-hand traffic transform:
        col -> 256 - col in continuous pixel coordinates, i.e. pixel column p -> 255 - p).

    Returns
    -------
    np.ndarray
        (T, 2) float64 continuous (row, col) pixel coordinates; the origin maps to :data:`EGO_PIXEL`.
    """
    d = _rotate(np.asarray(points, dtype=np.float64) - np.asarray(origin, dtype=np.float64), k)
    rows = EGO_PIXEL[0] + PIXELS_PER_METRE * d[:, 1]
    cols = EGO_PIXEL[1] + PIXELS_PER_METRE * d[:, 0]
    if mirror:
        cols = IMAGE_SIZE - cols
    return np.stack([rows, cols], axis=1)


def pixel_to_cell(pixels: np.ndarray) -> np.ndarray:
    """Grid cells of continuous pixel points.

    Parameters
    ----------
    pixels : np.ndarray
        (T, 2) continuous (row, col) pixel coordinates.

    Returns
    -------
    np.ndarray
        (T, 2) int64 (row, col) cells, ``floor(p / 4)``; a point within 1e-3 px below a cell boundary
        counts as on it, so float noise on the ego's centre line does not flip its column.
    """
    return np.floor((np.asarray(pixels, dtype=np.float64) + _BOUNDARY_EPS) / CELL_PIXELS).astype(np.int64)


def _lane_ground(pygame: Any, lane: Any, surface: Any) -> None:
    """Fill the ground of one lane (its full width) in :data:`ROAD`."""
    length = float(lane.length)
    n = max(int(np.ceil(length / _GROUND_STEP)), 1) + 1
    longis = np.linspace(0.0, length, n)
    left = [surface.vec2pix(lane.position(s, -0.5 * lane.width_at(s))) for s in longis]
    right = [surface.vec2pix(lane.position(s, 0.5 * lane.width_at(s))) for s in longis]
    pygame.draw.polygon(surface, ROAD, left + right[::-1], 0)


def render_topdown(road: Any, origin: np.ndarray, k: int, *, vehicles: bool = True) -> np.ndarray:
    """Draw the ego-centric, heading-up top-down image of a road and its traffic.

    Parameters
    ----------
    road : highway_env.road.road.Road
        The road (lane network and vehicles) to draw.
    origin : np.ndarray
        (2,) world position (x, y) [m] of the ego vehicle; it lands on :data:`EGO_PIXEL`.
    k : int
        Quarter turns (:func:`quarter_turns`) of the ego's heading; the image is turned so that the
        heading points up.
    vehicles : bool
        Draw the vehicles (ego included); False gives the bare road.

    Returns
    -------
    np.ndarray
        (256, 256, 3) uint8 RGB image, row 0 at the top.
    """
    pygame = init_pygame()
    from highway_env.road.graphics import LaneGraphics, RoadGraphics, WorldSurface

    size = IMAGE_SIZE
    # The unrotated window must hold the ego where one counter-clockwise turn less would put it:
    # invert F -> U per turn, (x_f, y_f) -> (size - y_f, x_f), k times from the final point.
    x, y = EGO_PIXEL[1], EGO_PIXEL[0]
    for _ in range(k % 4):
        x, y = size - y, x
    surface = WorldSurface((size, size), 0, pygame.Surface((size, size)))
    surface.scaling = PIXELS_PER_METRE
    surface.centering_position = [x / size, y / size]
    surface.move_display_window_to(np.asarray(origin, dtype=np.float64))
    surface.fill(OFFROAD)
    network = road.network
    for _from, tos in network.graph.items():
        for _to, lanes in tos.items():
            for lane in lanes:
                _lane_ground(pygame, lane, surface)
    for _from, tos in network.graph.items():
        for _to, lanes in tos.items():
            for i, lane in enumerate(lanes):
                if (_from, _to, i) not in network.reversed_lane_indices:
                    LaneGraphics.display(lane, surface)
    if vehicles:
        RoadGraphics.display_traffic(road, surface, offscreen=True)
    # surfarray indexes (x, y); transpose to (row, col).
    image = pygame.surfarray.array3d(surface).transpose(1, 0, 2)
    return np.ascontiguousarray(np.rot90(image, k), dtype=np.uint8)
