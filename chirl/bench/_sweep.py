"""Running a sweep: skip done cells, run the rest with joblib (locally or on Dask), append rows.

One code path for every backend: the pending cells go through ``joblib.Parallel`` with
``return_as="generator_unordered"``; ``jobs=1`` runs them in this process in plan order,
``jobs=N`` on N loky worker processes, and ``scheduler=ADDRESS`` on a Dask cluster through
dask.distributed's joblib backend (``joblib.parallel_config(backend="dask")``). Results come
back to this process as they complete and each is appended to the results file at once, so
every completed cell survives an interruption and a rerun resumes with the remaining ones.

No loky worker outlives the sweep that started it. Each worker runs a daemon thread that
checks once a second whether its parent (this process) is still there and ends the worker
when it is not, so a ``kill -9`` of the sweep leaves nothing running after a second or two
(loky's own idle timeout would keep them for minutes); idle workers also exit after
:data:`IDLE_WORKER_TIMEOUT` seconds; and when the sweep ends, normally, on an error or on
``KeyboardInterrupt``, the worker pool is shut down with its workers killed.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import ExitStack
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from chirl.bench._cells import (
    BenchError,
    Cell,
    CellFunction,
    CellOutcome,
    execute_cell,
    machine_description,
    resolve_cell_function,
)
from chirl.bench._store import ResultStore

__all__ = ["IDLE_WORKER_TIMEOUT", "SweepReport", "run_sweep"]

logger = logging.getLogger(__name__)

IDLE_WORKER_TIMEOUT = 10.0
"""Seconds a loky worker waits for a new cell before it exits (loky's default: 300)."""

PARENT_CHECK_SECONDS = 1.0
"""How often a loky worker checks that the sweep process that started it is alive."""


@dataclass(frozen=True)
class SweepReport:
    """What :func:`run_sweep` did."""

    planned: int  # cells in the plan
    skipped: int  # cells already in the results file
    completed: int  # cells run and written now
    failed: tuple[tuple[str, str], ...]  # [n_failed] (cell label, last line of its error)
    seconds: float  # wall time of this invocation
    results: Path  # the results file

    @property
    def remaining(self) -> int:
        """Cells of the plan still without a row."""
        return self.planned - self.skipped - self.completed


def run_sweep(
    cells: Sequence[Cell],
    directory: str | os.PathLike[str],
    cell_fn: CellFunction | str | None = None,
    *,
    jobs: int = 1,
    scheduler: Any = None,
    progress: bool = True,
    threads_per_cell: int | None = -1,
    scheduler_timeout: float = 30.0,
    command: Sequence[str] | None = None,
) -> SweepReport:
    """Run the cells of a sweep that have no row yet, appending each row as its cell completes.

    Parameters
    ----------
    cells : sequence of Cell
        The plan (:func:`chirl.bench.plan_cells`); duplicate cells raise.
    directory : path
        Sweep directory: ``results.csv``, ``errors.log`` (tracebacks of failed cells) and
        ``runs.jsonl`` (one line per invocation: machine, backend, counts, wall time).
    cell_fn : CellFunction, "module:function" or None
        The function that trains one cell; default :func:`chirl.bench.train_cell`.
    jobs : int
        Local joblib worker processes (``1``: in this process; ``-1``: one per core). Ignored with
        ``scheduler``.
    scheduler : str or distributed.Client, optional
        Run on a Dask cluster: a scheduler address (``tcp://host:8786``) or a connected client.
    progress : bool
        Show a tqdm bar over cells on stderr.
    threads_per_cell : int or None
        torch/numba threads inside each cell; ``-1`` (default): ``cores // jobs`` when
        ``jobs > 1`` locally, else untouched; ``None``: untouched.
    scheduler_timeout : float
        Seconds to wait for the Dask scheduler to answer.
    command : sequence of str, optional
        The command line, recorded in ``runs.jsonl``.

    Returns
    -------
    SweepReport
    """
    import joblib

    keys = [c.key for c in cells]
    if len(set(keys)) != len(keys):
        raise BenchError("the sweep plan holds the same cell twice")
    fn = resolve_cell_function(cell_fn)
    if not isinstance(jobs, int) or jobs == 0 or jobs < -1:
        raise BenchError(f"jobs must be a positive integer or -1; got {jobs!r}")
    store = ResultStore(directory)
    t0 = time.perf_counter()
    started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    load_start = machine_description()["loadavg"]
    completed = 0
    failed: list[tuple[str, str]] = []
    with store.locked():
        store.repair()
        done = store.done()
        pending = [c for c in cells if c.key not in done]
        skipped = len(cells) - len(pending)
        if skipped:
            logger.info(
                "%s: %d of %d cells already done; running %d", store.path, skipped, len(cells), len(pending)
            )
        with ExitStack() as stack:
            n_jobs, backend = _backend(stack, jobs, scheduler, scheduler_timeout)
            threads = threads_per_cell
            if threads == -1:
                threads = (
                    max(1, (os.cpu_count() or 1) // n_jobs) if backend == "loky" and n_jobs > 1 else None
                )
            bar = _progress(len(pending), progress, cells[0].domain if cells else "")
            try:
                outcomes = _outcomes(joblib, pending, fn, backend, n_jobs, threads)
                for out in outcomes:
                    if out.result is not None:
                        store.append(out)
                        completed += 1
                    else:
                        err = out.error or "unknown error"
                        failed.append((out.cell.label(), err.strip().splitlines()[-1]))
                        _log_error(store.directory, out)
                        logger.error("cell %s failed: %s", out.cell.label(), failed[-1][1])
                    if bar is not None:
                        bar.set_postfix_str(f"failed={len(failed)}" if failed else "", refresh=False)
                        bar.update(1)
            finally:
                if bar is not None:
                    bar.close()
                _log_run(
                    store.directory,
                    started=started,
                    loadavg_start=load_start,
                    seconds=time.perf_counter() - t0,
                    planned=len(cells),
                    skipped=skipped,
                    completed=completed,
                    failed=len(failed),
                    backend=backend,
                    n_jobs=n_jobs,
                    command=list(command) if command is not None else list(sys.argv),
                )
    return SweepReport(
        planned=len(cells),
        skipped=skipped,
        completed=completed,
        failed=tuple(failed),
        seconds=time.perf_counter() - t0,
        results=store.path,
    )


def _backend(stack: ExitStack, jobs: int, scheduler: Any, timeout: float) -> tuple[int, str]:
    """Enter the joblib backend: ``(n_jobs, backend name)``."""
    import joblib

    if scheduler is None:
        if jobs == 1:
            return 1, "sequential"
        n = (os.cpu_count() or 1) if jobs == -1 else jobs
        stack.enter_context(
            joblib.parallel_config(
                backend="loky",
                idle_worker_timeout=IDLE_WORKER_TIMEOUT,
                initializer=_exit_with_parent,
                initargs=(os.getpid(),),
            )
        )
        stack.callback(_shutdown_local_workers)  # runs on normal exit, errors and KeyboardInterrupt
        return n, "loky"
    try:
        from distributed import Client
    except ImportError as exc:  # pragma: no cover - dask is the optional 'dist' extra
        raise BenchError("--scheduler needs dask.distributed: pip install 'hmdp-chirl[dist]'") from exc
    if isinstance(scheduler, str):
        try:
            client = stack.enter_context(Client(scheduler, timeout=f"{float(timeout)}s"))
        except OSError as exc:
            raise BenchError(f"cannot reach the Dask scheduler at {scheduler!r}: {exc}") from exc
    elif isinstance(scheduler, Client):
        client = scheduler
    else:
        raise BenchError(
            f"scheduler must be an address or a distributed.Client; got {type(scheduler).__name__}"
        )
    stack.enter_context(joblib.parallel_config(backend="dask", client=client))
    n = sum(client.nthreads().values()) or 1
    logger.info("Dask cluster at %s: %d worker threads", client.scheduler.address, n)
    return n, "dask"


def _exit_with_parent(parent: int) -> None:
    """Loky worker initializer: end this worker as soon as process ``parent`` is gone.

    A daemon thread compares ``os.getppid()`` with ``parent`` every :data:`PARENT_CHECK_SECONDS`;
    when the sweep process dies (even by SIGKILL, which runs no cleanup) the worker is re-parented
    and exits at once with ``os._exit``, whatever cell it is running.
    """

    def watch() -> None:
        while True:
            if os.getppid() != parent:
                os._exit(1)
            time.sleep(PARENT_CHECK_SECONDS)

    threading.Thread(target=watch, name="chirl-bench-parent-watch", daemon=True).start()


def _shutdown_local_workers() -> None:
    """Shut down joblib's loky worker pool and kill its workers (no-op when there is none)."""
    from joblib.externals.loky import reusable_executor

    executor = getattr(reusable_executor, "_executor", None)  # the pool joblib's loky backend reuses
    if executor is not None:
        executor.shutdown(wait=True, kill_workers=True)


def _outcomes(
    joblib: Any, pending: Sequence[Cell], fn: CellFunction, backend: str, n_jobs: int, threads: int | None
) -> Iterator[CellOutcome]:
    if not pending:
        return iter(())
    if backend == "sequential":  # joblib's sequential backend: lazily, in this process, in plan order
        par = joblib.Parallel(n_jobs=1, return_as="generator")
    else:  # loky processes or the Dask cluster (n_jobs=-1: as many as the cluster has threads)
        par = joblib.Parallel(
            n_jobs=-1 if backend == "dask" else n_jobs,
            return_as="generator_unordered",
            pre_dispatch="2*n_jobs",
        )
    return iter(par(joblib.delayed(execute_cell)(c, fn, threads) for c in pending))


def _progress(total: int, enabled: bool, domain: str) -> Any:
    if not enabled or total == 0:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=f"bench {domain}".strip(), unit="cell", file=sys.stderr, dynamic_ncols=True)


def _log_error(directory: Path, out: CellOutcome) -> None:
    with open(directory / "errors.log", "a") as f:
        f.write(f"=== {out.finished} {out.cell.label()} on {out.host}\n")
        f.write(f"{json.dumps(asdict(out.cell))}\n{out.error}\n")


def _log_run(directory: Path, **fields: Any) -> None:
    rec = {
        **fields,
        "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": machine_description(),
    }
    with open(directory / "runs.jsonl", "a") as f:
        f.write(json.dumps(rec) + "\n")
