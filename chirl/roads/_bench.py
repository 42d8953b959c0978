"""The driving sweep on the ``chirl bench`` harness: the cell function, Table 1 and the cost figure.

A sweep cell (:class:`chirl.bench.Cell`) of domain ``"roads"`` trains one method on one data set
(:func:`roads_cell`); ``trajectories`` is the number of training scenes, ``seed`` the harness's
seed of ``(repeat, method, trajectories)``, ``epochs`` 0 for the null rows. The cell options
(:data:`CELL_OPTIONS`): ``data`` (the data set directory, required), and ``lr``, ``l1``, ``l2``,
``gamma``, ``batch_size``, ``scenes``, ``samples``, ``widths``.

The harness's ``results.csv`` has a column for ``nll`` (here the NLL on all test scenes) but none
for the MHD or the junction scores, and it drops a cell's other numbers. So a cell run with a
sweep directory (``roads_cell(cell, sweep=DIR)``, bound with :func:`functools.partial` by
``chirl roads bench``; a partial of a module-level function pickles to joblib and Dask workers)
also writes ``DIR/cells/<name>.json``: the cell's key and every score. The name
(:func:`cell_name`) is a hash of the cell's key, so :func:`load_results` joins each results row
to its scores by key. Repeat 0 of each learner also saves its model to ``DIR/models/<name>.pt``
for the figure. With Dask, ``DIR`` must be a file system the workers share.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import statistics
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from chirl._errors import RoadsError
from chirl.bench._cells import BenchError, Cell
from chirl.bench._store import KEY_COLUMNS, ResultStore, typed_row
from chirl.roads._learn import NULL_METHODS, TRAIN_METHODS, load_kernels, train

__all__ = [
    "CELL_OPTIONS",
    "DOMAIN",
    "METRICS",
    "cell_name",
    "cost_figure",
    "load_results",
    "plan_roads",
    "roads_cell",
    "roads_table",
    "run_roads_sweep",
]

logger = logging.getLogger(__name__)

DOMAIN = "roads"

#: options a roads cell accepts (``data`` required)
CELL_OPTIONS: tuple[str, ...] = (
    "data",
    "lr",
    "l1",
    "l2",
    "gamma",
    "batch_size",
    "scenes",
    "samples",
    "widths",
)

#: the scores of Table 1, as the cell JSON and :func:`load_results` name them
METRICS: tuple[str, ...] = ("nll_full", "mhd_full", "nll_junction", "mhd_junction")

#: display names and order of the methods in the table and the figure
METHOD_NAMES: dict[str, str] = {
    "chirl": "CHIRL",
    "hirl": "HIRL",
    "deepirl": "DeepIRL",
    "constant": "constant",
    "random": "random",
}


def cell_name(key: Sequence[str]) -> str:
    """File stem of a cell's scores and model: ``<method>-r<repeat>-<hash of the key>``.

    Parameters
    ----------
    key : sequence of str
        :attr:`chirl.bench.Cell.key` (or the ``KEY_COLUMNS`` fields of its results row).
    """
    k = dict(zip(KEY_COLUMNS, key, strict=True))
    digest = hashlib.blake2b("\x1f".join(key).encode(), digest_size=6).hexdigest()
    return f"{k['method']}-r{k['repeat']}-{digest}"


def _cell_options(cell: Cell) -> dict[str, Any]:
    if cell.domain != DOMAIN:
        raise BenchError(f"cell {cell.label()}: the roads cell function runs domain {DOMAIN!r} only")
    if cell.method not in TRAIN_METHODS:
        raise BenchError(
            f"cell {cell.label()}: unknown method {cell.method!r}; methods: {', '.join(TRAIN_METHODS)}"
        )
    opts = dict(cell.options)
    bad = sorted(set(opts) - set(CELL_OPTIONS))
    if bad:
        raise BenchError(
            f"cell {cell.label()}: unknown option(s) {', '.join(bad)}; options: {', '.join(CELL_OPTIONS)}"
        )
    if "data" not in opts:
        raise BenchError(f"cell {cell.label()}: needs the option data=DIR (the data set directory)")
    if cell.method in NULL_METHODS and cell.epochs != 0:
        raise BenchError(f"cell {cell.label()}: a null row trains nothing; plan it with 0 epochs")
    return opts


def roads_cell(cell: Cell, *, sweep: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """Train and score one driving cell (a :class:`chirl.bench.CellFunction`).

    Parameters
    ----------
    cell : Cell
        Domain ``"roads"``; method ``chirl``, ``hirl``, ``deepirl``, ``constant`` or ``random``.
    sweep : path, optional
        The sweep directory: the scores go to ``cells/<cell_name>.json`` and repeat 0's model to
        ``models/<cell_name>.pt`` (module docstring).

    Returns
    -------
    dict
        ``evd`` (NaN: no true reward), ``seconds_per_epoch``, ``epochs``, ``nll`` (= ``nll_full``),
        and as extras ``nll_full``, ``mhd_full``, ``nll_junction``, ``mhd_junction``, ``peak_rss_mb``.
    """
    opts = _cell_options(cell)
    name = cell_name(cell.key)
    save = sweep is not None and cell.repeat == 0 and cell.method not in NULL_METHODS
    kwargs: dict[str, Any] = {
        k: opts[k] for k in ("lr", "l1", "l2", "gamma", "batch_size", "scenes", "samples") if k in opts
    }
    if "widths" in opts:
        kwargs["widths"] = tuple(int(w) for w in opts["widths"])
    load_kernels()  # before the first cell's first epoch is timed
    res = train(
        opts["data"],
        cell.method,
        epochs=int(cell.epochs),
        seed=int(cell.seed),
        out=Path(sweep) / "models" / f".{name}" if save and sweep is not None else None,
        progress=False,
        **kwargs,
    )
    if res.n_train != cell.trajectories:
        raise BenchError(
            f"cell {cell.label()}: planned for {cell.trajectories} training scenes; "
            f"the data gives {res.n_train}"
        )
    out: dict[str, Any] = {
        "evd": math.nan,
        "seconds_per_epoch": res.seconds_per_epoch,
        "epochs": res.epochs,
        "nll": res.metrics["nll_full"],
        **{k: res.metrics[k] for k in METRICS},
        "peak_rss_mb": res.peak_rss_mb,
    }
    if sweep is not None:
        model = None
        if res.model_path is not None:  # one name per cell: move train's file to the cell's
            target = Path(sweep) / "models" / f"{name}.pt"
            os.replace(res.model_path, target)
            Path(res.model_path).parent.rmdir()  # the cell's own directory: no two cells share it
            model = os.path.relpath(target, sweep)
        record = {
            "key": dict(zip(KEY_COLUMNS, cell.key, strict=True)),
            "seed": int(cell.seed),
            **out,
            "n_train": res.n_train,
            "n_test": res.n_test,
            "n_junction": res.metrics["n_junction"],
            "train_nll": list(res.train_nll),
            "settings": res.settings,
            "model": model,
        }
        _write_json(Path(sweep) / "cells" / f"{name}.json", record)
    return out


def plan_roads(
    data: str | os.PathLike[str],
    methods: Sequence[str],
    repeats: int,
    epochs: int,
    *,
    options: Mapping[str, Any] | None = None,
) -> list[Cell]:
    """Plan a driving sweep: ``repeats x methods`` on one data set (null rows at 0 epochs).

    Parameters
    ----------
    data : path
        The data set directory (stored absolute in each cell's ``data`` option).
    methods : sequence of str
        Among ``chirl``, ``hirl``, ``deepirl``, ``constant``, ``random``.
    repeats : int
    epochs : int
        Epochs of each learner's cell.
    options : mapping, optional
        Further cell options (:data:`CELL_OPTIONS`: ``lr``, ``l1``, ``l2``, ``scenes``, ...).

    Returns
    -------
    list of Cell
    """
    import dataclasses

    from chirl.bench import plan_cells
    from chirl.roads._learn import _load, _scene_subset

    bad = [m for m in methods if m not in TRAIN_METHODS]
    if bad:
        raise BenchError(f"unknown method(s) {', '.join(bad)}; methods: {', '.join(TRAIN_METHODS)}")
    opts = {"data": os.path.abspath(os.fspath(data)), **dict(options or {})}
    unknown = sorted(set(opts) - set(CELL_OPTIONS))
    if unknown:
        raise BenchError(f"unknown option(s) {', '.join(unknown)}; options: {', '.join(CELL_OPTIONS)}")
    ds = _load(opts["data"])
    n_train = int(_scene_subset(ds.indices("train"), opts.get("scenes")).size)
    if n_train == 0:
        raise RoadsError(f"{ds.directory}: no training scenes")
    cells = plan_cells(DOMAIN, list(methods), [n_train], int(repeats), int(epochs), options=opts)
    return [dataclasses.replace(c, epochs=0) if c.method in NULL_METHODS else c for c in cells]


def run_roads_sweep(
    cells: Sequence[Cell],
    sweep: str | os.PathLike[str],
    *,
    jobs: int = 1,
    scheduler: Any = None,
    progress: bool = True,
    command: Sequence[str] | None = None,
) -> Any:
    """Run the cells without a row in ``sweep/results.csv`` (:func:`chirl.bench.run_sweep`, resumable).

    Parameters
    ----------
    cells : sequence of Cell
        :func:`plan_roads`'s plan.
    sweep : path
        The sweep directory (results, ``cells/`` scores, ``models/``).
    jobs, scheduler, progress, command
        As in :func:`chirl.bench.run_sweep`.

    Returns
    -------
    chirl.bench.SweepReport
    """
    import functools

    from chirl.bench import run_sweep

    out = os.path.abspath(os.fspath(sweep))
    fn = functools.partial(roads_cell, sweep=out)  # pickles: a module-level function and a string
    return run_sweep(cells, out, fn, jobs=jobs, scheduler=scheduler, progress=progress, command=command)


def _write_json(path: Path, obj: Mapping[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=1, allow_nan=True) + "\n")
    os.replace(tmp, path)  # whole files only: a reader never sees half a record


# ---- reading a sweep back --------------------------------------------------------------------------
def load_results(sweep: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """Typed rows of a roads sweep's ``results.csv``, each with its scores from ``cells/``.

    Parameters
    ----------
    sweep : path
        The sweep directory.

    Returns
    -------
    list of dict
        :func:`chirl.bench.typed_row` fields plus :data:`METRICS`, ``peak_rss_mb`` and ``model``
        (a path or None). Where a row has no cell file, ``nll_full`` is the row's ``nll`` and the
        other scores are NaN.
    """
    d = Path(sweep)
    path = d / ResultStore.FILENAME
    if not path.exists():
        raise RoadsError(f"{path}: no results file (run chirl roads bench --out {os.fspath(d)} first)")
    rows = []
    for raw in ResultStore.read(path):
        if raw["domain"] != DOMAIN:
            continue
        row = typed_row(raw)
        key = tuple(raw[c] for c in KEY_COLUMNS)
        cell_file = d / "cells" / f"{cell_name(key)}.json"
        rec: dict[str, Any] = {}
        if cell_file.exists():
            try:
                rec = json.loads(cell_file.read_text())
            except (OSError, json.JSONDecodeError) as exc:
                raise RoadsError(f"{cell_file}: unreadable cell record: {exc}") from None
        for k in METRICS:
            row[k] = float(rec.get(k, math.nan)) if rec else math.nan
        if not rec:
            row["nll_full"] = row["nll"]
        row["peak_rss_mb"] = float(rec.get("peak_rss_mb", math.nan))
        row["n_train"] = rec.get("n_train", row["trajectories"])
        row["n_test"] = rec.get("n_test")
        row["n_junction"] = rec.get("n_junction")
        model = rec.get("model")
        row["model"] = os.fspath(d / model) if model else None
        rows.append(row)
    return rows


def _latest(rows: Sequence[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    """Per method, the rows of its largest epoch count only (as the chirl figures do)."""
    top: dict[str, int] = {}
    for r in rows:
        top[r["method"]] = max(top.get(r["method"], 0), int(r["epochs"]))
    return [r for r in rows if int(r["epochs"]) == top[r["method"]]]


def _order(methods: Sequence[str]) -> list[str]:
    known = list(METHOD_NAMES)
    return sorted(set(methods), key=lambda m: (known.index(m) if m in known else len(known), m))


def _mean_sd(xs: Sequence[float]) -> tuple[float, float, int]:
    vals = [float(x) for x in xs if math.isfinite(float(x))]
    if not vals:
        return math.nan, math.nan, 0
    sd = statistics.stdev(vals) if len(vals) > 1 else math.nan  # sample sd over repeats
    return statistics.fmean(vals), sd, len(vals)


def _cell_text(xs: Sequence[float], digits: int) -> str:
    m, sd, _ = _mean_sd(xs)
    if not math.isfinite(m):
        return "-"
    return f"{m:.{digits}f}" + (f" ({sd:.{digits}f})" if math.isfinite(sd) else "")


def roads_table(rows: Sequence[Mapping[str, Any]], *, markdown: bool = False) -> str:
    """Table 1's analogue: NLL and MHD (metres), mean (sd) over repeats, per scenario and method.

    Parameters
    ----------
    rows : sequence of mapping
        :func:`load_results`'s rows (per method, only its largest epoch count is used).
    markdown : bool
        A markdown table instead of aligned text.

    Returns
    -------
    str
        A scale line (training and test scenes, epochs, repeats) and the table: rows "Full routes"
        and "Intersections" x methods, columns NLL and MHD.
    """
    sel = _latest(rows)
    if not sel:
        raise RoadsError("no roads results to tabulate")
    methods = _order([r["method"] for r in sel])
    by = {m: [r for r in sel if r["method"] == m] for m in methods}
    learners = [r for r in sel if r["method"] not in NULL_METHODS]
    epochs = sorted({int(r["epochs"]) for r in learners}) or [0]
    repeats = {m: len({int(r["repeat"]) for r in rs}) for m, rs in by.items()}
    n_train = sorted({int(r["n_train"]) for r in sel if r.get("n_train") is not None})
    n_test = sorted({int(r["n_test"]) for r in sel if r.get("n_test") is not None})
    n_junc = sorted({int(r["n_junction"]) for r in sel if r.get("n_junction") is not None})
    scale = (
        f"scale: {'/'.join(map(str, n_train)) or '?'} training scenes, "
        f"{'/'.join(map(str, n_test)) or '?'} test scenes "
        f"({'/'.join(map(str, n_junc)) or '?'} at junctions), "
        f"{'/'.join(map(str, epochs))} epochs, repeats "
        + ", ".join(f"{METHOD_NAMES.get(m, m)} {repeats[m]}" for m in methods)
        + "; mean (sd) over repeats"
    )
    header = ("Scenario", "Method", "NLL", "MHD (m)")
    lines: list[tuple[str, str, str, str]] = []
    for title, suffix in (("Full routes", "full"), ("Intersections", "junction")):
        for i, m in enumerate(methods):
            rs = by[m]
            lines.append(
                (
                    title if i == 0 or markdown else "",
                    METHOD_NAMES.get(m, m),
                    _cell_text([r[f"nll_{suffix}"] for r in rs], 2),
                    _cell_text([r[f"mhd_{suffix}"] for r in rs], 2),
                )
            )
    if markdown:
        out = ["| " + " | ".join(header) + " |", "|---|---|---:|---:|"]
        out += ["| " + " | ".join(line) + " |" for line in lines]
        return scale + "\n\n" + "\n".join(out) + "\n"
    widths = [max(len(header[c]), *(len(line[c]) for line in lines)) for c in range(4)]

    def fmt(cols: Sequence[str]) -> str:
        return "  ".join(
            col.ljust(w) if c < 2 else col.rjust(w)
            for c, (col, w) in enumerate(zip(cols, widths, strict=True))
        ).rstrip()

    return scale + "\n" + "\n".join([fmt(header), *(fmt(line) for line in lines)]) + "\n"


# ---- the learned-cost figure -----------------------------------------------------------------------
FIGURE_METHODS: tuple[str, ...] = ("chirl", "hirl", "deepirl")


def _figure_models(rows: Sequence[Mapping[str, Any]]) -> dict[str, str]:
    """Per learner, the saved model of repeat 0 at its largest epoch count."""
    out: dict[str, str] = {}
    for r in _latest(rows):
        if r["method"] in FIGURE_METHODS and int(r["repeat"]) == 0 and r.get("model"):
            out.setdefault(r["method"], str(r["model"]))
    return out


def cost_figure(
    sweep: str | os.PathLike[str],
    data: str | os.PathLike[str] | Any,
    out: str | os.PathLike[str],
    *,
    split: str = "test",
) -> Path:
    """Draw the learned costs like the paper's figure: per rule x manoeuvre, an image and each learner's cost.

    One row per context (8): a test image of that context with its demonstrated path, then the
    cost map (``-reward``) of CHIRL, HIRL and DeepIRL (repeat 0's models in ``SWEEP/models/``),
    each on its own colour scale (bright: low cost, as in the paper), with the path dotted over it.

    Parameters
    ----------
    sweep : path
        The sweep directory.
    data : path or RoadsDataset
        The data set the sweep trained on.
    out : path
        The PNG written.
    split : str
        Which split the images come from.

    Returns
    -------
    Path
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    from chirl.roads._learn import _images_tensor, _load, load_model

    ds = _load(data)
    models = {m: load_model(p) for m, p in _figure_models(load_results(sweep)).items()}
    if not models:
        raise RoadsError(f"{sweep}: no saved learner models (repeat 0 of chirl, hirl or deepirl) to draw")
    h = ds.hierarchy
    picks = []
    for ctx in h.contexts:
        cands = [int(i) for i in ds.indices(split) if ds.context(int(i)) == ctx.label]
        if cands:
            picks.append((ctx, cands[0]))
    if not picks:
        raise RoadsError(f"{ds.directory}: no {split} scenes to draw")
    cols = 1 + len(FIGURE_METHODS)
    fig, axes = plt.subplots(len(picks), cols, figsize=(2.2 * cols, 2.2 * len(picks)), squeeze=False)
    g = int(ds.grid)
    for row, (ctx, scene) in enumerate(picks):
        img = ds.images([scene])
        path = ds.path(scene)
        inside = path[(path[:, 0] >= 0) & (path[:, 0] < g) & (path[:, 1] >= 0) & (path[:, 1] < g)]
        ax = axes[row, 0]
        ax.imshow(img[0])
        scale = img.shape[1] / g
        ax.plot((inside[:, 1] + 0.5) * scale, (inside[:, 0] + 0.5) * scale, color="red", lw=1)
        ax.set_ylabel(ctx.label.replace("/", "\n"), fontsize=7)
        for c, m in enumerate(FIGURE_METHODS, start=1):
            ax = axes[row, c]
            model = models.get(m)
            if model is None:
                ax.text(0.5, 0.5, "no model", ha="center", va="center", transform=ax.transAxes)
            else:
                with torch.no_grad():
                    r = model(_images_tensor(img, torch.device("cpu")), [ctx])[0].numpy()
                # bright = low cost (high reward), as in the paper's figure; the path dotted so
                # the cells under it stay visible
                ax.imshow(-r, cmap="viridis_r")
                ax.plot(inside[:, 1], inside[:, 0], color="red", lw=0.6, ls=":")
            if row == 0:
                ax.set_title(f"{METHOD_NAMES[m]} cost (bright: low)", fontsize=9)
        if row == 0:
            axes[0, 0].set_title(f"image ({split} scene)", fontsize=9)
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    p = Path(out)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p
