"""The real cell function: one ``chirl train`` run (:func:`chirl.training.train`) on a sweep cell.

A cell's ``size`` is the domain's grid side (``--size``). JctNav's road map is drawn per repeat
(``map_seed`` = the repeat, unless the cell's options fix it). The options are split between the
domain (:data:`chirl.training.DOMAIN_OPTIONS`: ``slip``, ``terminals``, ``map_seed``, ``gamma``), the
learner's hyper-parameters (``lr``, ``l1``, ``l2``; default the paper's for the domain), the
evaluation (``episodes``, default 200; ``heldout``, held-out trajectories whose NLL per pair is the
``heldout_nll`` column, default 0: none) and further learner keyword arguments
(``learner_options``, a mapping). The EM options (:data:`EM_OPTIONS`) reach the EM cells only, so
one sweep can hold ``chirl`` and ``chirl-em``: ``em_iterations`` every ``chirl-em*`` cell, and
``labelled`` the ``chirl-em-semi`` cells (``chirl-em`` never uses a label). An EM cell's seed is
the ``chirl`` cell's of its repeat and data size (:func:`~chirl.bench.plan_cells`), so EM and
labelled CHIRL are compared on the same trajectories. The
option ``jsonl`` (a file path) appends every cell's whole :func:`~chirl.training.train` object as
one JSON line, keys the results file has no column for (``label_accuracy``, ``em_loglik``). The task of a
(domain, options) pair is built once per worker
process and reused by every cell that worker runs.

Before the first cell of each (domain, options, method) in a process, one untimed epoch is trained
on one trajectory: otherwise that cell's seconds per epoch would include numba loading its compiled
kernels and torch's first-call set-up (measured: 15 to 17 ms against 9 to 10 ms per epoch for the first
CHIRL cell of a Taxi 5x5 sweep, 0.30 s where the kernels had to be compiled), and a sweep's timings
would depend on which cells a worker happened to run first. The cell's wall time (``seconds``)
includes that warm-up; its results do not depend on it (every random draw is seeded per run).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from chirl.bench._cells import BenchError, Cell, CellResult

__all__ = ["EM_OPTIONS", "TRAIN_OPTIONS", "check_cell", "train_cell"]

TRAIN_OPTIONS = ("lr", "l1", "l2", "episodes", "heldout", "device", "learner_options", "jsonl")
"""Cell options passed to :func:`chirl.training.train` itself (the rest go to the domain)."""

EM_OPTIONS = ("labelled", "em_iterations")
"""Cell options of the EM methods (``chirl-em``, ``chirl-em-semi``); other methods' cells drop them."""


def _split(cell: Cell) -> tuple[dict[str, Any], dict[str, Any]]:
    from chirl.training import DOMAIN_OPTIONS, METHODS

    if cell.method not in METHODS:
        raise BenchError(
            f"cell {cell.label()}: unknown method {cell.method!r}; methods: {', '.join(METHODS)}"
        )
    known = DOMAIN_OPTIONS.get(cell.domain)
    if known is None:
        raise BenchError(
            f"cell {cell.label()}: unknown domain {cell.domain!r}; domains: {', '.join(DOMAIN_OPTIONS)}"
        )
    opts = dict(cell.options)
    train_opts = {k: opts.pop(k) for k in TRAIN_OPTIONS if k in opts}
    em_opts = {k: opts.pop(k) for k in EM_OPTIONS if k in opts}
    if cell.method == "chirl-em-semi":
        train_opts.update(em_opts)
    elif cell.method == "chirl-em" and "em_iterations" in em_opts:
        train_opts["em_iterations"] = em_opts["em_iterations"]
    domain_opts = dict(opts)
    if "size" in domain_opts:
        raise BenchError(
            f"cell {cell.label()}: give the grid side as the cell's size (--sizes), not an option"
        )
    bad = [k for k in domain_opts if k not in known]
    if bad:
        allowed = [k for k in known if k != "size"] + list(TRAIN_OPTIONS) + list(EM_OPTIONS)
        raise BenchError(
            f"cell {cell.label()}: unknown option(s) {', '.join(bad)}; options: {', '.join(allowed)}"
        )
    if "map_seed" in known and "map_seed" not in domain_opts:
        domain_opts["map_seed"] = int(cell.repeat)  # JctNav: each repeat draws its own road map
    if cell.size is not None:
        if "size" not in known:
            raise BenchError(f"domain {cell.domain!r} has no grid size; drop --sizes")
        domain_opts["size"] = int(cell.size)
    return domain_opts, train_opts


def check_cell(cell: Cell) -> None:
    """Raise :class:`~chirl.bench.BenchError` when the cell's method, domain or options are unknown."""
    _split(cell)


def train_cell(cell: Cell) -> CellResult | Mapping[str, Any]:
    """Train ``cell.method`` on ``cell.domain`` from ``cell.trajectories`` expert trajectories and score it.

    Parameters
    ----------
    cell : Cell

    Returns
    -------
    CellResult
        EVD (raw, normalised, of the random policy, as a fraction of it) of the learned reward's
        policy on the flat task, the final demonstration NLL, seconds per epoch, the success rate,
        and the run's other numbers in ``extra``.
    """
    from chirl.training import train

    domain_opts, train_opts = _split(cell)
    jsonl = train_opts.pop("jsonl", None)
    _warm_up(cell, domain_opts, train_opts)
    out = train(
        cell.domain,
        method=cell.method,
        trajectories=int(cell.trajectories),
        epochs=int(cell.epochs),
        seed=int(cell.seed),
        episodes=int(train_opts.pop("episodes", 200)),
        domain_options=domain_opts,
        progress=False,
        **train_opts,
    )
    if jsonl is not None:
        import json

        row = {"cell": {"repeat": int(cell.repeat), "cell_seed": int(cell.seed)}, **out}
        with open(str(jsonl), "a") as fh:
            fh.write(json.dumps(row) + "\n")
    return CellResult.from_mapping({**out, "nll": out.get("final_nll")})


_WARMED: set[tuple[str, str, str]] = set()


def _warm_up(cell: Cell, domain_opts: dict[str, Any], train_opts: dict[str, Any]) -> None:
    """Train one untimed epoch on one trajectory, once per process and (domain, options, method)."""
    from chirl.training import NULL_METHODS, train

    if cell.method in NULL_METHODS:  # nothing is trained: nothing to warm up
        return
    key = (cell.domain, cell.method, repr(sorted(domain_opts.items())))
    if key in _WARMED:
        return
    # one trajectory: no ``labelled`` beyond it (chirl-em-semi's default then labels that one)
    opts = {k: v for k, v in train_opts.items() if k not in ("episodes", "heldout", "labelled")}
    train(
        cell.domain,
        method=cell.method,
        trajectories=1,
        epochs=1,
        seed=0,
        episodes=0,
        domain_options=domain_opts,
        progress=False,
        **opts,
    )
    _WARMED.add(key)
