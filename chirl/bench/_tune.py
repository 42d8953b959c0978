r"""Hyper-parameter search on the sweep harness: ``chirl tune``.

::

    chirl tune DOMAIN --method chirl --grid lr=1e-3,1e-2 --grid l1=1e-3,0.1,2 --out DIR \\
        [--trajectories 16] [--heldout 32] [--repeats 3] [--epochs 200] [--jobs N] [--scheduler ADDRESS]

Every point of the grid (the cross product of the ``--grid`` values) is trained ``repeats`` times
as ordinary sweep cells (:func:`chirl.bench.plan_cells` with the point's values as cell options),
so a search runs in this process, on joblib workers or on a Dask cluster, and resumes where it
stopped, exactly as ``chirl bench`` does. Every point of one repeat uses the same cell seed: the
same demonstrations, network initialisation and held-out trajectories, so points are compared on
common random numbers.

Selection uses only what a user without the true reward has: the NLL per pair of ``heldout``
expert trajectories that no learner trained on (``heldout_nll``), averaged over the repeats. The
true reward is never consulted; the grid file reports each point's EVD beside its NLL so a reader
can see how well the held-out likelihood ranks the points. A point with a failed or non-finite cell
is not eligible. Ties go to the earlier point in grid order.

Outputs in ``DIR``: ``results.csv`` (the cells, the sweep harness's file), ``grid.csv`` (one row per
method and point: its values, the mean and sd of the held-out NLL, the mean EVD and success rate,
the repeats counted, whether it was chosen) and ``chosen.json`` (per method, the chosen values and
the settings of the search). ``chirl bench --tuned DIR`` trains each method with its chosen values.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import math
import os
import statistics
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from chirl.bench._cells import BenchError, Cell, plan_cells
from chirl.bench._store import ResultStore, typed_row
from chirl.bench._sweep import run_sweep

__all__ = [
    "CRITERION",
    "TUNABLE",
    "TunePoint",
    "TuneResult",
    "add_tune_arguments",
    "load_tuned",
    "parse_grid",
    "run_tune",
    "summarize_tune",
    "tune",
]

TUNABLE: tuple[str, ...] = ("lr", "l1", "l2")
"""Hyper-parameters a grid may hold: Adam's learning rate and the l1 / l2 weights of the penalty."""

CRITERION = "heldout_nll"
"""The column a search minimises: NLL per pair of held-out demonstrations."""

CHOSEN_FILE, GRID_FILE = "chosen.json", "grid.csv"
_FORMAT = "chirl.tune/1"


def parse_grid(specs: Sequence[str]) -> dict[str, list[float]]:
    """Parse ``["lr=1e-3,1e-2", "l1=0.1"]`` into ``{"lr": [0.001, 0.01], "l1": [0.1]}``.

    Raises
    ------
    BenchError
        For a key outside :data:`TUNABLE`, a key given twice, an empty list, or a value that is not a
        finite number >= 0.
    """
    grid: dict[str, list[float]] = {}
    for spec in specs:
        if "=" not in spec:
            raise BenchError(f"--grid expects KEY=V1,V2,...; got {spec!r}")
        key, text = (x.strip() for x in spec.split("=", 1))
        if key not in TUNABLE:
            raise BenchError(f"--grid {spec!r}: {key!r} is not tunable; tunable: {', '.join(TUNABLE)}")
        if key in grid:
            raise BenchError(f"--grid {key} is given twice; give all its values in one --grid")
        vals: list[float] = []
        for part in (p.strip() for p in text.split(",")):
            try:
                v = float(part)
            except ValueError:
                raise BenchError(f"--grid {spec!r}: {part!r} is not a number") from None
            if not math.isfinite(v) or v < 0:
                raise BenchError(f"--grid {spec!r}: {part!r} must be a finite number >= 0")
            vals.append(v)
        if len(set(vals)) != len(vals):
            raise BenchError(f"--grid {spec!r}: a value repeats")
        grid[key] = vals
    if not grid:
        raise BenchError("a search needs at least one --grid KEY=V1,V2,...")
    return grid


def grid_points(grid: Mapping[str, Sequence[float]]) -> list[dict[str, float]]:
    """Return the cross product of a grid, in order (the last key varies fastest)."""
    keys = list(grid)
    return [dict(zip(keys, vals, strict=True)) for vals in itertools.product(*(grid[k] for k in keys))]


@dataclass(frozen=True)
class TunePoint:
    """One method's scores at one point of the grid, over the repeats."""

    method: str
    params: dict[str, float]  # the point's values
    heldout_nll: float  # mean over the repeats of the held-out NLL per pair (NaN: not eligible)
    heldout_nll_sd: float  # its sample standard deviation (NaN for one repeat)
    evd: float  # mean EVD (reported, never used to select)
    success_rate: float  # mean success rate (reported, never used to select)
    repeats: int  # repeats with a finite held-out NLL
    eligible: bool  # every planned repeat finished with a finite held-out NLL


@dataclass(frozen=True)
class TuneResult:
    """What a search found: every point, and the chosen values per method."""

    domain: str
    points: tuple[TunePoint, ...]
    chosen: dict[str, dict[str, float]]  # method -> values; a method with no eligible point is absent
    settings: dict[str, Any] = field(default_factory=dict)  # trajectories, heldout, repeats, epochs, ...


def plan_tune(
    domain: str,
    methods: Sequence[str],
    grid: Mapping[str, Sequence[float]],
    *,
    trajectories: int,
    heldout: int,
    repeats: int,
    epochs: int,
    options: Mapping[str, Any] | None = None,
) -> list[Cell]:
    """Every cell of a search: each point of ``grid`` for each method, ``repeats`` times."""
    opts = dict(options or {})
    clash = sorted(set(opts) & (set(grid) | {"heldout"}))
    if clash:
        raise BenchError(f"option(s) {', '.join(clash)} are set by the search; drop them from --option")
    if int(heldout) < 1:
        raise BenchError(f"a search needs held-out trajectories to select on; got heldout={heldout!r}")
    cells: list[Cell] = []
    for point in grid_points(grid):
        cells += plan_cells(
            domain,
            methods,
            [trajectories],
            repeats,
            epochs,
            options={**opts, **point, "heldout": int(heldout)},
        )
    return cells


def summarize_tune(
    rows: Sequence[Mapping[str, str]],
    domain: str,
    methods: Sequence[str],
    grid: Mapping[str, Sequence[float]],
    *,
    repeats: int,
    settings: Mapping[str, Any] | None = None,
) -> TuneResult:
    """Score every point from a search's result rows and choose, per method, the lowest held-out NLL.

    Parameters
    ----------
    rows : sequence of mapping
        Rows of the search's ``results.csv`` (:meth:`chirl.bench.ResultStore.rows`); rows of other
        domains, methods or points are ignored.
    domain, methods, grid, repeats
        The search's settings (a point counts as eligible only with all ``repeats`` finite).
    settings : mapping, optional
        Recorded in the result.
    """
    keys = list(grid)
    by_point: dict[tuple[str, tuple[float, ...]], list[dict[str, Any]]] = {}
    for raw in rows:
        row = typed_row(raw)
        if row["domain"] != domain or row["method"] not in methods:
            continue
        opts = json.loads(row["options"])
        if not all(k in opts for k in keys):
            continue
        by_point.setdefault((row["method"], tuple(float(opts[k]) for k in keys)), []).append(row)
    points: list[TunePoint] = []
    chosen: dict[str, dict[str, float]] = {}
    for m in methods:
        best: TunePoint | None = None
        for point in grid_points(grid):
            got = by_point.get((m, tuple(point[k] for k in keys)), [])
            nll = [r[CRITERION] for r in got if math.isfinite(r[CRITERION])]
            eligible = len(nll) >= int(repeats)
            tp = TunePoint(
                method=m,
                params=dict(point),
                heldout_nll=_mean(nll) if eligible else math.nan,
                heldout_nll_sd=_sd(nll) if eligible else math.nan,
                evd=_mean([r["evd"] for r in got]),
                success_rate=_mean([r["success_rate"] for r in got]),
                repeats=len(nll),
                eligible=eligible,
            )
            points.append(tp)
            if eligible and (best is None or tp.heldout_nll < best.heldout_nll):
                best = tp
        if best is not None:
            chosen[m] = dict(best.params)
    return TuneResult(domain=domain, points=tuple(points), chosen=chosen, settings=dict(settings or {}))


def _mean(xs: Sequence[float]) -> float:
    return statistics.fmean(xs) if xs else math.nan


def _sd(xs: Sequence[float]) -> float:
    return statistics.stdev(xs) if len(xs) > 1 else math.nan  # sample sd


def write_tune(result: TuneResult, directory: str | os.PathLike[str]) -> tuple[Path, Path]:
    """Write ``grid.csv`` and ``chosen.json`` of a search into ``directory``; returns their paths."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    keys = list(result.settings.get("grid", {})) or sorted({k for p in result.points for k in p.params})
    grid_path, chosen_path = d / GRID_FILE, d / CHOSEN_FILE
    with open(grid_path, "w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(
            [
                "method",
                *keys,
                "heldout_nll",
                "heldout_nll_sd",
                "evd",
                "success_rate",
                "repeats",
                "eligible",
                "chosen",
            ]
        )
        for p in result.points:
            w.writerow(
                [
                    p.method,
                    *(repr(p.params[k]) for k in keys),
                    repr(p.heldout_nll),
                    repr(p.heldout_nll_sd),
                    repr(p.evd),
                    repr(p.success_rate),
                    p.repeats,
                    int(p.eligible),
                    int(result.chosen.get(p.method) == p.params),
                ]
            )
    doc = {
        "format": _FORMAT,
        "domain": result.domain,
        "criterion": CRITERION,
        "chosen": result.chosen,
        "settings": result.settings,
    }
    tmp = chosen_path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
    os.replace(tmp, chosen_path)
    return grid_path, chosen_path


def load_tuned(path: str | os.PathLike[str], domain: str | None = None) -> dict[str, dict[str, float]]:
    """Chosen values per method from a search's directory or its ``chosen.json``.

    Parameters
    ----------
    path : path
        A ``chirl tune --out`` directory or the ``chosen.json`` in it.
    domain : str, optional
        Refuse a search made on another domain.

    Raises
    ------
    BenchError
        When the file is missing, not a search's file, or of another domain.
    """
    p = Path(path)
    f = p / CHOSEN_FILE if p.is_dir() else p
    try:
        doc = json.loads(f.read_text())
    except FileNotFoundError:
        raise BenchError(f"no {CHOSEN_FILE} at {os.fspath(f)!r}: run chirl tune --out there first") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BenchError(f"{os.fspath(f)!r} is not a chirl tune result: {exc}") from None
    if not isinstance(doc, dict) or doc.get("format") != _FORMAT or not isinstance(doc.get("chosen"), dict):
        raise BenchError(f"{os.fspath(f)!r} is not a chirl tune result (format {_FORMAT!r})")
    if domain is not None and doc.get("domain") != domain:
        raise BenchError(f"{os.fspath(f)!r} was tuned on {doc.get('domain')!r}, not {domain!r}")
    out: dict[str, dict[str, float]] = {}
    for m, vals in doc["chosen"].items():
        if not isinstance(vals, dict) or any(k not in TUNABLE for k in vals):
            raise BenchError(f"{os.fspath(f)!r}: chosen values of {m!r} are not a mapping of {TUNABLE}")
        out[str(m)] = {str(k): float(v) for k, v in vals.items()}
    return out


def tune(
    domain: str,
    methods: Sequence[str],
    grid: Mapping[str, Sequence[float]],
    directory: str | os.PathLike[str],
    *,
    trajectories: int = 16,
    heldout: int = 32,
    repeats: int = 3,
    epochs: int = 200,
    options: Mapping[str, Any] | None = None,
    jobs: int = 1,
    scheduler: Any = None,
    progress: bool = True,
    cell_fn: Any = None,
    command: Sequence[str] | None = None,
) -> TuneResult:
    """Run a grid search on the sweep harness and write its grid and chosen values.

    Parameters
    ----------
    domain : str
    methods : sequence of str
        Learners to tune (null rows learn nothing and cannot be tuned).
    grid : mapping key -> sequence of float
        Values per hyper-parameter of :data:`TUNABLE` (:func:`parse_grid`).
    directory : path
        Output directory (resumable: cells with a row are not run again).
    trajectories : int
        Training trajectories per cell.
    heldout : int
        Held-out trajectories per cell that the selection scores.
    repeats : int
        Repeats per point.
    epochs : int
        Training epochs per cell.
    options : mapping, optional
        Further cell options (domain options such as ``slip``), the same for every point.
    jobs, scheduler, progress, cell_fn, command
        As :func:`chirl.bench.run_sweep`.

    Returns
    -------
    TuneResult

    Raises
    ------
    BenchError
        For a bad grid, a null row among ``methods``, or when some cells failed (the grid and the
        chosen values are still written; a rerun retries the failed cells).
    """
    from chirl.training import NULL_METHODS

    nulls = [m for m in methods if m in NULL_METHODS]
    if nulls:
        raise BenchError(f"{', '.join(nulls)} learn nothing: there is nothing to tune")
    grid = {k: list(v) for k, v in grid.items()}
    if cell_fn is None:
        from chirl.bench._train import check_cell

        for c in plan_cells(domain, methods, [trajectories], 1, max(int(epochs), 1), options=options):
            check_cell(c)  # an unknown method, domain or option fails before the search starts
    cells = plan_tune(
        domain,
        methods,
        grid,
        trajectories=trajectories,
        heldout=heldout,
        repeats=repeats,
        epochs=epochs,
        options=options,
    )
    report = run_sweep(
        cells, directory, cell_fn, jobs=jobs, scheduler=scheduler, progress=progress, command=command
    )
    settings = {
        "grid": grid,
        "methods": list(methods),
        "trajectories": int(trajectories),
        "heldout": int(heldout),
        "repeats": int(repeats),
        "epochs": int(epochs),
        "options": dict(options or {}),
    }
    result = summarize_tune(
        ResultStore(directory).rows(), domain, methods, grid, repeats=repeats, settings=settings
    )
    write_tune(result, directory)
    if report.failed:
        log = os.fspath(Path(directory) / "errors.log")
        raise BenchError(
            f"{len(report.failed)} cell(s) of the search failed (see {log}); rerun to retry them"
        )
    return result


def add_tune_arguments(p: argparse.ArgumentParser) -> None:
    """Add ``chirl tune``'s arguments to a (sub-command) parser."""
    from chirl.bench._cli import option_argument

    p.add_argument("domain", help="domain name: taxi, goalnav, jctnav")
    p.add_argument(
        "--method", required=True, help="learner(s) to tune, comma-separated (e.g. chirl or chirl,hirl)"
    )
    p.add_argument(
        "--grid",
        action="append",
        default=[],
        required=True,
        metavar="KEY=V1,V2,...",
        help=f"values of one hyper-parameter ({', '.join(TUNABLE)}); one --grid per hyper-parameter",
    )
    p.add_argument(
        "--out", required=True, help="search directory (results.csv, grid.csv, chosen.json; resumed)"
    )
    p.add_argument("--trajectories", type=int, default=16, help="training trajectories per cell (default 16)")
    p.add_argument(
        "--heldout", type=int, default=32, help="held-out trajectories scored per cell (default 32)"
    )
    p.add_argument("--repeats", type=int, default=3, help="repeats per grid point (default 3)")
    p.add_argument("--epochs", type=int, default=200, help="epochs per cell (default 200)")
    p.add_argument(
        "--jobs", type=int, default=1, help="parallel joblib worker processes (default 1; -1: all cores)"
    )
    p.add_argument("--scheduler", default=None, help="run the cells on a Dask cluster at this address")
    option_argument(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the chosen values as one JSON object on stdout")


def run_tune(a: argparse.Namespace) -> int:
    """Run ``chirl tune`` from parsed arguments; prints the grid and the chosen values."""
    methods = [m.strip() for m in a.method.split(",") if m.strip()]
    result = tune(
        a.domain,
        methods,
        parse_grid(a.grid),
        a.out,
        trajectories=a.trajectories,
        heldout=a.heldout,
        repeats=a.repeats,
        epochs=a.epochs,
        options=dict(a.option),
        jobs=a.jobs,
        scheduler=a.scheduler,
        progress=not a.no_progress,
        command=sys.argv,
    )
    if a.json:
        print(json.dumps({"domain": result.domain, "criterion": CRITERION, "chosen": result.chosen}))
        return 0
    for p in result.points:
        mark = "*" if result.chosen.get(p.method) == p.params else " "
        vals = " ".join(f"{k}={v:g}" for k, v in p.params.items())
        print(
            f"{mark} {p.method:8s} {vals:28s} heldout NLL {p.heldout_nll:9.5g} ± {p.heldout_nll_sd:.2g}  "
            f"EVD {p.evd:9.4g}  success {p.success_rate:.3f}  ({p.repeats} repeats)"
        )
    missing = [m for m in methods if m not in result.chosen]
    if missing:
        print(f"no eligible point for {', '.join(missing)}", file=sys.stderr)
        return 1
    return 0
