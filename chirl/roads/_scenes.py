"""Driving scenes and demonstrations from highway-env's four-way intersection.

Simulator: highway-env's ``intersection-v2`` (its ``ConnectedLaneIntersectionEnv``, made directly,
with a vectorised closest-lane search, :class:`_ClosestLane`, that finds the same lanes): a four-way
junction of two-way roads (one 4 m lane each way, right-hand traffic), access roads 100 m long, and
its own traffic of IDM vehicles on planned routes that yield by lane priority
(:class:`highway_env.road.regulation.RegulatedRoad`). Per scene the environment is reset with a
scene seed, its agent vehicle is taken off, and the ego is highway-env's IDM vehicle (the
simulator's own controller: IDM speed, lane keeping, yielding at the junction) placed on approach
``o{c}`` (c = 0 south, 1 west, 2 north, 3 east; chosen at random) with a route planned to its exit.
The junction's lane graph fixes the exits:
from approach c, ``o{c+1}`` is the left turn TL, ``o{c-1}`` the right turn TR and ``o{c+2}``
straight on ST (indices mod 4; checked from the geometry by the tests: a TL path leaves the view on
its left border, TR on the right, ST at the top).

- Junction scenes (TL, TR, ST): the ego starts 15-40 m before the junction centre, so the junction
  and the exit road are in view.
- Lane following (LF): the ego starts 68-98 m before the junction centre on the same straight
  access road, so the 64 m view (52 m ahead, 12 m behind) ends at least 16 m before the junction
  and shows a straight two-way road with its traffic. (No curved roads: the racetrack's curves have
  other lane widths and markings, and the same scene kind for all four manoeuvres keeps the images
  comparable.)

The first image is taken at the start; the simulator is stepped at 10 Hz and the ego's positions,
in the frame of that image (:func:`chirl.roads._render.ego_frame_pixels`), are densified to at
most 1 px apart, projected onto the 64 x 64 grid, stripped of repeats and loops, and cut after the
first cell outside the grid: the path convention of :mod:`chirl.roads._dataset`. A scene whose ego
crashes, does not leave the view within 20 s, or leaves it through the wrong border for its
manoeuvre is redrawn with the next attempt seed.

Labels are balanced: the eight (rule, manoeuvre) contexts are dealt out in turn and shuffled, and
the test split takes ``round(test_fraction * n)`` scenes of each context. Left-hand traffic (LHT)
scenes are right-hand scenes mirrored left-right: the image columns reversed (pixel column
p -> 255 - p), the trajectory mirrored about the image's vertical centre line before projection
(continuous col x -> 256 - x, so cell column c -> 63 - c except on that centre line, where the
ego's own lane centre lies and which belongs to column 32 under both rules), and TL <-> TR swapped
(a right-hand left turn, mirrored, is a left-hand right turn). Each scene draws from
``SeedSequence([seed, scene, attempt])``, so the same seed gives the same files.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .._errors import CHIRLTypeError, ConfigError, RoadsError
from . import _render
from ._dataset import MANOEUVRES, RULES, RoadsDataset, SceneRecord, write_dataset

__all__ = ["ENV_ID", "generate", "simulate_scene"]

logger = logging.getLogger(__name__)

ENV_ID = "intersection-v2"
SIM_FREQUENCY = 10  # [Hz] (highway-env defaults to 15; 10 keeps the IDM stable and costs 2/3)
TIME_CAP = 20.0  # [s] a scene whose ego has not left the view by then is redrawn
MAX_ATTEMPTS = 50  # redraws per scene before generation gives up
JUNCTION_START = (15.0, 40.0)  # [m] distance of the ego from the junction centre (TL, TR, ST)
LF_START = (68.0, 98.0)  # [m] the same for lane following
START_SPEED = (6.0, 10.0)  # [m/s]
CLEAR_RADIUS = 12.0  # [m] traffic this close to the ego at the start is taken off (no instant crash)
_APPROACH_FAR = 111.0  # [m] distance of an access lane's start from the junction centre
_EXIT_TURN = {"TL": 1, "TR": -1, "ST": 2, "LF": 2}  # exit o{c + turn}; LF leaves the view first
_SWAP = {"LF": "LF", "TL": "TR", "TR": "TL", "ST": "ST"}
GRID = 64
APPROACHES = (0, 1, 2, 3)  # o0 south, o1 west, o2 north, o3 east


@dataclass(frozen=True)
class SimulatedScene:
    """One simulated scene, before mirroring and labelling."""

    image: np.ndarray  # (256, 256, 3) uint8, right-hand traffic, ego heading up
    trajectory: np.ndarray  # (T, 2) float64 continuous (row, col) pixel points of the ego, T >= 2
    manoeuvre: str  # right-hand manoeuvre driven: "LF", "TL", "TR" or "ST"


def _vehicle_class() -> type:
    from highway_env.vehicle.behavior import IDMVehicle

    class Traffic(IDMVehicle):
        """highway-env's IDM vehicle that does not reverse.

        Its IDM brakes into negative speeds at the junction, a source of crashes; ego and traffic
        both use this class.
        """

        MIN_SPEED = 0.0

    Traffic.__module__, Traffic.__qualname__ = __name__, "Traffic"
    return Traffic


def __getattr__(name: str) -> Any:
    # highway-env builds traffic from a dotted class path; the class is made on first use so that
    # importing this module does not import highway-env.
    if name == "Traffic":
        cls = globals()["Traffic"] = _vehicle_class()
        return cls
    raise AttributeError(name)


class _ClosestLane:
    """``RoadNetwork.get_closest_lane_index`` of a network of straight and circular lanes, vectorised.

    highway-env asks it for every vehicle at every step and loops over all lanes in Python; this
    evaluates the same distance (``AbstractLane.distance_with_heading``: |lateral| + distance
    beyond the ends + |heading difference|) for all lanes at once and returns the first minimum,
    as the loop does. It is about a third of the simulation time otherwise.
    """

    def __init__(self, network: Any) -> None:
        from highway_env.road.lane import CircularLane, StraightLane

        self.indexes: list[tuple[str, str, int]] = []
        straight, circular = [], []
        for _from, tos in network.graph.items():
            for _to, lanes in tos.items():
                for _id, lane in enumerate(lanes):
                    k = len(self.indexes)
                    self.indexes.append((_from, _to, _id))
                    if type(lane) is StraightLane:
                        straight.append((k, lane))
                    elif type(lane) is CircularLane:
                        circular.append((k, lane))
                    else:
                        raise RoadsError(
                            f"lane {(_from, _to, _id)} is a {type(lane).__name__}, not straight or circular"
                        )
        self.s_idx = np.array([k for k, _ in straight], dtype=np.int64)
        self.s_start = np.array([lane.start for _, lane in straight], dtype=np.float64).reshape(-1, 2)
        self.s_dir = np.array([lane.direction for _, lane in straight], dtype=np.float64).reshape(-1, 2)
        self.s_lat = np.array([lane.direction_lateral for _, lane in straight], dtype=np.float64).reshape(
            -1, 2
        )
        self.s_len = np.array([lane.length for _, lane in straight], dtype=np.float64)
        self.s_head = np.array([lane.heading for _, lane in straight], dtype=np.float64)
        self.c_idx = np.array([k for k, _ in circular], dtype=np.int64)
        self.c_center = np.array([lane.center for _, lane in circular], dtype=np.float64).reshape(-1, 2)
        self.c_radius = np.array([lane.radius for _, lane in circular], dtype=np.float64)
        self.c_phase = np.array([lane.start_phase for _, lane in circular], dtype=np.float64)
        self.c_dir = np.array([lane.direction for _, lane in circular], dtype=np.float64)
        self.c_len = np.array([lane.length for _, lane in circular], dtype=np.float64)
        self.dist = np.empty(len(self.indexes), dtype=np.float64)

    @staticmethod
    def _wrap(x: np.ndarray) -> np.ndarray:
        return ((x + np.pi) % (2 * np.pi)) - np.pi

    def __call__(self, position: np.ndarray, heading: float | None = None) -> tuple[str, str, int]:
        pos = np.asarray(position, dtype=np.float64)
        d = pos - self.s_start
        s = (d * self.s_dir).sum(axis=1)
        r = (d * self.s_lat).sum(axis=1)
        dist = np.abs(r) + np.maximum(s - self.s_len, 0) + np.maximum(-s, 0)
        if heading is not None:
            dist = dist + np.abs(self._wrap(heading - self.s_head))
        self.dist[self.s_idx] = dist
        d = pos - self.c_center
        phi = np.arctan2(d[:, 1], d[:, 0])
        phi = self.c_phase + self._wrap(phi - self.c_phase)
        s = self.c_dir * (phi - self.c_phase) * self.c_radius
        r = self.c_dir * (self.c_radius - np.hypot(d[:, 0], d[:, 1]))
        dist = np.abs(r) + np.maximum(s - self.c_len, 0) + np.maximum(-s, 0)
        if heading is not None:
            lane_heading = self.c_dir * s / self.c_radius + self.c_phase + np.pi / 2 * self.c_dir
            dist = dist + np.abs(self._wrap(heading - lane_heading))
        self.dist[self.c_idx] = dist
        return self.indexes[int(np.argmin(self.dist))]


def _env_class() -> type:
    from highway_env.envs.intersection_env import ConnectedLaneIntersectionEnv

    class Intersection(ConnectedLaneIntersectionEnv):
        """``intersection-v2`` with the vectorised closest-lane search (same results, faster)."""

        def _make_road(self) -> None:
            super()._make_road()
            network = self.road.network
            network.get_closest_lane_index = _ClosestLane(network)

    return Intersection


def _make_env() -> Any:
    _render.init_pygame()
    try:
        env = _env_class()(
            config={"simulation_frequency": SIM_FREQUENCY, "other_vehicles_type": f"{__name__}.Traffic"}
        )
    except Exception as exc:  # gymnasium / highway-env raise many kinds; ours names the cause
        raise RoadsError(f"could not make the highway-env scene {ENV_ID!r}: {exc!r}") from exc
    return env


def _source() -> str:
    import highway_env

    return f"highway-env {highway_env.__version__} {ENV_ID} (ego: IDMVehicle on a planned route)"


def simulate_scene(env: Any, manoeuvre: str, rng: np.random.Generator) -> SimulatedScene | None:
    """Simulate one right-hand scene of a manoeuvre; None when it must be redrawn.

    Parameters
    ----------
    env : highway_env.envs.IntersectionEnv
        The unwrapped environment (from ``gymnasium.make(ENV_ID).unwrapped``).
    manoeuvre : str
        "LF", "TL", "TR" or "ST" (right-hand traffic).
    rng : np.random.Generator
        Draws the environment seed, the approach, the start distance and speed.

    Returns
    -------
    SimulatedScene or None
        None when the ego crashed, did not leave the view within :data:`TIME_CAP`, or left it
        through a border that does not fit the manoeuvre.
    """
    from highway_env.vehicle.graphics import VehicleGraphics

    env.reset(seed=int(rng.integers(2**31)))
    road = env.road
    approach = int(APPROACHES[rng.integers(len(APPROACHES))])
    lo, hi = LF_START if manoeuvre == "LF" else JUNCTION_START
    distance = float(rng.uniform(lo, hi))
    speed = float(rng.uniform(*START_SPEED))
    lane = road.network.get_lane((f"o{approach}", f"ir{approach}", 0))
    longitudinal = _APPROACH_FAR - distance
    ego = __getattr__("Traffic")(
        road, lane.position(longitudinal, 0.0), heading=lane.heading_at(longitudinal), speed=speed
    )
    ego.plan_route_to(f"o{(approach + _EXIT_TURN[manoeuvre]) % 4}")
    ego.target_speed = lane.speed_limit
    ego.color = VehicleGraphics.EGO_COLOR
    origin = ego.position.copy()
    road.vehicles = [
        v
        for v in road.vehicles
        if v is not env.vehicle and np.linalg.norm(v.position - origin) >= CLEAR_RADIUS
    ]
    road.vehicles.insert(0, ego)
    k = _render.quarter_turns(ego.heading)
    image = _render.render_topdown(road, origin, k)

    dt = 1.0 / SIM_FREQUENCY
    positions = [origin]
    for _ in range(int(TIME_CAP * SIM_FREQUENCY)):
        road.act()
        road.step(dt)
        if ego.crashed:
            return None
        positions.append(ego.position.copy())
        cell = _render.pixel_to_cell(_render.ego_frame_pixels(positions[-1][None], origin, k))[0]
        if not (0 <= cell[0] < GRID and 0 <= cell[1] < GRID):
            break
    else:
        return None
    trajectory = _render.ego_frame_pixels(np.asarray(positions), origin, k)
    # The border the ego left by must fit the manoeuvre (top for LF / ST, left TL, right TR).
    border = "top" if cell[0] < 0 else "left" if cell[1] < 0 else "right" if cell[1] >= GRID else "bottom"
    expected = {"LF": "top", "ST": "top", "TL": "left", "TR": "right"}[manoeuvre]
    if border != expected:
        logger.debug("scene redrawn: a %s ego left the view at the %s", manoeuvre, border)
        return None
    return SimulatedScene(image=image, trajectory=trajectory, manoeuvre=manoeuvre)


def trajectory_to_path(pixels: np.ndarray, *, grid: int = GRID) -> np.ndarray:
    """Grid path of a continuous pixel trajectory, by the path convention.

    Parameters
    ----------
    pixels : np.ndarray
        (T, 2) continuous (row, col) pixel points, the first at the ego, the last outside the image.
    grid : int
        Side of the grid (64).

    Returns
    -------
    np.ndarray
        (L, 2) int64 cells: 8-connected (Chebyshev distance 1 between consecutive cells), no cell
        twice (loops cut out), all inside the grid but the last, which is the first cell outside.

    Raises
    ------
    RoadsError
        If the trajectory never leaves the grid.
    """
    p = np.asarray(pixels, dtype=np.float64)
    seg = np.diff(p, axis=0)
    # At most 1 px (a quarter cell) between samples: a step crosses at most one row and one column line.
    n = np.maximum(np.ceil(np.abs(seg).max(axis=1)), 1).astype(np.int64)
    fine = [p[:1]]
    for i in range(len(seg)):
        t = np.arange(1, n[i] + 1, dtype=np.float64)[:, None] / n[i]
        fine.append(p[i] + t * seg[i])
    cells = _render.pixel_to_cell(np.concatenate(fine))
    out: list[tuple[int, int]] = []
    where: dict[tuple[int, int], int] = {}
    for r, c in cells.tolist():
        cell = (r, c)
        if out and out[-1] == cell:
            continue
        if cell in where:  # a loop (a wobble across a cell boundary): cut it out
            keep = where[cell] + 1
            for dropped in out[keep:]:
                del where[dropped]
            del out[keep:]
            continue
        where[cell] = len(out)
        out.append(cell)
        if not (0 <= r < grid and 0 <= c < grid):
            return np.asarray(out, dtype=np.int64)
    raise RoadsError("the ego trajectory never leaves the grid")


def _labels(
    n: int, test_fraction: float, rng: np.random.Generator
) -> tuple[list[tuple[str, str]], list[str]]:
    """Balanced (rule, manoeuvre) labels and a per-context test split for n scenes."""
    combos = [(rule, m) for rule in RULES for m in MANOEUVRES]
    order = rng.permutation(n)
    labels: list[tuple[str, str]] = [("", "")] * n
    for rank, i in enumerate(order.tolist()):
        labels[i] = combos[rank % len(combos)]
    splits = ["train"] * n
    for combo in combos:
        members = [i for i in range(n) if labels[i] == combo]
        n_test = round(test_fraction * len(members))
        for i in rng.permutation(np.asarray(members, dtype=np.int64))[:n_test].tolist():
            splits[i] = "test"
    return labels, splits


def _records(
    env: Any, n: int, seed: int, labels: list[tuple[str, str]], splits: list[str], bar: Any
) -> Iterator[SceneRecord]:
    redrawn = 0
    for i in range(n):
        rule, manoeuvre = labels[i]
        rht_manoeuvre = _SWAP[manoeuvre] if rule == "LHT" else manoeuvre
        for attempt in range(MAX_ATTEMPTS):
            rng = np.random.default_rng(np.random.SeedSequence([seed, i, attempt]))
            sim = simulate_scene(env, rht_manoeuvre, rng)
            if sim is not None:
                break
        else:
            raise RoadsError(
                f"scene {i}: no usable {rht_manoeuvre} run in {MAX_ATTEMPTS} attempts (crashes or time-outs)"
            )
        mirror = rule == "LHT"
        image = sim.image[:, ::-1] if mirror else sim.image
        trajectory = sim.trajectory.copy()
        if mirror:
            trajectory[:, 1] = _render.IMAGE_SIZE - trajectory[:, 1]
        path = trajectory_to_path(trajectory)
        redrawn += attempt
        if attempt:
            bar.set_postfix(redrawn=redrawn)
        bar.update(1)
        yield SceneRecord(
            image=np.ascontiguousarray(image), path=path, rule=rule, manoeuvre=manoeuvre, split=splits[i]
        )


def generate(
    out: str | os.PathLike[str], scenes: int, seed: int, *, test_fraction: float = 0.2, progress: bool = True
) -> RoadsDataset:
    """Generate a driving data set from highway-env's intersection and write it to ``out``.

    Parameters
    ----------
    out : path-like
        Output directory: new, empty, or holding an earlier chirl-roads data set (replaced).
    scenes : int
        Number of scenes N >= 1; the eight (rule, manoeuvre) contexts get N/8 each, up to one.
    seed : int
        Seed of everything random; the same seed gives the same files.
    test_fraction : float
        Fraction in [0, 1) of each context's scenes put in the test split.
    progress : bool
        Show a tqdm bar over scenes.

    Returns
    -------
    RoadsDataset
        The written data set, loaded back (and so validated).

    Raises
    ------
    CHIRLTypeError
        If ``scenes`` or ``seed`` is not an integer.
    ConfigError
        If ``scenes < 1``, ``seed < 0`` or ``test_fraction`` is outside [0, 1).
    RoadsError
        If the simulator cannot be started or a scene finds no usable run.
    """
    for name, value in (("scenes", scenes), ("seed", seed)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise CHIRLTypeError(f"{name} must be an integer; got {value!r}")
    if scenes < 1:
        raise ConfigError(f"scenes must be at least 1; got {scenes}")
    if seed < 0:
        raise ConfigError(f"seed must be non-negative; got {seed}")
    if not 0.0 <= float(test_fraction) < 1.0:
        raise ConfigError(f"test_fraction must be in [0, 1); got {test_fraction!r}")
    from tqdm.auto import tqdm

    n, seed = int(scenes), int(seed)
    labels, splits = _labels(n, float(test_fraction), np.random.default_rng(np.random.SeedSequence([seed])))
    env = _make_env()
    meta = {"source": _source(), "seed": seed}
    try:
        with tqdm(total=n, desc="roads scenes", unit="scene", disable=not progress) as bar:
            return write_dataset(Path(out), _records(env, n, seed, labels, splits, bar), meta)
    finally:
        env.close()
