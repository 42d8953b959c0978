"""Sweep cells: what one task of a sweep is, how its seed is derived, and what it returns.

A sweep is the cross product ``sizes x repeats x trajectories x methods`` on one domain. Each
element is a :class:`Cell`; a *cell function* trains one learner on it and returns a
:class:`CellResult`. :func:`execute_cell` is what runs on a worker (a joblib process or a Dask
worker): it calls the cell function, times it, records the worker's library versions and catches
any exception, so one failing cell never aborts the sweep (it is reported and retried by the next
resume).

Seeds are derived deterministically from ``(repeat, method, trajectories)`` with BLAKE2b, so a
resumed or re-distributed sweep trains every cell exactly as the first attempt would have.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib
import json
import math
import os
import platform
import socket
import time
import traceback
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

from threadpoolctl import threadpool_limits

from chirl._errors import CHIRLError
from hmdp import solvers

__all__ = [
    "BenchError",
    "Cell",
    "CellFunction",
    "CellOutcome",
    "CellResult",
    "derive_seed",
    "execute_cell",
    "library_versions",
    "plan_cells",
    "resolve_cell_function",
]


class BenchError(CHIRLError, ValueError):
    """A sweep is misconfigured, or its results file is not one this harness can resume."""


def derive_seed(repeat: int, method: str, trajectories: int) -> int:
    """Seed of a cell, a deterministic function of ``(repeat, method, trajectories)``.

    Parameters
    ----------
    repeat : int
        Repeat index, 0-based.
    method : str
        Method name (``"chirl"``, ``"hirl"``, ...).
    trajectories : int
        Number of demonstrated trajectories.

    Returns
    -------
    int
        A seed in ``[0, 2**31)``: the first four bytes of BLAKE2b of ``"repeat|method|trajectories"``
        (stable across processes, machines and Python versions, unlike ``hash``).
    """
    text = f"{int(repeat)}|{method}|{int(trajectories)}".encode()
    return int.from_bytes(hashlib.blake2b(text, digest_size=8).digest()[:4], "little") & 0x7FFFFFFF


@dataclass(frozen=True)
class Cell:
    """One task of a sweep: train ``method`` on ``domain`` from ``trajectories`` demonstrations."""

    method: str  # learner name, e.g. "chirl", "hirl", "deepirl", "maxent", "chirl-noabs"
    domain: str  # domain name, e.g. "taxi", "goalnav", "jctnav"
    trajectories: int  # number of demonstrated trajectories
    repeat: int  # repeat index, 0-based
    seed: int  # derive_seed(repeat, method, trajectories); an EM method's: chirl's
    epochs: int  # training epochs
    size: int | None = None  # grid side of a scalable domain (Taxi N x N); None: the domain's default
    options: tuple[tuple[str, Any], ...] = ()  # sorted extra keyword options for the cell function

    @property
    def options_json(self) -> str:
        """The options as canonical JSON (the ``options`` column of the results file)."""
        return json.dumps(dict(self.options), sort_keys=True, separators=(",", ":"))

    @property
    def key(self) -> tuple[str, ...]:
        """Identity of the cell in a results file (strings, as read back from the CSV)."""
        return (
            self.domain,
            "" if self.size is None else str(int(self.size)),
            self.method,
            str(int(self.trajectories)),
            str(int(self.repeat)),
            str(int(self.epochs)),
            self.options_json,
        )

    def label(self) -> str:
        """Short human-readable name, e.g. ``taxi[10] chirl n=16 r=2``."""
        size = "" if self.size is None else f"[{self.size}]"
        return f"{self.domain}{size} {self.method} n={self.trajectories} r={self.repeat}"


def plan_cells(
    domain: str,
    methods: Sequence[str],
    trajectories: Sequence[int],
    repeats: int,
    epochs: int,
    *,
    sizes: Sequence[int | None] = (None,),
    options: Mapping[str, Any] | None = None,
    method_options: Mapping[str, Mapping[str, Any]] | None = None,
) -> list[Cell]:
    """Every cell of a sweep, in the order a sequential sweep runs them.

    The order is ``size, repeat, trajectories, method`` (outermost first), so an interrupted
    sweep has whole repeats of every method done rather than all repeats of a few.

    Parameters
    ----------
    domain : str
    methods : sequence of str
    trajectories : sequence of int
        Data sizes, each >= 1.
    repeats : int
        Repeats per (method, data size), >= 1.
    epochs : int
        Training epochs per cell, >= 1.
    sizes : sequence of int or None
        Grid sides of a scalable domain; ``(None,)``: the domain's default only.
    options : mapping, optional
        Extra keyword options passed to every cell (JSON-serialisable values).
    method_options : mapping method -> mapping, optional
        Options of one method's cells only, over ``options`` (e.g. its tuned hyper-parameters,
        ``chirl bench --tuned``).

    Returns
    -------
    list of Cell
    """
    if not methods:
        raise BenchError("a sweep needs at least one method")
    bad = [m for m in methods if not m or "," in m or m != m.strip()]
    if bad:
        raise BenchError(f"method names must be non-empty without commas or surrounding spaces; got {bad!r}")
    if len(set(methods)) != len(methods):
        raise BenchError(f"methods repeat: {list(methods)!r}")
    if not trajectories or any(int(n) < 1 for n in trajectories):
        raise BenchError(f"trajectories must be integers >= 1; got {list(trajectories)!r}")
    if int(repeats) < 1:
        raise BenchError(f"repeats must be >= 1; got {repeats!r}")
    if int(epochs) < 1:
        raise BenchError(f"epochs must be >= 1; got {epochs!r}")
    if not sizes or any(s is not None and int(s) < 1 for s in sizes):
        raise BenchError(f"sizes must be integers >= 1 (or None); got {list(sizes)!r}")
    per_method = dict(method_options or {})
    unknown = sorted(set(per_method) - set(methods))
    if unknown:
        raise BenchError(f"method options for {unknown!r}, which are not among the methods {list(methods)!r}")
    opts_of: dict[str, tuple[tuple[str, Any], ...]] = {}
    for m in methods:
        opts = tuple(sorted({**(options or {}), **per_method.get(m, {})}.items()))
        try:
            json.dumps(dict(opts))
        except TypeError as exc:
            raise BenchError(f"cell options must be JSON-serialisable; got {dict(opts)!r}") from exc
        opts_of[m] = opts
    ns = list(dict.fromkeys(int(n) for n in trajectories))
    cells = []
    for size in dict.fromkeys(sizes):
        for r in range(int(repeats)):
            for n in ns:
                for m in methods:
                    cells.append(
                        Cell(
                            method=m,
                            domain=domain,
                            trajectories=n,
                            repeat=r,
                            seed=derive_seed(r, _data_method(m), n),
                            epochs=0 if _learns_nothing(m) else int(epochs),  # a null row trains nothing
                            size=None if size is None else int(size),
                            options=opts_of[m],
                        )
                    )
    return cells


@dataclass(frozen=True)
class CellResult:
    """What a cell function returns: the learner's scores and timing on one cell."""

    evd: float  # EVD, raw (task reward units)
    seconds_per_epoch: float  # mean wall time of one training epoch
    epochs: int  # epochs trained
    evd_normalized: float = math.nan  # EVD / sum_s |R*(s)| (NaN where the true reward is not a state reward)
    evd_random: float = math.nan  # EVD of the uniform random policy
    evd_fraction: float = math.nan  # evd / evd_random (scale-free)
    nll: float = math.nan  # demonstration negative log-likelihood under the learned reward
    heldout_nll: float = math.nan  # NLL per pair of held-out demonstrations (chirl tune selects on it)
    success_rate: float = math.nan  # fraction of evaluation episodes reaching the goal
    extra: dict[str, float] = field(default_factory=dict)  # anything else the cell function measured

    @classmethod
    def from_mapping(cls, out: Mapping[str, Any]) -> CellResult:
        """Coerce a mapping such as ``chirl train --json``'s object (needs ``evd``, ``seconds_per_epoch``)."""
        missing = [k for k in ("evd", "seconds_per_epoch", "epochs") if k not in out]
        if missing:
            raise BenchError(f"cell result lacks {', '.join(missing)}; got keys {sorted(out)!r}")
        known = {"evd_normalized", "evd_random", "evd_fraction", "nll", "heldout_nll", "success_rate"}
        vals = {k: _float(out[k]) for k in known if k in out and out[k] is not None}
        if "evd_fraction" not in vals and "evd_random" in vals and vals["evd_random"] > 0:
            vals["evd_fraction"] = _float(out["evd"]) / vals["evd_random"]
        extra = {
            k: float(v)
            for k, v in out.items()
            if k not in known | {"evd", "seconds_per_epoch", "epochs"}
            and isinstance(v, (int, float))
            and not isinstance(v, bool)
        }
        return cls(
            evd=_float(out["evd"]),
            seconds_per_epoch=_float(out["seconds_per_epoch"]),
            epochs=int(out["epochs"]),
            extra=extra,
            **vals,
        )


def _float(x: Any) -> float:
    return math.nan if x is None else float(x)


class CellFunction(Protocol):
    """A function that trains one cell: ``fn(cell) -> CellResult``.

    It may return a mapping instead (see :meth:`CellResult.from_mapping`). It must be importable
    by name (module-level) to run on joblib processes or Dask workers.
    """

    def __call__(self, cell: Cell, /) -> CellResult | Mapping[str, Any]:
        """Train one cell and score it."""
        ...


def resolve_cell_function(spec: str | CellFunction | None) -> CellFunction:
    """Return the cell function named by ``spec``.

    Parameters
    ----------
    spec : str, callable or None
        ``None``: :func:`chirl.bench.train_cell` (the real training code); a ``"module:function"``
        import path; or the function itself.

    Returns
    -------
    CellFunction
    """
    if spec is None:
        from chirl.bench._train import train_cell

        return train_cell
    if callable(spec):
        return spec
    if not isinstance(spec, str) or spec.count(":") != 1:
        raise BenchError(f"a cell function is given as 'module:function'; got {spec!r}")
    mod_name, fn_name = spec.split(":")
    try:
        fn = getattr(importlib.import_module(mod_name), fn_name)
    except (ImportError, AttributeError) as exc:
        raise BenchError(f"cannot import cell function {spec!r}: {exc}") from exc
    if not callable(fn):
        raise BenchError(f"cell function {spec!r} is not callable; got {type(fn).__name__}")
    return fn  # type: ignore[no-any-return]  # checked callable; the Protocol is structural


_VERSION_MODULES = ("hmdp", "chirl", "torch", "numpy")


def library_versions() -> dict[str, str]:
    """Versions of hmdp, chirl, torch and numpy in this process (``""`` where not importable)."""
    out = {}
    for name in _VERSION_MODULES:
        try:
            mod = importlib.import_module(name)
            out[name] = str(getattr(mod, "__version__", "") or _dist_version(name))
        except ImportError:
            out[name] = ""
    return out


def _dist_version(name: str) -> str:
    from importlib import metadata

    try:
        return metadata.version("hmdp-chirl" if name in ("hmdp", "chirl") else name)
    except metadata.PackageNotFoundError:
        return ""


@dataclass(frozen=True)
class CellOutcome:
    """What :func:`execute_cell` sends back from a worker."""

    cell: Cell  # the cell that ran
    result: CellResult | None  # None when the cell function raised
    error: str | None  # the formatted traceback when it raised
    seconds: float  # wall time of the whole cell (domain build, training, evaluation)
    versions: dict[str, str]  # library versions on the worker
    host: str  # worker host name and process id, "host:pid"
    finished: str  # UTC ISO-8601 time the cell finished


def execute_cell(cell: Cell, fn: CellFunction, threads: int | None = None) -> CellOutcome:
    """Run one cell on this process and never raise (a worker's entry point).

    Parameters
    ----------
    cell : Cell
    fn : CellFunction
    threads : int, optional
        Limit the BLAS / OpenMP, torch and numba thread pools to this many threads while the cell
        runs (parallel cells on one machine should not oversubscribe its cores).

    Returns
    -------
    CellOutcome
    """
    t0 = time.perf_counter()
    result: CellResult | None = None
    error: str | None = None
    try:
        with _thread_limit(threads):
            out = fn(cell)
        result = out if isinstance(out, CellResult) else CellResult.from_mapping(out)
        if result.epochs != cell.epochs:
            raise BenchError(
                f"cell {cell.label()}: asked for {cell.epochs} epochs, the cell trained {result.epochs}"
            )
    except Exception:  # a failing cell is reported, not fatal: the sweep goes on
        result = None
        error = traceback.format_exc()
    seconds = time.perf_counter() - t0
    return CellOutcome(
        cell=cell,
        result=result,
        error=error,
        seconds=seconds,
        versions=library_versions(),
        host=f"{socket.gethostname()}:{os.getpid()}",
        finished=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    )


@contextlib.contextmanager
def _thread_limit(n: int | None) -> Iterator[None]:
    """Limit the BLAS / OpenMP, torch and hmdp (numba) thread pools to ``n`` threads (no-op for None).

    BLAS and OpenMP through threadpoolctl, torch with ``torch.set_num_threads`` (where torch is
    installed), the solvers' numba kernels with :func:`hmdp.solvers.threads` (at most
    :func:`hmdp.solvers.max_threads`). Every setting is restored on exit.
    """
    if n is None:
        yield
        return
    n = max(1, int(n))
    with contextlib.ExitStack() as stack:
        stack.enter_context(threadpool_limits(limits=n))
        try:
            import torch
        except ImportError:
            pass
        else:
            stack.callback(torch.set_num_threads, torch.get_num_threads())
            torch.set_num_threads(n)
        stack.enter_context(solvers.threads(min(n, solvers.max_threads())))
        yield


def machine_description() -> dict[str, Any]:
    """Describe the machine a sweep runs on: host, CPU count and model, load average, Python and platform."""
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        load = list(os.getloadavg())
    except OSError:
        load = []
    return {
        "host": socket.gethostname(),
        "cpus": os.cpu_count(),
        "cpu": cpu,
        "loadavg": load,
        "python": platform.python_version(),
        "platform": platform.platform(),
    }


def _data_method(method: str) -> str:
    """Return the method whose seed a cell of ``method`` takes: ``chirl`` for the EM methods.

    An EM cell learns from the trajectories of the ``chirl`` cell of its repeat and data size,
    with their labels hidden, so EM and labelled CHIRL are compared on the same data.
    """
    from chirl.training import EM_METHODS

    return "chirl" if method in EM_METHODS else method


def _learns_nothing(method: str) -> bool:
    """Return True for the null rows (``random``, ``constant-*``): they train no epochs."""
    from chirl.training import NULL_METHODS

    return method in NULL_METHODS
