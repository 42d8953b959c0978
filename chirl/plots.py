"""Figures of the seed paper from sweep results alone (``results.csv`` written by ``chirl bench``).

* :func:`figure_comparison` (paper Figure 4): one row of panels per domain, EVD and training
  time (seconds per epoch) against the number of trajectories on a log axis; a mean line and a
  standard-deviation band per method.
* :func:`figure_ablation` (Figure 5a): the same two panels on Taxi for CHIRL, HIRL (data
  sharing) and CHIRL without state abstraction.
* :func:`figure_scaling` (Figure 5b): seconds per epoch (and EVD) against the Taxi grid side,
  per method, with the ratio of each method's time to CHIRL's written at the largest grid.
* :func:`summary_tables`: the numbers behind the figures as markdown tables (mean ± sd and the
  number of repeats per cell), written beside them as ``tables.md``.

Nothing is recomputed: every number is a mean or standard deviation (``ddof=1``; 0 for a single
repeat) over the rows of a group. A group is one method with one set of options (the ``options``
column: its hyper-parameters), so an untuned and a tuned sweep, or the settings of a ``chirl tune``
grid, are separate lines and columns, never averaged together. ``chirl plot DIR [DIR ...]``
writes every figure the rows support, as PNG and SVG. matplotlib is the optional ``plot`` extra;
figures are built without pyplot, so no display is needed.
"""

from __future__ import annotations

import argparse
import importlib
import io
import json
import logging
import math
import os
import sys
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from chirl._errors import CHIRLError
from chirl.bench._cells import BenchError
from chirl.bench._store import ResultStore, typed_row

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = [
    "PlotError",
    "METHOD_STYLE",
    "Series",
    "add_plot_arguments",
    "figure_ablation",
    "figure_comparison",
    "figure_scaling",
    "load_results",
    "plot_results",
    "run_plot",
    "series",
    "summary_tables",
]


class PlotError(CHIRLError, ValueError):
    """Nothing to plot (no rows, too few grid sides), an unknown metric, or matplotlib missing."""


logger = logging.getLogger(__name__)

#: label and colour of each method (others get the next colours of matplotlib's cycle)
METHOD_STYLE: dict[str, tuple[str, str]] = {
    "chirl": ("CHIRL", "#1f77b4"),
    "hirl": ("HIRL", "#ff7f0e"),
    "deepirl": ("DeepMaxEntIRL", "#2ca02c"),
    "maxent": ("MaxEnt", "#d62728"),
    "chirl-noabs": ("CHIRL-NoAbs", "#9467bd"),
    "random": ("random (null)", "#7f7f7f"),
    "constant-flat": ("constant-flat (null)", "#bcbd22"),
    "constant-hierarchical": ("constant-hierarchical (null)", "#17becf"),
}
#: the null rows: they learn nothing, so they have no epochs and no training time
NULL_METHODS = ("random", "constant-flat", "constant-hierarchical")
_EXTRA_COLOURS = ("#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf")

DOMAIN_TITLES = {"goalnav": "GoalNav", "jctnav": "JctNav", "taxi": "Taxi"}
DOMAIN_ORDER = ("goalnav", "jctnav", "taxi")
FIGURES = ("figure4", "figure5a", "figure5b")
"""The figures :func:`plot_results` can write (the paper's Figures 4, 5a and 5b)."""

DEFAULT_SIZES = {"taxi": 5, "goalnav": 5, "jctnav": 32}  # the domains' default grid sides

#: domains whose sweeps the plots refuse, with the commands that draw them instead
UNSUPPORTED_DOMAINS = {
    "roads": (
        "`chirl roads table DIR [--markdown]` for the NLL table and "
        "`chirl roads figure DIR --data DATA --out costs.png` for the learned-cost figure "
        "(docs/driving.md)"
    ),
}

METRIC_LABELS = {
    "evd": "EVD",
    "evd_normalized": "EVD / |R*|_1",
    "evd_fraction": "EVD / EVD(random)",
    "nll": "NLL",
    "heldout_nll": "held-out NLL per pair",
    "seconds_per_epoch": "seconds per epoch",
    "success_rate": "success rate",
}


# ---- reading -------------------------------------------------------------------------------------
def load_results(sources: Iterable[str | os.PathLike[str]]) -> list[dict[str, Any]]:
    """Rows of one or more sweeps, typed: ints, floats, ``size`` an int (the domain default when blank).

    Parameters
    ----------
    sources : iterable of path
        Sweep directories (holding ``results.csv``) or results files.

    Returns
    -------
    list of dict
        One dict per row with the columns of :data:`chirl.bench.COLUMNS`. A row is identified by
        its cell key (domain, size, method, trajectories, repeat, epochs) and its options: a row
        present in two sources with the same key and options is the same experiment and is kept
        once; rows that differ in options are different experiments and are all kept.

    Raises
    ------
    PlotError
        A missing or corrupt results file, or a sweep of a domain the plots do not draw
        (:data:`UNSUPPORTED_DOMAINS`: a ``chirl roads bench`` sweep), naming the file or
        directory.
    """
    rows: list[dict[str, Any]] = []
    seen: set[tuple[Any, ...]] = set()
    for src in sources:
        p = Path(src)
        path = p / ResultStore.FILENAME if p.is_dir() else p
        if not path.exists():
            raise PlotError(f"no results file at {os.fspath(path)!r}")
        try:
            raws = ResultStore.read(path)
        except BenchError as exc:  # a corrupt file: the store's message names the file and line
            raise PlotError(str(exc)) from None
        for raw in raws:
            row = typed_row(raw)
            if row["domain"] in UNSUPPORTED_DOMAINS:
                where = os.fspath(p)
                raise PlotError(
                    f"{where!r} is a sweep of domain {row['domain']!r}, which chirl plot does not draw "
                    f"(its rows have no EVD and no grid side); use "
                    f"{UNSUPPORTED_DOMAINS[row['domain']].replace('DIR', where)}"
                )
            if row["size"] is None:
                row["size"] = DEFAULT_SIZES.get(row["domain"], 0)
            key = tuple(
                row[c] for c in ("domain", "size", "method", "trajectories", "repeat", "epochs", "options")
            )
            if key in seen:
                continue
            seen.add(key)
            rows.append(row)
    return rows


@dataclass(frozen=True)
class Series:
    """One line of a figure: the mean and standard deviation of a metric along ``x``.

    One line is one method with one set of options (the rows' ``options`` column).
    """

    method: str  # method name
    x: np.ndarray  # [n] x values, increasing
    mean: np.ndarray  # [n] mean of the metric over the rows at each x
    std: np.ndarray  # [n] sample standard deviation (ddof=1; 0 for one row)
    count: np.ndarray  # [n] int: rows (repeats) at each x
    options: str = ""  # the rows' options column (JSON)
    variant: int = 0  # index of these options among the method's in the rows (0: the first or only)


def _parse_options(options: str) -> dict[str, Any]:
    """Return the options column as a dict (a value that is not a JSON object: one option, ``options``)."""
    try:
        parsed = json.loads(options) if options else {}
    except ValueError:
        return {"options": options}
    return parsed if isinstance(parsed, dict) else {"options": options}


def _option_value(v: Any) -> str:
    return v if isinstance(v, str) else json.dumps(v)


def _setting_keys(rows: Iterable[Mapping[str, Any]]) -> dict[tuple[str, str], tuple[str, int]]:
    """Name each (method, options) of the rows: ``(key, variant)``.

    The key is the method name when the rows hold one set of options of that method, else
    ``"method (k=v, ...)"`` with the options whose values differ between the method's sets
    (``k=default`` where a set does not give ``k``); ``variant`` numbers a method's sets from 0.
    """
    by_method: dict[str, list[str]] = {}
    for r in rows:
        opts = by_method.setdefault(r["method"], [])
        if r["options"] not in opts:
            opts.append(r["options"])
    out: dict[tuple[str, str], tuple[str, int]] = {}
    for m, opts in by_method.items():
        if len(opts) == 1:
            out[(m, opts[0])] = (m, 0)
            continue
        parsed = [_parse_options(o) for o in opts]
        names = sorted({k for p in parsed for k in p})
        differ = [k for k in names if len({json.dumps(p[k]) if k in p else None for p in parsed}) > 1]
        if not differ:  # the same options written differently: name them by the column itself
            differ, parsed = ["options"], [{"options": o} for o in opts]
        for i, (o, p) in enumerate(zip(opts, parsed, strict=True)):
            parts = [f"{k}={_option_value(p[k])}" if k in p else f"{k}=default" for k in differ]
            out[(m, o)] = (f"{m} ({', '.join(parts)})", i)
    return out


def series(rows: Sequence[Mapping[str, Any]], metric: str, *, x: str = "trajectories") -> dict[str, Series]:
    """Mean and standard deviation of ``metric`` per (method, options) and ``x`` value (NaN rows skipped).

    Rows of one method with different options (hyper-parameters) are separate series: they are
    different experiments, so they are never averaged together.

    Parameters
    ----------
    rows : sequence of mapping
        Typed rows (:func:`load_results`), already restricted to one panel.
    metric : str
        A float column (``evd``, ``seconds_per_epoch``, ...).
    x : str
        The grouping column (``trajectories`` or ``size``).

    Returns
    -------
    dict
        key -> :class:`Series`, in the order methods first appear, a method's sets of options in
        the order they first appear. The key is the method name where the rows hold one set of
        options of it, else ``"method (k=v, ...)"`` naming the options that differ between its
        sets (e.g. ``"chirl (l1=0.001, lr=0.05)"``).
    """
    keys = _setting_keys(rows)
    groups: dict[tuple[str, str], dict[int, list[float]]] = defaultdict(lambda: defaultdict(list))
    for r in rows:
        v = float(r[metric])
        g = groups[(r["method"], r["options"])]  # also keeps the setting's place in the order
        if math.isfinite(v):
            g[int(r[x])].append(v)
    first: dict[str, int] = {}  # method -> rank of its first appearance
    for m, _o in groups:
        first.setdefault(m, len(first))
    out = {}
    for (m, o), by_x in sorted(groups.items(), key=lambda kv: (first[kv[0][0]], keys[kv[0]][1])):
        if not by_x:
            continue
        xs = np.array(sorted(by_x), dtype=np.int64)
        vals = [np.asarray(by_x[int(k)]) for k in xs]
        key, variant = keys[(m, o)]
        out[key] = Series(
            method=m,
            x=xs,
            mean=np.array([v.mean() for v in vals]),
            std=np.array([v.std(ddof=1) if v.size > 1 else 0.0 for v in vals]),
            count=np.array([v.size for v in vals], dtype=np.int64),
            options=o,
            variant=variant,
        )
    return out


def _latest_epochs(rows: Sequence[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    """Per (domain, size, method, options), keep the rows of the largest epoch count."""
    best: dict[tuple[Any, ...], int] = {}
    for r in rows:
        k = (r["domain"], r["size"], r["method"], r["options"])
        best[k] = max(best.get(k, 0), r["epochs"])
    kept = [r for r in rows if r["epochs"] == best[(r["domain"], r["size"], r["method"], r["options"])]]
    if len(kept) < len(rows):
        logger.info(
            "plots: %d rows with fewer epochs than their group's largest are left out", len(rows) - len(kept)
        )
    return kept


def _select(
    rows: Sequence[Mapping[str, Any]],
    *,
    domain: str,
    size: int | None = None,
    methods: Sequence[str] | None = None,
) -> list[Mapping[str, Any]]:
    sel = [r for r in rows if r["domain"] == domain and (methods is None or r["method"] in methods)]
    if size is not None:
        sel = [r for r in sel if r["size"] == size]
    return sel


def _panel_size(rows: Sequence[Mapping[str, Any]], domain: str) -> int | None:
    """Grid side shown for a domain in Figure 4: its default when present, else its smallest."""
    sizes = {r["size"] for r in rows if r["domain"] == domain}
    if not sizes:
        return None
    d = DEFAULT_SIZES.get(domain)
    return d if d in sizes else min(sizes)


# ---- drawing -------------------------------------------------------------------------------------
def _mpl() -> Any:
    try:
        return importlib.import_module("matplotlib.figure")
    except ImportError as exc:  # pragma: no cover - optional extra
        raise PlotError("chirl.plots needs matplotlib (the optional 'plot' extra)") from exc


def _style(method: str, order: list[str]) -> tuple[str, str]:
    if method in METHOD_STYLE:
        return METHOD_STYLE[method]
    if method not in order:
        order.append(method)
    return method, _EXTRA_COLOURS[order.index(method) % len(_EXTRA_COLOURS)]


_VARIANT_LINES = ("--", ":", "-.")
_VARIANT_MARKERS = ("s", "^", "v", "D", "P", "X")


def _label(key: str, method: str) -> str:
    """Display name of a series: the method's label, then the options the key names (if any)."""
    return METHOD_STYLE.get(method, (method,))[0] + key[len(method) :]


def _line_kwargs(s: Series) -> dict[str, Any]:
    """Line style of a series: the method's first options solid with dots; later ones dashed etc."""
    if s.variant == 0:
        return {"marker": "o"}
    v = s.variant - 1
    return {
        "linestyle": _VARIANT_LINES[v % len(_VARIANT_LINES)],
        "marker": _VARIANT_MARKERS[(v // len(_VARIANT_LINES)) % len(_VARIANT_MARKERS)],
    }


def _draw(
    ax: Axes, data: Mapping[str, Series], *, log_y: bool = False, extra: list[str] | None = None
) -> None:
    extra = [] if extra is None else extra
    for key, s in data.items():
        colour = _style(s.method, extra)[1]
        z = 3 if s.method == "chirl" else 2  # CHIRL on top where lines coincide
        ax.plot(
            s.x,
            s.mean,
            color=colour,
            label=_label(key, s.method),
            markersize=3,
            linewidth=1.5,
            zorder=z,
            **_line_kwargs(s),
        )
        lo, hi = s.mean - s.std, s.mean + s.std
        if log_y:
            lo = np.where(lo > 0, lo, s.mean * 0.5)  # a band below zero has no place on a log axis
        ax.fill_between(s.x, lo, hi, color=colour, alpha=0.2, linewidth=0)
    if log_y:
        ticker = importlib.import_module("matplotlib.ticker")
        ax.set_yscale("log")
        ax.yaxis.set_major_locator(ticker.LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
        ax.yaxis.set_major_formatter(ticker.FuncFormatter(lambda v, _pos: f"{v:g}"))
        ax.yaxis.set_minor_formatter(ticker.NullFormatter())
    ax.grid(True, which="major", alpha=0.3)


def _legend(fig: Figure, axes: Iterable[Axes]) -> None:
    """One legend for the figure, above the panels, with every method drawn in any panel."""
    handles: dict[str, Any] = {}
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(lab, h)
    # at most five entries a row: eight methods in one row are wider than a two-panel figure; fewer
    # where the labels name options and five columns would be wider than the figure
    labels = list(handles)
    ncols = max(1, min(len(labels), 5))
    while ncols > 1 and _legend_width(labels, ncols) > _LEGEND_CHARS:
        ncols -= 1
    fig.legend(list(handles.values()), labels, loc="outside upper center", ncols=ncols, fontsize=8)


#: characters of 8-point legend text (handles and gaps included) that fit across an 8-inch figure
_LEGEND_CHARS = 130


def _legend_width(labels: Sequence[str], ncols: int) -> int:
    """Rough width in characters of a legend with ``ncols`` columns (filled column by column)."""
    rows = -(-len(labels) // ncols)
    columns = [labels[i : i + rows] for i in range(0, len(labels), rows)]
    return sum(max(len(lab) for lab in col) + 6 for col in columns)  # 6: the handle and the gap


def _log2_x(ax: Axes, xs: Iterable[int]) -> None:
    ticks = sorted(set(int(v) for v in xs))
    ax.set_xscale("log", base=2)
    ax.set_xticks(ticks)
    ax.set_xticklabels([str(t) for t in ticks])
    ax.minorticks_off()


def figure_comparison(
    rows: Sequence[Mapping[str, Any]],
    *,
    metric: str = "evd",
    domains: Sequence[str] | None = None,
    methods: Sequence[str] | None = ("chirl", "hirl", "deepirl", "maxent"),
) -> Figure:
    """Paper Figure 4: per domain, EVD and seconds per epoch against the number of trajectories.

    Parameters
    ----------
    rows : sequence of mapping
        Typed rows (:func:`load_results`).
    metric : str
        The EVD column to show: ``evd`` (raw), ``evd_normalized`` or ``evd_fraction``.
    domains : sequence of str, optional
        Rows of panels, default every domain in the rows (GoalNav, JctNav, Taxi first).
    methods : sequence of str, optional
        Methods drawn (``None``: all).

    Returns
    -------
    matplotlib.figure.Figure
    """
    rows = _latest_epochs(rows)
    present = list(dict.fromkeys(r["domain"] for r in rows))
    if domains is None:
        domains = [d for d in DOMAIN_ORDER if d in present] + [d for d in present if d not in DOMAIN_ORDER]
    if not domains:
        raise PlotError("no rows to plot")
    fig = _mpl().Figure(figsize=(8.0, 2.6 * len(domains)), layout="constrained")
    axes = fig.subplots(len(domains), 2, squeeze=False)
    extra: list[str] = []
    for i, d in enumerate(domains):
        size = _panel_size(rows, d)
        sel = _select(rows, domain=d, size=size, methods=methods)
        if not sel:
            raise PlotError(f"no rows for domain {d!r}")
        ev = series(sel, metric)
        tm = series([r for r in sel if r["method"] not in NULL_METHODS], "seconds_per_epoch")
        _draw(axes[i, 0], ev, extra=extra)
        _draw(axes[i, 1], tm, log_y=True, extra=extra)
        xs = [r["trajectories"] for r in sel]
        epochs = sorted({r["epochs"] for r in sel if r["method"] not in NULL_METHODS}) or [0]
        reps = max((int(s.count.max()) for s in ev.values()), default=0)
        title = DOMAIN_TITLES.get(d, d) + ("" if size == DEFAULT_SIZES.get(d) else f" {size}x{size}")
        for j, what in enumerate((METRIC_LABELS.get(metric, metric), "training time (s / epoch)")):
            ax = axes[i, j]
            _log2_x(ax, xs)
            ax.set_title(f"{title}: {what}", fontsize=10)
            ax.set_ylabel(what)
            if i == len(domains) - 1:
                ax.set_xlabel("number of trajectories")
        axes[i, 0].annotate(
            f"{'/'.join(map(str, epochs))} epochs, up to {reps} repeats",
            xy=(0.98, 0.95),
            xycoords="axes fraction",
            ha="right",
            va="top",
            fontsize=7,
            color="0.35",
        )
    _legend(fig, axes.ravel())
    return fig


def figure_ablation(
    rows: Sequence[Mapping[str, Any]],
    *,
    metric: str = "evd",
    domain: str = "taxi",
    methods: Sequence[str] = ("chirl", "hirl", "chirl-noabs"),
) -> Figure:
    """Paper Figure 5a: data sharing (CHIRL vs HIRL) and state abstraction (CHIRL vs CHIRL-NoAbs).

    Parameters
    ----------
    rows : sequence of mapping
        Typed rows (:func:`load_results`).
    metric : str
        The EVD column shown.
    domain : str
        Default Taxi (the paper's ablation task), at its default grid side when present.
    methods : sequence of str

    Returns
    -------
    matplotlib.figure.Figure
    """
    rows = _latest_epochs(rows)
    size = _panel_size(rows, domain)
    sel = _select(rows, domain=domain, size=size, methods=methods)
    if not sel:
        raise PlotError(f"no rows of {', '.join(methods)} on {domain!r} for the ablation figure")
    fig = _mpl().Figure(figsize=(8.0, 2.9), layout="constrained")
    ax_e, ax_t = fig.subplots(1, 2)
    _draw(ax_e, series(sel, metric))
    _draw(ax_t, series(sel, "seconds_per_epoch"), log_y=True)
    xs = [r["trajectories"] for r in sel]
    name = DOMAIN_TITLES.get(domain, domain)
    for ax, what in ((ax_e, METRIC_LABELS.get(metric, metric)), (ax_t, "training time (s / epoch)")):
        _log2_x(ax, xs)
        ax.set_xlabel("number of trajectories")
        ax.set_ylabel(what)
        ax.set_title(f"{name} ablation: {what}", fontsize=10)
    _legend(fig, (ax_e, ax_t))
    return fig


def figure_scaling(
    rows: Sequence[Mapping[str, Any]],
    *,
    metric: str = "evd",
    domain: str = "taxi",
    methods: Sequence[str] | None = ("chirl", "chirl-noabs", "hirl", "deepirl"),
    trajectories: int | None = None,
    reference: str = "chirl",
) -> Figure:
    """Paper Figure 5b: seconds per epoch and EVD against the grid side (Taxi 5x5 -> 20x20).

    Parameters
    ----------
    rows : sequence of mapping
        Typed rows (:func:`load_results`) with at least two grid sides of ``domain``.
    metric : str
        The EVD column of the right-hand panel.
    domain : str
    methods : sequence of str, optional
    trajectories : int, optional
        Data size shown; default the largest one present at every grid side (with one epoch count
        present at every side: the largest such).
    reference : str
        Method whose time the others are divided by in the annotations (``DeepMaxEntIRL / CHIRL``);
        no ratios are written when the rows hold several sets of options of it.

    Returns
    -------
    matplotlib.figure.Figure
    """
    sel = _select(rows, domain=domain, methods=methods)
    sizes = sorted({r["size"] for r in sel})
    if len(sizes) < 2:
        raise PlotError(f"the scaling figure needs rows at two or more grid sides of {domain!r}: {sizes}")
    # one setting (data size, epochs) present at every grid side: the largest data size, then epochs
    settings = set.intersection(
        *({(r["trajectories"], r["epochs"]) for r in sel if r["size"] == s} for s in sizes)
    )
    if trajectories is not None:
        settings = {t for t in settings if t[0] == trajectories}
    if not settings:
        raise PlotError(
            f"no (trajectories, epochs) setting is present at every grid side {sizes} of {domain!r}"
        )
    trajectories, epochs = max(settings)
    sel = [r for r in sel if (r["trajectories"], r["epochs"]) == (trajectories, epochs)]
    fig = _mpl().Figure(figsize=(8.0, 3.0), layout="constrained")
    ax_t, ax_e = fig.subplots(1, 2)
    tm = series(sel, "seconds_per_epoch", x="size")
    _draw(ax_t, tm, log_y=True)
    _draw(ax_e, series(sel, metric, x="size"))
    refs = [s for s in tm.values() if s.method == reference]
    ref = refs[0] if len(refs) == 1 else None  # several settings of the reference: no one ratio
    if ref is not None:
        ax_t.text(
            0.03,
            0.97,
            f"at {sizes[-1]}x{sizes[-1]}: time / {_style(reference, [])[0]}'s",
            transform=ax_t.transAxes,
            fontsize=7,
            va="top",
            color="0.35",
        )
        for s in tm.values():
            if s is ref or s.x[-1] != ref.x[-1]:
                continue
            ratio = s.mean[-1] / ref.mean[-1]
            ax_t.annotate(
                f"{ratio:.0f}x" if ratio >= 10 else f"{ratio:.1f}x",
                xy=(s.x[-1], s.mean[-1]),
                xytext=(4, 0),
                textcoords="offset points",
                fontsize=7,
                va="center",
                color=_style(s.method, [])[1],
            )
    name = DOMAIN_TITLES.get(domain, domain)
    for ax, what in ((ax_t, "training time (s / epoch)"), (ax_e, METRIC_LABELS.get(metric, metric))):
        ax.set_xscale("log", base=2)
        ax.set_xticks(sizes)
        ax.set_xticklabels([f"{s}x{s}" for s in sizes])
        ax.set_xlim(sizes[0] / 1.15, sizes[-1] * 1.3)  # room for the ratio labels
        ax.minorticks_off()
        ax.set_xlabel("grid")
        ax.set_ylabel(what)
        ax.set_title(f"{name}, {trajectories} trajectories, {epochs} epochs: {what}", fontsize=9)
    _legend(fig, (ax_t, ax_e))
    return fig


# ---- files ---------------------------------------------------------------------------------------
def _check_formats(formats: str | Sequence[str]) -> list[str]:
    """Return the figure formats, lower-cased and without repeats, checked against matplotlib's.

    Parameters
    ----------
    formats : str or sequence of str
        Format names (file extensions: ``png``, ``svg``, ``pdf``, ...); a string is one format.

    Raises
    ------
    PlotError
        When there is none, one is not a string, or matplotlib cannot write one: not among the
        formats it names (the message lists them), or it fails to write a small test figure in
        that format to memory (e.g. ``pgf`` without LaTeX).
    """
    items = [formats] if isinstance(formats, str) else list(formats)
    if not items:
        raise PlotError("give at least one figure format (e.g. png,svg)")
    bad_kind = [f for f in items if not isinstance(f, str)]
    if bad_kind:
        raise PlotError(f"figure formats must be names (str); got {bad_kind[0]!r}")
    names = list(dict.fromkeys(f.strip().lower() for f in items))
    if "" in names:
        raise PlotError(f"empty figure format in {items!r}; give names such as png,svg")
    supported = _mpl().Figure().canvas.get_supported_filetypes()
    unknown = [f for f in names if f not in supported]
    if unknown:
        raise PlotError(
            f"unknown figure format(s) {', '.join(map(repr, unknown))}; matplotlib writes: "
            f"{', '.join(sorted(supported))}"
        )
    probe = _mpl().Figure(figsize=(1.0, 1.0))  # every format written once to memory, before any file
    probe.subplots().plot([0, 1], [0, 1], label="x")
    probe.legend()
    for fmt in names:
        try:
            _savefig(probe, io.BytesIO(), fmt)
        except Exception as exc:  # matplotlib's and Pillow's errors vary by format and backend
            raise PlotError(f"matplotlib cannot write figure format {fmt!r} here: {exc}") from exc
    return names


#: ``savefig`` metadata per format: the keys that would make two runs' files differ, cleared. Only
#: these formats are given metadata; the Pillow formats (jpg, tif, webp, gif, avif) and raw/rgba
#: refuse the argument, and pgf does not take it.
_METADATA: dict[str, dict[str, Any]] = {
    "png": {"Software": None},
    "svg": {"Date": None},
    "svgz": {"Date": None},
    "pdf": {"CreationDate": None},
}


def _savefig(fig: Figure, target: Path | io.BytesIO, fmt: str) -> None:
    """Write ``fig`` in format ``fmt`` (150 dpi, fixed SVG ids, no timestamps where there are any)."""
    kwargs: dict[str, Any] = {"metadata": _METADATA[fmt]} if fmt in _METADATA else {}
    mpl = importlib.import_module("matplotlib")
    with mpl.rc_context({"svg.hashsalt": "chirl.plots"}):  # no timestamp, fixed ids: same data, same file
        fig.savefig(target, format=fmt, dpi=150, **kwargs)


def _save(fig: Figure, stem: Path, formats: Sequence[str]) -> list[Path]:
    out = []
    for fmt in formats:
        path = stem.with_suffix("." + fmt)
        _savefig(fig, path, fmt)
        out.append(path)
    return out


def plot_results(
    sources: Iterable[str | os.PathLike[str]],
    out: str | os.PathLike[str] | None = None,
    *,
    metric: str = "evd",
    formats: Sequence[str] = ("png", "svg"),
    figures: Sequence[str] | None = None,
) -> list[Path]:
    """Write every figure the results support (``figure4``, ``figure5a``, ``figure5b``) and ``tables.md``.

    ``figure4`` needs two data sizes of some domain, ``figure5a`` CHIRL with HIRL or CHIRL-NoAbs
    on Taxi, ``figure5b`` two or more Taxi grid sides.

    Parameters
    ----------
    sources : iterable of path
        Sweep directories or results files.
    out : path, optional
        Output directory, default ``figures/`` in the first source directory.
    metric : str
        EVD column shown (``evd``, ``evd_normalized``, ``evd_fraction``).
    formats : sequence of str
        File formats (matplotlib names), at least one; checked before anything is written.
    figures : sequence of str, optional
        Only these of ``figure4``, ``figure5a``, ``figure5b`` (default: every one the rows support).

    Returns
    -------
    list of Path
        The files written.

    Raises
    ------
    PlotError
        Before anything is written: no format, a format matplotlib cannot write (the names of
        ``Figure().canvas.get_supported_filetypes()``), an unknown figure or metric, or no rows.
    """
    formats = _check_formats(formats)
    want = set(FIGURES if figures is None else figures)
    unknown = sorted(want - set(FIGURES))
    if unknown:
        raise PlotError(f"unknown figure(s) {', '.join(unknown)}; figures: {', '.join(FIGURES)}")
    srcs = [Path(s) for s in sources]
    if not srcs:
        raise PlotError("give at least one sweep directory")
    rows = load_results(srcs)
    if not rows:
        raise PlotError(f"no rows in {', '.join(map(str, srcs))}")
    if metric not in METRIC_LABELS:
        raise PlotError(f"unknown metric {metric!r}; metrics: {', '.join(METRIC_LABELS)}")
    dest = Path(out) if out is not None else (srcs[0] if srcs[0].is_dir() else srcs[0].parent) / "figures"
    dest.mkdir(parents=True, exist_ok=True)
    written = []
    sizes_seen: dict[tuple[str, int], set[int]] = defaultdict(set)
    for r in rows:
        sizes_seen[(r["domain"], r["size"])].add(r["trajectories"])
    if "figure4" in want and any(len(v) >= 2 for v in sizes_seen.values()):  # a curve needs two sizes
        written += _save(figure_comparison(rows, metric=metric, methods=None), dest / "figure4", formats)
    methods = {r["method"] for r in rows if r["domain"] == "taxi"}
    if "figure5a" in want and ({"chirl", "hirl"} <= methods or {"chirl", "chirl-noabs"} <= methods):
        written += _save(figure_ablation(rows, metric=metric), dest / "figure5a", formats)
    if "figure5b" in want and len({r["size"] for r in rows if r["domain"] == "taxi"}) >= 2:
        written += _save(figure_scaling(rows, metric=metric), dest / "figure5b", formats)
    tables = dest / "tables.md"
    metrics = tuple(
        dict.fromkeys((metric, "evd_normalized", "success_rate", "heldout_nll", "seconds_per_epoch"))
    )
    tables.write_text(summary_tables(rows, metrics), encoding="utf-8")
    written.append(tables)
    for p in written:
        logger.info("wrote %s", p)
    return written


def _fmt(mean: float, sd: float) -> str:
    """``mean ± sd`` with three significant digits."""
    return f"{mean:.3g} ± {sd:.2g}"


def summary_tables(
    rows: Sequence[Mapping[str, Any]],
    metrics: Sequence[str] = ("evd", "evd_normalized", "success_rate", "heldout_nll", "seconds_per_epoch"),
) -> str:
    """Markdown tables of the rows, one per (domain, grid side) and metric.

    Each table has one line per number of trajectories and one column per method (per method and
    options where the panel holds several sets of options of a method, headed e.g.
    ``CHIRL (l1=0.001, lr=0.05)``); a cell is ``mean ± sd (n)`` over the ``n`` repeats.

    Parameters
    ----------
    rows : sequence of mapping
        Typed rows (:func:`load_results`); per (domain, size, method, options) only the largest
        epoch count is kept, as in the figures.
    metrics : sequence of str
        Float columns tabulated (the null rows, which train nothing, are left out of
        ``seconds_per_epoch`` and ``heldout_nll``; a metric no row has is left out).

    Returns
    -------
    str
        Markdown, one ``###`` heading per table.
    """
    rows = _latest_epochs(rows)
    order = list(METHOD_STYLE)
    panels = sorted(
        {(r["domain"], r["size"]) for r in rows},
        key=lambda k: (DOMAIN_ORDER.index(k[0]) if k[0] in DOMAIN_ORDER else len(DOMAIN_ORDER), k),
    )
    out: list[str] = []
    for domain, size in panels:
        sel = _select(rows, domain=domain, size=size)
        keys = _setting_keys(sel)  # (method, options) -> (column key, variant)
        every = sorted(
            keys.items(),
            key=lambda kv: (order.index(kv[0][0]) if kv[0][0] in order else 99, kv[0][0], kv[1][1]),
        )
        epochs = sorted({r["epochs"] for r in sel if r["method"] not in NULL_METHODS}) or [0]
        for metric in metrics:
            learned_only = metric in ("seconds_per_epoch", "heldout_nll")
            columns = [(key, m) for (m, _o), (key, _v) in every if not learned_only or m not in NULL_METHODS]
            shown = {m for _k, m in columns}
            if not any(math.isfinite(r[metric]) for r in sel if r["method"] in shown):
                continue
            by = series(sel, metric)
            title = DOMAIN_TITLES.get(domain, domain)
            ep = "/".join(map(str, epochs))
            out.append(f"### {title} {size}x{size}: {METRIC_LABELS.get(metric, metric)} ({ep} epochs)\n")
            out.append("| trajectories | " + " | ".join(_label(k, m) for k, m in columns) + " |")
            out.append("|---" * (len(columns) + 1) + "|")
            xs = sorted({int(x) for sr in by.values() for x in sr.x})
            for x in xs:
                cells = []
                for k, _m in columns:
                    sr = by.get(k)
                    hit = np.flatnonzero(sr.x == x) if sr is not None else np.zeros(0, dtype=np.int64)
                    if sr is None or hit.size == 0:
                        cells.append("")
                        continue
                    i = int(hit[0])
                    cells.append(f"{_fmt(float(sr.mean[i]), float(sr.std[i]))} ({int(sr.count[i])})")
                out.append(f"| {x} | " + " | ".join(cells) + " |")
            out.append("")
    return "\n".join(out)


def add_plot_arguments(p: argparse.ArgumentParser) -> None:
    """Add ``chirl plot``'s arguments to a (sub-command) parser."""
    p.add_argument("dirs", nargs="+", help="sweep directories (or results.csv files) written by chirl bench")
    p.add_argument("--out", default=None, help="output directory (default DIR/figures)")
    p.add_argument("--metric", default="evd", choices=sorted(METRIC_LABELS), help="EVD column (default evd)")
    p.add_argument("--formats", default="png,svg", help="comma-separated file formats (default png,svg)")
    p.add_argument(
        "--figures",
        default=None,
        help="comma-separated subset of figure4,figure5a,figure5b (default: all the rows support)",
    )


def run_plot(a: argparse.Namespace) -> int:
    """Run ``chirl plot`` from parsed arguments; prints the files written."""
    formats = [f.strip() for f in a.formats.split(",") if f.strip()]  # none: plot_results refuses
    figures = None if a.figures is None else [f.strip() for f in a.figures.split(",") if f.strip()]
    written = plot_results(a.dirs, a.out, metric=a.metric, formats=formats, figures=figures)
    for p in written:
        print(p)
    if not written:
        print(
            "chirl plot: no figure: the rows hold one data size per domain and one Taxi grid side",
            file=sys.stderr,
        )
    return 0
