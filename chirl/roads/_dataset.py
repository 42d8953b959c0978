"""The on-disk layout of a driving data set, its validation, and image streaming.

A data set is a directory ``DIR`` in an open layout (version 1) that any tool can write; it is
what ``chirl roads generate`` writes from highway-env and what ``chirl roads import`` reads from
top-down recordings made elsewhere (CARLA)::

    DIR/
      meta.json
      images/000000.png, images/000001.png, ...
      scenes.csv
      paths.npz
      cache/            (optional, rebuildable; written by chirl on first use)

``meta.json`` (one JSON object)::

    {"format": "chirl-roads", "version": 1, "image_size": 256, "grid": 64,
     "metres_per_cell": 1.0, "ego_cell": [52, 32], "gamma_hint": 0.95,
     "source": "highway-env 1.12.2 intersection-v2 ...", "seed": 0, "scenes": N,
     "contexts": {"rule": ["RHT", "LHT"], "manoeuvre": ["LF", "TL", "TR", "ST"]}}

- ``format`` and ``version``: exactly ``"chirl-roads"`` and ``1``.
- ``image_size``: side S of the square images in pixels. A loaded data set has S = 256;
  an import source may have any S (each image is resized to 256 x 256 on import).
- ``grid``: 64, the side of the planning grid; cell (row, col) is the pixel block
  ``[row*S/64 : (row+1)*S/64, col*S/64 : (col+1)*S/64]``, row 0 at the top.
- ``metres_per_cell``: ground size of one cell in metres (> 0); MHD is reported in metres with it.
  highway-env scenes have 1.0 (4 px per metre at S = 256).
- ``ego_cell``: ``[52, 32]``, the ego vehicle's cell: the view is ego-centric with the ego heading
  up (towards row 0), 52 cells of view ahead and 12 behind, the ego on the vertical centre line.
- ``gamma_hint`` (optional, default 0.95): the discount the data was meant for.
- ``source`` (free text), ``seed`` (int or null): provenance.
- ``scenes``: N, the number of rows of ``scenes.csv``.
- ``contexts``: exactly the rule and manoeuvre values above.

``images/``: one RGB PNG per scene (RGBA and grey PNGs are converted to RGB, 16-bit ones scaled
to 8 bits by their high byte), S x S pixels, top-down, ego-centric, heading up. The file names are
free; ``scenes.csv`` names them.

``scenes.csv`` (UTF-8, a byte-order mark allowed, comma separated, header row, one row per scene in
scene order); these columns are required and others are ignored:

- ``scene``: 0, 1, ..., N-1 (the row number);
- ``image``: the PNG's path relative to DIR with ``/`` separators (no absolute paths, no ``..``);
- ``rule``: ``RHT`` or ``LHT``; ``manoeuvre``: ``LF``, ``TL``, ``TR`` or ``ST``;
- ``junction``: 1 if the manoeuvre is not LF, else 0;
- ``split``: ``train`` or ``test``;
- ``length``: L, the number of cells of the scene's path.

``paths.npz`` (numpy ``savez``, no pickles): ``offsets`` (N+1,) int64 with ``offsets[0] = 0`` and
``cells`` (offsets[-1], 2) int16; scene i's path is ``cells[offsets[i]:offsets[i+1]]``, its
(row, col) cells from the ego cell to the first cell outside the grid:

- ``path[0]`` is ``ego_cell``; L >= 2;
- consecutive cells are 8-neighbours (Chebyshev distance exactly 1, so no repeats);
- every cell but the last lies in the grid; the last lies exactly one move outside it
  (row or col in {-1, 64}): the final move is the exit action of the grid MDP.

Left-hand traffic scenes are right-hand scenes mirrored left-right (image columns reversed, path
col -> 63 - col, TL <-> TR); a recorder in a left-hand town just records with ``rule = LHT``.

To make this layout from CARLA: spawn a top-down camera (or a BEV semantic render) above the ego,
aligned with its heading at the first frame, covering ``64 * metres_per_cell`` metres with the ego
52 cells from the top edge and centred left-right; save that first frame as the PNG; then project
the ego's later positions into that frame, take their cells, make consecutive cells 8-neighbours
(interpolate; drop repeats) and stop at the first cell outside the grid; label rule and manoeuvre.

``cache/images-<key>.npy``: all images decoded into one (N, 256, 256, 3) uint8 array, read as a
memory map, so memory does not grow with N. The key hashes ``scenes.csv`` and each image's size and
modification time; a stale cache is rebuilt (and the old one removed) on first use.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import logging
import math
import os
import shutil
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from .._errors import CHIRLTypeError, RoadsDataError, RoadsError

__all__ = [
    "COLUMNS",
    "EGO_CELL",
    "FORMAT",
    "GRID",
    "IMAGE_SIZE",
    "MANOEUVRES",
    "RULES",
    "RoadsDataset",
    "Scene",
    "SceneRecord",
    "VERSION",
    "check_path",
    "import_recordings",
    "write_dataset",
]

logger = logging.getLogger(__name__)

FORMAT = "chirl-roads"
VERSION = 1
IMAGE_SIZE = 256
GRID = 64
EGO_CELL = (52, 32)
RULES = ("RHT", "LHT")
MANOEUVRES = ("LF", "TL", "TR", "ST")
CONTEXTS = {"rule": list(RULES), "manoeuvre": list(MANOEUVRES)}
COLUMNS = ("scene", "image", "rule", "manoeuvre", "junction", "split", "length")
SPLITS = ("train", "test")
_CACHE_PROGRESS_MIN = 256  # decode this many images or more behind a progress bar


@dataclass(frozen=True)
class Scene:
    """One row of ``scenes.csv``."""

    index: int  # scene number, 0..N-1
    image: str  # PNG path relative to the data set directory
    rule: str  # "RHT" or "LHT"
    manoeuvre: str  # "LF", "TL", "TR" or "ST"
    junction: bool  # manoeuvre != "LF"
    split: str  # "train" or "test"


@dataclass(frozen=True)
class SceneRecord:
    """One scene on its way to disk (:func:`write_dataset`)."""

    image: np.ndarray  # (256, 256, 3) uint8 RGB
    path: np.ndarray  # (L, 2) int (row, col) cells, by the path convention
    rule: str  # "RHT" or "LHT"
    manoeuvre: str  # "LF", "TL", "TR" or "ST"
    split: str  # "train" or "test"


def check_path(path: np.ndarray, *, grid: int = GRID, ego_cell: Sequence[int] = EGO_CELL) -> str | None:
    """Describe what breaks the path convention in a path (None if nothing does).

    Parameters
    ----------
    path : np.ndarray
        (L, 2) integer (row, col) cells.
    grid : int
        Side of the grid.
    ego_cell : sequence of int
        (row, col) the path must start at.

    Returns
    -------
    str or None
        A description of the first fault (naming the step), or None for a valid path.
    """
    p = np.asarray(path)
    if p.ndim != 2 or p.shape[1] != 2:
        return f"has shape {p.shape}, not (L, 2)"
    if len(p) < 2:
        return f"has {len(p)} cell(s); a path needs at least 2 (the ego cell and an exit)"
    if tuple(int(v) for v in p[0]) != tuple(ego_cell):
        return f"starts at {tuple(int(v) for v in p[0])}, not at the ego cell {tuple(ego_cell)}"
    inside = np.asarray((p >= 0).all(axis=1) & (p < grid).all(axis=1), dtype=bool)
    bad = np.flatnonzero(~inside[:-1])
    if len(bad):
        t = int(bad[0])
        return (
            f"step {t}: cell {tuple(int(v) for v in p[t])} is outside the {grid} x {grid} grid before the end"
        )
    last = tuple(int(v) for v in p[-1])
    if inside[-1] or not all(-1 <= v <= grid for v in last):
        return f"ends at {last}, which is not exactly one move outside the {grid} x {grid} grid"
    cheb = np.abs(np.diff(p.astype(np.int64), axis=0)).max(axis=1)
    bad = np.flatnonzero(cheb != 1)
    if len(bad):
        t = int(bad[0])
        a, b = (tuple(int(v) for v in p[t + j]) for j in (0, 1))
        return (
            f"step {t}: cells {a} -> {b} are not 8-neighbours (Chebyshev distance {int(cheb[t])}, must be 1)"
        )
    return None


# ---- reading ---------------------------------------------------------------------------------
def _read_meta(directory: Path, *, image_size: int | None) -> dict[str, Any]:
    file = directory / "meta.json"
    if not file.is_file():
        raise RoadsDataError(f"{file}: missing; a chirl-roads data set directory holds meta.json")
    try:
        meta = json.loads(file.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RoadsDataError(f"{file}: not readable JSON ({exc})") from exc
    if not isinstance(meta, dict):
        raise RoadsDataError(f"{file}: must hold a JSON object; got {type(meta).__name__}")

    def need(key: str) -> Any:
        if key not in meta:
            raise RoadsDataError(f"{file}: missing key {key!r}")
        return meta[key]

    if need("format") != FORMAT:
        raise RoadsDataError(f"{file}: format must be {FORMAT!r}; got {meta['format']!r}")
    if need("version") != VERSION:
        raise RoadsDataError(f"{file}: version must be {VERSION}; got {meta['version']!r}")
    size = need("image_size")
    if isinstance(size, bool) or not isinstance(size, int) or size < GRID or size % GRID:
        raise RoadsDataError(f"{file}: image_size must be a positive multiple of {GRID}; got {size!r}")
    if image_size is not None and size != image_size:
        raise RoadsDataError(f"{file}: image_size must be {image_size} here; got {size}")
    if need("grid") != GRID:
        raise RoadsDataError(f"{file}: grid must be {GRID}; got {meta['grid']!r}")
    mpc = need("metres_per_cell")
    if isinstance(mpc, bool) or not isinstance(mpc, (int, float)) or not (math.isfinite(mpc) and mpc > 0):
        raise RoadsDataError(f"{file}: metres_per_cell must be a positive number; got {mpc!r}")
    if need("ego_cell") != list(EGO_CELL):
        raise RoadsDataError(f"{file}: ego_cell must be {list(EGO_CELL)}; got {meta['ego_cell']!r}")
    gamma = meta.get("gamma_hint", 0.95)
    if isinstance(gamma, bool) or not isinstance(gamma, (int, float)) or not 0.0 < gamma < 1.0:
        raise RoadsDataError(f"{file}: gamma_hint must be a number in (0, 1); got {gamma!r}")
    n = need("scenes")
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise RoadsDataError(f"{file}: scenes must be a positive integer; got {n!r}")
    if need("contexts") != CONTEXTS:
        raise RoadsDataError(f"{file}: contexts must be {CONTEXTS}; got {meta['contexts']!r}")
    return meta


def _relative_image(directory: Path, name: str, where: str) -> Path:
    rel = PurePosixPath(name)
    if not name or rel.is_absolute() or ".." in rel.parts or "\\" in name:
        raise RoadsDataError(f"{where}: image {name!r} must be a relative path inside the data set with '/'")
    file = directory.joinpath(*rel.parts)
    if not file.is_file():
        raise RoadsDataError(f"{where}: image file {file} does not exist")
    return file


def _read_scenes(directory: Path, n: int) -> tuple[tuple[Scene, ...], np.ndarray]:
    file = directory / "scenes.csv"
    if not file.is_file():
        raise RoadsDataError(f"{file}: missing")
    try:
        text = file.read_text(encoding="utf-8-sig")  # a byte-order mark (Excel's "CSV UTF-8") dropped
    except (OSError, UnicodeDecodeError) as exc:
        raise RoadsDataError(f"{file}: not readable UTF-8 text ({exc})") from exc
    reader = csv.DictReader(io.StringIO(text))
    missing = [c for c in COLUMNS if c not in (reader.fieldnames or [])]
    if missing:
        raise RoadsDataError(f"{file}: missing column(s) {missing}; required: {','.join(COLUMNS)}")
    scenes: list[Scene] = []
    lengths: list[int] = []
    try:
        rows = list(reader)
    except csv.Error as exc:
        raise RoadsDataError(f"{file}: malformed CSV ({exc})") from exc
    if len(rows) != n:
        raise RoadsDataError(f"{file}: {len(rows)} scene rows, but meta.json says scenes = {n}")
    for r, row in enumerate(rows):
        where = f"{file}: row {r + 2} (scene {r})"
        if any(row.get(c) is None for c in COLUMNS):
            raise RoadsDataError(f"{where}: too few fields")
        if row["scene"].strip() != str(r):
            raise RoadsDataError(f"{where}: scene must be {r} (scenes in order from 0); got {row['scene']!r}")
        rule, manoeuvre, split = row["rule"].strip(), row["manoeuvre"].strip(), row["split"].strip()
        if rule not in RULES:
            raise RoadsDataError(f"{where}: rule must be one of {RULES}; got {rule!r}")
        if manoeuvre not in MANOEUVRES:
            raise RoadsDataError(f"{where}: manoeuvre must be one of {MANOEUVRES}; got {manoeuvre!r}")
        junction = manoeuvre != "LF"
        if row["junction"].strip() != str(int(junction)):
            raise RoadsDataError(
                f"{where}: junction must be {int(junction)} for {manoeuvre}; got {row['junction']!r}"
            )
        if split not in SPLITS:
            raise RoadsDataError(f"{where}: split must be one of {SPLITS}; got {split!r}")
        try:
            length = int(row["length"])
        except ValueError:
            raise RoadsDataError(f"{where}: length must be an integer; got {row['length']!r}") from None
        image = row["image"].strip()
        _relative_image(directory, image, where)
        scenes.append(Scene(r, image, rule, manoeuvre, junction, split))
        lengths.append(length)
    return tuple(scenes), np.asarray(lengths, dtype=np.int64)


def _read_paths(directory: Path, n: int, lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    file = directory / "paths.npz"
    if not file.is_file():
        raise RoadsDataError(f"{file}: missing")
    try:
        with np.load(file, allow_pickle=False) as z:
            if "offsets" not in z.files or "cells" not in z.files:
                raise RoadsDataError(f"{file}: must hold arrays 'offsets' and 'cells'; has {z.files}")
            offsets, cells = np.asarray(z["offsets"]), np.asarray(z["cells"])
    except RoadsDataError:
        raise
    except Exception as exc:  # zipfile, zlib, numpy format errors: all mean a broken file
        raise RoadsDataError(f"{file}: not a readable npz archive ({type(exc).__name__}: {exc})") from exc
    if offsets.shape != (n + 1,) or not np.issubdtype(offsets.dtype, np.integer):
        raise RoadsDataError(
            f"{file}: offsets must be ({n + 1},) integers; got {offsets.shape} {offsets.dtype}"
        )
    if cells.ndim != 2 or cells.shape[1] != 2 or not np.issubdtype(cells.dtype, np.integer):
        raise RoadsDataError(f"{file}: cells must be (M, 2) integers; got {cells.shape} {cells.dtype}")
    offsets = offsets.astype(np.int64)
    if offsets[0] != 0 or offsets[-1] != len(cells) or (np.diff(offsets) < 0).any():
        raise RoadsDataError(
            f"{file}: offsets must rise from 0 to len(cells) = {len(cells)}; got {offsets[0]}..{offsets[-1]}"
        )
    cells = cells.astype(np.int64)
    found = np.diff(offsets)
    for i in np.flatnonzero(found != lengths)[:1].tolist():
        raise RoadsDataError(
            f"{file}: scene {i} has a path of {found[i]} cells, but scenes.csv says length {lengths[i]}"
        )
    # Cheap vectorised screen first; the per-path check names the fault.
    ok = _paths_ok(offsets, cells)
    for i in np.flatnonzero(~ok)[:1].tolist():
        problem = check_path(cells[offsets[i] : offsets[i + 1]])
        raise RoadsDataError(f"{file}: scene {i}: path {problem}")
    return offsets, cells


def _paths_ok(offsets: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """(N,) bool: which paths follow the path convention (vectorised :func:`check_path`)."""
    n = len(offsets) - 1
    lengths = np.diff(offsets)
    ok = lengths >= 2
    if not len(cells):
        return ok
    starts, ends = offsets[:-1], offsets[1:] - 1
    scene_of = np.repeat(np.arange(n), lengths)
    inside = ((cells >= 0) & (cells < GRID)).all(axis=1)
    is_last = np.zeros(len(cells), dtype=bool)
    is_last[ends[lengths > 0]] = True
    near = ((cells >= -1) & (cells <= GRID)).all(axis=1)
    cell_ok = np.where(is_last, ~inside & near, inside)
    ok &= np.bincount(scene_of, weights=~cell_ok, minlength=n) == 0
    valid = lengths > 0
    ok[valid] &= (cells[starts[valid]] == np.asarray(EGO_CELL)).all(axis=1)
    if len(cells) > 1:
        step = np.abs(np.diff(cells, axis=0)).max(axis=1)
        same = scene_of[1:] == scene_of[:-1]
        ok &= np.bincount(scene_of[1:][same], weights=step[same] != 1, minlength=n) == 0
    return ok


def _read_layout(
    directory: Path, *, image_size: int | None
) -> tuple[dict[str, Any], tuple[Scene, ...], np.ndarray, np.ndarray]:
    if not directory.is_dir():
        raise RoadsDataError(f"{directory}: not a directory")
    meta = _read_meta(directory, image_size=image_size)
    scenes, lengths = _read_scenes(directory, int(meta["scenes"]))
    offsets, cells = _read_paths(directory, len(scenes), lengths)
    return meta, scenes, offsets, cells


_MODES_16 = ("I;16", "I;16B", "I;16L", "I")  # PIL's modes of a 16-bit grey PNG


def _to_rgb(im: Any, file: Path, where: str) -> Any:
    """8-bit RGB of an opened PNG; a 16-bit grey one scaled to 8 bits (the high byte), not clipped."""
    from PIL import Image

    if im.mode not in _MODES_16:
        return im.convert("RGB")  # PIL reads 16-bit RGB(A) and grey + alpha as 8-bit modes already
    a = np.asarray(im)
    if a.size and (int(a.min()) < 0 or int(a.max()) > 65535):
        raise RoadsDataError(
            f"{where}: {file} is a grey PNG of mode {im.mode} with values {int(a.min())} .. "
            f"{int(a.max())}, outside the 16-bit range 0 .. 65535"
        )
    grey = (a.astype(np.uint32) >> 8).astype(np.uint8)
    return Image.fromarray(np.ascontiguousarray(np.repeat(grey[:, :, None], 3, axis=2)), "RGB")


def _decode_png(file: Path, size: int, *, where: str, resize_to: int | None = None) -> np.ndarray:
    """(S, S, 3) uint8 RGB of one PNG (resized to ``resize_to``); RoadsDataError naming it if broken."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(file) as im:
            if im.format != "PNG":
                raise RoadsDataError(f"{where}: {file} is a {im.format} file, not a PNG")
            im.load()
            if im.size != (size, size):
                raise RoadsDataError(
                    f"{where}: {file} is {im.size[0]} x {im.size[1]} pixels, not {size} x {size}"
                )
            rgb = _to_rgb(im, file, where)
            if resize_to is not None and resize_to != size:
                rgb = rgb.resize((resize_to, resize_to), Image.Resampling.LANCZOS)
            return np.asarray(rgb, dtype=np.uint8)
    except RoadsDataError:
        raise
    except (OSError, UnidentifiedImageError, SyntaxError, ValueError) as exc:
        raise RoadsDataError(f"{where}: {file} is not a readable PNG ({type(exc).__name__}: {exc})") from exc


# ---- the data set ----------------------------------------------------------------------------
class RoadsDataset:
    """A validated driving data set on disk (the layout in the module docstring).

    Build with :meth:`load`. Images stream from a uint8 memory map under ``DIR/cache/``; paths and
    labels live in memory (a few bytes per cell).

    Attributes
    ----------
    directory : Path
        The data set directory.
    meta : dict
        The parsed ``meta.json``.
    scenes : tuple of Scene
        One per scene, in order.
    n_scenes, grid, image_size : int
        N, 64 and 256.
    metres_per_cell : float
        Ground size of a cell [m].
    """

    def __init__(
        self,
        directory: Path,
        meta: dict[str, Any],
        scenes: tuple[Scene, ...],
        offsets: np.ndarray,
        cells: np.ndarray,
    ) -> None:
        self.directory = directory
        self.meta = meta
        self.scenes = scenes
        self._offsets = offsets
        self._cells = cells
        self._images: np.ndarray | None = None

    @classmethod
    def load(cls, directory: str | os.PathLike[str]) -> RoadsDataset:
        """Read and validate a data set.

        Parameters
        ----------
        directory : path-like
            The data set directory.

        Returns
        -------
        RoadsDataset

        Raises
        ------
        RoadsDataError
            If any file is missing or malformed; the message names the file and the row or scene.
            (Images are decoded on first :meth:`images` call, which names a corrupt PNG.)
        """
        d = Path(directory)
        meta, scenes, offsets, cells = _read_layout(d, image_size=IMAGE_SIZE)
        return cls(d, meta, scenes, offsets, cells)

    def __getstate__(self) -> dict[str, Any]:
        # A memory map would pickle as its whole contents; workers reopen it instead.
        state = self.__dict__.copy()
        state["_images"] = None
        return state

    def __repr__(self) -> str:
        return f"RoadsDataset({str(self.directory)!r}, n_scenes={self.n_scenes})"

    @property
    def n_scenes(self) -> int:
        """Number of scenes N."""
        return len(self.scenes)

    @property
    def grid(self) -> int:
        """Side of the planning grid (64)."""
        return int(self.meta["grid"])

    @property
    def image_size(self) -> int:
        """Side of the images in pixels (256)."""
        return int(self.meta["image_size"])

    @property
    def metres_per_cell(self) -> float:
        """Ground size of one grid cell [m]."""
        return float(self.meta["metres_per_cell"])

    @property
    def hierarchy(self) -> Any:
        """The context hierarchy: rule, then manoeuvre."""
        from .._hierarchy import ContextHierarchy

        return ContextHierarchy(dict(CONTEXTS), [("rule", "manoeuvre")])

    def context(self, i: int) -> str:
        """Context label of scene i, e.g. ``"rule(RHT)/manoeuvre(TL)"``."""
        s = self.scenes[self._index(i)]
        return f"rule({s.rule})/manoeuvre({s.manoeuvre})"

    def _index(self, i: Any) -> int:
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)):
            raise CHIRLTypeError(f"a scene index must be an integer; got {i!r}")
        if not 0 <= int(i) < self.n_scenes:
            raise RoadsError(f"scene index {i} out of range [0, {self.n_scenes})")
        return int(i)

    def _indices(self, indices: Any) -> np.ndarray:
        idx = np.asarray(indices)
        if idx.ndim != 1 or not (np.issubdtype(idx.dtype, np.integer) or idx.size == 0):
            raise CHIRLTypeError(f"indices must be a 1-D sequence of integers; got {indices!r}")
        idx = idx.astype(np.int64)
        bad = idx[(idx < 0) | (idx >= self.n_scenes)]
        if len(bad):
            raise RoadsError(f"scene index {int(bad[0])} out of range [0, {self.n_scenes})")
        return idx

    def path(self, i: int) -> np.ndarray:
        """(L, 2) int64 (row, col) cells of scene i's demonstration."""
        i = self._index(i)
        return self._cells[self._offsets[i] : self._offsets[i + 1]].copy()

    def paths(self, indices: Iterable[int]) -> list[np.ndarray]:
        """Demonstrations of several scenes: a list of (L_i, 2) int64 arrays."""
        return [self.path(int(i)) for i in self._indices(list(indices))]

    def indices(self, split: str | None = None, junction: bool | None = None) -> np.ndarray:
        """Sorted int64 indices of the scenes in a split (``"train"``/``"test"``) and junction class."""
        if split is not None and split not in SPLITS:
            raise RoadsError(f"split must be None, 'train' or 'test'; got {split!r}")
        keep = [
            s.index
            for s in self.scenes
            if (split is None or s.split == split) and (junction is None or s.junction == bool(junction))
        ]
        return np.asarray(keep, dtype=np.int64)

    def images(self, indices: Iterable[int]) -> np.ndarray:
        """Return the decoded images of some scenes, from the cache memory map.

        Parameters
        ----------
        indices : sequence of int
            (B,) scene indices.

        Returns
        -------
        np.ndarray
            (B, 256, 256, 3) uint8 RGB, a copy (the memory map stays on disk).

        Raises
        ------
        RoadsDataError
            If a PNG is corrupt or the wrong size (named), when the cache is built.
        """
        idx = self._indices(list(indices))
        mm = self._memmap()
        return np.asarray(mm[idx]) if len(idx) else np.zeros((0, *mm.shape[1:]), dtype=np.uint8)

    # ---- the cache ---------------------------------------------------------------------------
    def _cache_key(self) -> str:
        h = hashlib.sha256()
        h.update((self.directory / "scenes.csv").read_bytes())
        for s in self.scenes:
            st = (self.directory / s.image).stat()
            h.update(f"{s.image}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
        return h.hexdigest()[:20]

    def _memmap(self) -> np.ndarray:
        if self._images is not None:
            return self._images
        cache_dir = self.directory / "cache"
        target = cache_dir / f"images-{self._cache_key()}.npy"
        if not target.is_file():
            try:
                cache_dir.mkdir(exist_ok=True)
                self._build_cache(target)
            except OSError as exc:
                raise RoadsError(f"{cache_dir}: cannot write the image cache ({exc})") from exc
        self._images = np.load(target, mmap_mode="r")
        return self._images

    def _build_cache(self, target: Path) -> None:
        from tqdm.auto import tqdm

        size = self.image_size
        tmp = target.with_name(f".{target.stem}.{os.getpid()}.tmp")
        mm = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.uint8, shape=(self.n_scenes, size, size, 3))
        try:
            bar = tqdm(
                self.scenes, desc="decode images", unit="image", disable=self.n_scenes < _CACHE_PROGRESS_MIN
            )
            for s in bar:
                where = f"{self.directory / 'scenes.csv'}: scene {s.index}"
                mm[s.index] = _decode_png(self.directory / s.image, size, where=where)
            mm.flush()
            del mm
            os.replace(tmp, target)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        for old in target.parent.glob("images-*.npy"):
            if old != target:
                old.unlink(missing_ok=True)
        logger.info("built the image cache %s (%d images)", target, self.n_scenes)


# ---- writing ---------------------------------------------------------------------------------
_OWN = ("meta.json", "scenes.csv", "paths.npz", "images", "cache")


def _prepare_out(out: Path) -> None:
    """Make ``out`` ready: new or empty, or an earlier chirl-roads data set (its files removed)."""
    if out.exists() and not out.is_dir():
        raise RoadsError(f"{out}: exists and is not a directory")
    if out.is_dir() and any(out.iterdir()):
        try:
            old = json.loads((out / "meta.json").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            old = None
        if not isinstance(old, dict) or old.get("format") != FORMAT:
            raise RoadsError(
                f"{out}: exists, is not empty and holds no chirl-roads data set; choose a new directory"
            )
        logger.info("replacing the chirl-roads data set in %s", out)
        (out / "meta.json").unlink()  # first: a half-replaced directory does not load
        for name in _OWN:
            p = out / name
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
    (out / "images").mkdir(parents=True, exist_ok=True)


def write_dataset(
    out: str | os.PathLike[str], records: Iterable[SceneRecord], meta: dict[str, Any] | None = None
) -> RoadsDataset:
    """Write scenes in the layout, streaming images to PNG as they come.

    Parameters
    ----------
    out : path-like
        Output directory: new, empty, or an earlier chirl-roads data set (replaced).
    records : iterable of SceneRecord
        The scenes in order; images (256, 256, 3) uint8, paths by the path convention.
    meta : dict, optional
        Entries of ``meta.json`` to set: ``source``, ``seed``, ``metres_per_cell``, ``gamma_hint``.

    Returns
    -------
    RoadsDataset
        The written data set, loaded back.

    Raises
    ------
    RoadsError
        If ``out`` is a non-empty directory that holds no chirl-roads data set.
    RoadsDataError
        If a record is malformed (image shape, path, label); the message names the scene.
    """
    from PIL import Image

    out = Path(out)
    extra = dict(meta or {})
    _prepare_out(out)
    rows: list[dict[str, Any]] = []
    paths: list[np.ndarray] = []
    for i, rec in enumerate(records):
        where = f"{out}: scene {i}"
        img = np.asarray(rec.image)
        if img.shape != (IMAGE_SIZE, IMAGE_SIZE, 3) or img.dtype != np.uint8:
            raise RoadsDataError(
                f"{where}: image must be ({IMAGE_SIZE}, {IMAGE_SIZE}, 3) uint8; got {img.shape} {img.dtype}"
            )
        problem = check_path(rec.path)
        if problem is not None:
            raise RoadsDataError(f"{where}: path {problem}")
        if rec.rule not in RULES or rec.manoeuvre not in MANOEUVRES or rec.split not in SPLITS:
            raise RoadsDataError(f"{where}: bad labels {(rec.rule, rec.manoeuvre, rec.split)}")
        name = f"images/{i:06d}.png"
        Image.fromarray(img, mode="RGB").save(out / name, format="PNG", compress_level=1)
        path = np.asarray(rec.path, dtype=np.int64)
        paths.append(path)
        rows.append(
            {
                "scene": i,
                "image": name,
                "rule": rec.rule,
                "manoeuvre": rec.manoeuvre,
                "junction": int(rec.manoeuvre != "LF"),
                "split": rec.split,
                "length": len(path),
            }
        )
    if not rows:
        raise RoadsDataError(f"{out}: no scenes to write")
    with open(out / "scenes.csv", "w", encoding="utf-8", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(COLUMNS), lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
    offsets = np.concatenate([[0], np.cumsum([len(p) for p in paths])]).astype(np.int64)
    np.savez_compressed(out / "paths.npz", offsets=offsets, cells=np.concatenate(paths).astype(np.int16))
    full = {
        "format": FORMAT,
        "version": VERSION,
        "image_size": IMAGE_SIZE,
        "grid": GRID,
        "metres_per_cell": float(extra.get("metres_per_cell", 1.0)),
        "ego_cell": list(EGO_CELL),
        "gamma_hint": float(extra.get("gamma_hint", 0.95)),
        "source": str(extra.get("source", "")),
        "seed": extra.get("seed"),
        "scenes": len(rows),
        "contexts": CONTEXTS,
    }
    # meta.json last: its presence marks a complete data set.
    (out / "meta.json").write_text(json.dumps(full, indent=1) + "\n", encoding="utf-8")
    return RoadsDataset.load(out)


def import_recordings(src: str | os.PathLike[str], out: str | os.PathLike[str]) -> RoadsDataset:
    """Import a data set recorded elsewhere (CARLA) in this layout, images of any square size.

    Parameters
    ----------
    src : path-like
        A directory in the layout; ``image_size`` may be any multiple of 64 and every PNG must be
        that size; ``metres_per_cell`` is kept.
    out : path-like
        Output directory (not ``src``): new, empty, or an earlier chirl-roads data set.

    Returns
    -------
    RoadsDataset
        The imported data set: images resized to 256 x 256 (Lanczos), paths and labels as given.

    Raises
    ------
    RoadsDataError
        If ``src`` breaks the layout or a PNG is corrupt; the message names the file.
    RoadsError
        If ``out`` is ``src`` or a non-empty directory that holds no chirl-roads data set.
    """
    src_dir, out_dir = Path(src), Path(out)
    meta, scenes, offsets, cells = _read_layout(src_dir, image_size=None)
    if out_dir.exists() and out_dir.resolve() == src_dir.resolve():
        raise RoadsError(f"{out_dir}: the import target must differ from the source")
    size = int(meta["image_size"])

    def records() -> Iterable[SceneRecord]:
        for s in scenes:
            where = f"{src_dir / 'scenes.csv'}: scene {s.index}"
            img = _decode_png(src_dir / s.image, size, where=where, resize_to=IMAGE_SIZE)
            path = cells[offsets[s.index] : offsets[s.index + 1]]
            yield SceneRecord(image=img, path=path, rule=s.rule, manoeuvre=s.manoeuvre, split=s.split)

    extra = {
        "source": f"import of {src_dir} ({size} px): {meta.get('source', '')}",
        "seed": meta.get("seed"),
        "metres_per_cell": float(meta["metres_per_cell"]),
        "gamma_hint": float(meta.get("gamma_hint", 0.95)),
    }
    return write_dataset(out_dir, records(), extra)
