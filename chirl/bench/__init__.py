"""Sweeps of learners over data sizes and repeats: ``chirl bench``.

A sweep is every cell ``(method, domain, grid size, trajectories, repeat)`` of a plan
(:func:`plan_cells`); :func:`run_sweep` runs the cells without a row in ``DIR/results.csv``
(:class:`ResultStore`), appends each row as its cell completes (so an interrupted sweep resumes
where it stopped), and runs them in this process, on joblib worker processes, or on a Dask
cluster through dask.distributed's joblib backend, all on one code path. One cell is one call of
a cell function (:class:`CellFunction`); the default, :func:`train_cell`, is the training code of
``chirl train``. :func:`tune` (``chirl tune``) grid-searches hyper-parameters on the same harness,
selecting on held-out demonstration NLL. Figures are drawn from the CSV alone by :mod:`chirl.plots`.
"""

from chirl.bench._cells import (
    BenchError,
    Cell,
    CellFunction,
    CellOutcome,
    CellResult,
    derive_seed,
    execute_cell,
    library_versions,
    plan_cells,
    resolve_cell_function,
)
from chirl.bench._cli import QUICK, QuickSettings, add_bench_arguments, parse_int_list, run_bench
from chirl.bench._store import COLUMNS, KEY_COLUMNS, ResultStore, typed_row
from chirl.bench._sweep import SweepReport, run_sweep
from chirl.bench._train import check_cell, train_cell
from chirl.bench._tune import (
    TUNABLE,
    TunePoint,
    TuneResult,
    add_tune_arguments,
    load_tuned,
    parse_grid,
    run_tune,
    summarize_tune,
    tune,
)

__all__ = [
    "COLUMNS",
    "KEY_COLUMNS",
    "QUICK",
    "BenchError",
    "Cell",
    "CellFunction",
    "CellOutcome",
    "CellResult",
    "QuickSettings",
    "TUNABLE",
    "TunePoint",
    "TuneResult",
    "ResultStore",
    "SweepReport",
    "add_bench_arguments",
    "add_tune_arguments",
    "load_tuned",
    "parse_grid",
    "check_cell",
    "derive_seed",
    "execute_cell",
    "library_versions",
    "parse_int_list",
    "plan_cells",
    "resolve_cell_function",
    "run_bench",
    "run_sweep",
    "run_tune",
    "summarize_tune",
    "train_cell",
    "tune",
    "typed_row",
]
