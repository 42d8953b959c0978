"""The ``hmdp`` command line.

::

    hmdp solve taxi --size N --terminals k [--slip p] [--fickle] [--rules {gymnasium,dietterich}]
                    [--gamma g] [--tol t] [--flat] [--json]
    hmdp solve goalnav [--size N] [--slip p] [--gamma g] [--tol t] [--hierarchical] [--json]
    hmdp graph taxi [--size N] [--terminals k] [--dot]

``solve`` builds the domain's flat model and solves it: Taxi hierarchically by default
(:func:`hmdp.solvers.solve_hierarchy` on its MAXQ task graph; ``--flat`` for flat value
iteration), GoalNav flat by default (``--hierarchical`` for its task graph); then prints a
table (model size, build and solve
times, iterations, convergence, the mean value over ``mdp.initial`` and a few sample
states) or, with ``--json``, one JSON object on stdout. Progress goes to stderr once a
phase takes longer than a second (``--no-progress`` turns it off): a tqdm bar of the
sweeps and the current guaranteed error bound for flat solves (fed by the solver's
``callback``), an elapsed-time line while building and for hierarchical solves; stdout
stays clean for ``--json``. A phase that compiles numba kernels for more than 2 s (a first
run, with an empty numba cache) says so in its line and ends with a line giving the seconds
spent compiling.

Size guards: before building, ``solve`` checks the domain's memory estimate
(``memory_estimate(..., solve=True)`` of its module: the build and a flat solve) against
the budget of :mod:`hmdp._space` (80% of ``MemAvailable``; the environment variable
``HMDP_MEMORY_LIMIT=64G`` or ``off`` overrides it). A size over budget, like any
:class:`~hmdp.MemoryLimitError` or ``MemoryError``, prints ``hmdp: error: ...`` (the size,
the estimate and the budget), no traceback, and exits with status 2; other model errors
exit with status 1.

Structure: one argparse sub-command per verb (``solve``), one sub-sub-command per domain,
registered in :data:`DOMAINS` (argument adder + builder), so new verbs (``graph``) and
options (``--flat``) slot in. Imports are lazy: ``hmdp --help`` and the solve path load
neither gymnasium nor matplotlib.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

__all__ = ["DOMAINS", "DomainEntry", "build_parser", "main"]

logger = logging.getLogger("hmdp.cli")

#: the sweep solve_hierarchy uses for every subtask (it takes no method)
_HIERARCHY_METHOD = "gauss-seidel"


# ---- domains ---------------------------------------------------------------------------------------
def _taxi_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--size", type=int, default=5, help="grid side N (default 5)")
    p.add_argument("--terminals", type=int, default=4, help="number of landmarks k (default 4)")
    p.add_argument("--slip", type=float, default=0.0, help="probability of a perpendicular move (default 0)")
    p.add_argument("--fickle", action="store_true", help="Fickle Taxi (Dietterich 2000)")
    p.add_argument(
        "--rules",
        choices=("gymnasium", "dietterich"),
        default="gymnasium",
        help="reward rules: gymnasium's Taxi-v4, or Dietterich's (every dropoff but the delivery "
        "is illegal, -10); default gymnasium",
    )


def _taxi_build(a: argparse.Namespace) -> Any:
    from hmdp.domains import taxi

    return taxi.make(
        size=a.size, terminals=a.terminals, slip=a.slip, fickle=a.fickle, gamma=a.gamma, rules=a.rules
    )


def _taxi_estimate(a: argparse.Namespace) -> tuple[int, str]:
    from hmdp.domains import taxi

    S = a.size * a.size * (a.terminals + 1) * a.terminals * (2 if a.fickle else 1)
    return taxi.memory_estimate(
        a.size, a.terminals, a.slip, a.fickle, solve=True
    ), f"{S:,} states x 6 actions"


def _goalnav_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--size", type=int, default=5, help="grid side N (default 5)")
    p.add_argument(
        "--slip", type=float, default=0.2, help="probability of a perpendicular move (default 0.2)"
    )


def _goalnav_build(a: argparse.Namespace) -> Any:
    from hmdp.domains import goalnav

    return goalnav.make(gamma=a.gamma, size=a.size, slip=a.slip)


def _goalnav_estimate(a: argparse.Namespace) -> tuple[int, str]:
    from hmdp.domains import goalnav

    S = a.size * a.size * 4
    return goalnav.memory_estimate(a.size, 4, a.slip, solve=True), f"{S:,} states x 4 actions"


@dataclass(frozen=True)
class DomainEntry:
    """A domain the command line knows: its options and how to build it from them."""

    help: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    build: Callable[[argparse.Namespace], Any]  # namespace -> hmdp.domains.Domain
    #: namespace -> (estimated peak bytes of the build and a flat solve, the size in words)
    estimate: Callable[[argparse.Namespace], tuple[int, str]] | None = None


DOMAINS: dict[str, DomainEntry] = {
    "taxi": DomainEntry(
        "Taxi (Dietterich 2000), N x N, k terminals", _taxi_args, _taxi_build, _taxi_estimate
    ),
    "goalnav": DomainEntry(
        "GoalNav (CHIRL paper, section 4.3.1)", _goalnav_args, _goalnav_build, _goalnav_estimate
    ),
}


# ---- parser ----------------------------------------------------------------------------------------
def _solver_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("solver")
    g.add_argument("--gamma", type=float, default=0.95, help="discount (default 0.95)")
    g.add_argument(
        "--tol", type=float, default=1e-8, help="guaranteed sup-norm error of the values (default 1e-8)"
    )
    g.add_argument("--max-iter", type=int, default=10_000, help="most value iteration sweeps (default 10000)")
    g.add_argument(
        "--method",
        choices=("jacobi", "gauss-seidel"),
        default=None,
        help="sweep of flat value iteration (default jacobi); hierarchical solves sweep gauss-seidel only",
    )
    g.add_argument("--samples", type=int, default=5, help="sample start states to show (default 5)")
    h = p.add_argument_group("hierarchy")
    mode = h.add_mutually_exclusive_group()
    mode.add_argument(
        "--flat",
        dest="hierarchical",
        action="store_false",
        default=None,
        help="flat value iteration (the default for domains other than taxi)",
    )
    mode.add_argument(
        "--hierarchical",
        dest="hierarchical",
        action="store_true",
        default=None,
        help="solve_hierarchy on the domain's task graph (the default for taxi)",
    )
    h.add_argument("--no-abstraction", action="store_true", help="hierarchical solve on full states")
    out = p.add_argument_group("output")
    out.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    out.add_argument("--no-progress", action="store_true", help="no progress line on stderr")


def build_parser() -> argparse.ArgumentParser:
    """Build the ``hmdp`` argument parser (sub-commands: ``solve <domain>``)."""
    parser = argparse.ArgumentParser(prog="hmdp", description="Hierarchical MDP planning toolkit.")
    parser.add_argument("-v", "--verbose", action="store_true", help="log at INFO level on stderr")
    # -v after the sub-command too (hmdp solve taxi -v); SUPPRESS keeps a leading -v from being reset
    verbose = argparse.ArgumentParser(add_help=False)
    verbose.add_argument(
        "-v", "--verbose", action="store_true", default=argparse.SUPPRESS, help="log at INFO level on stderr"
    )
    verbs = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    solve = verbs.add_parser(
        "solve",
        help="build a domain and solve it",
        description="Build a domain and solve it.",
        parents=[verbose],
    )
    doms = solve.add_subparsers(dest="domain", metavar="DOMAIN", required=True)
    for name, entry in DOMAINS.items():
        p = doms.add_parser(name, help=entry.help, description=f"Solve {entry.help}.", parents=[verbose])
        entry.add_arguments(p)
        _solver_args(p)
        p.set_defaults(handler=_solve)
    graph = verbs.add_parser(
        "graph",
        help="print a domain's task graph",
        description="Print a domain's MAXQ task graph.",
        parents=[verbose],
    )
    gdoms = graph.add_subparsers(dest="domain", metavar="DOMAIN", required=True)
    for name, entry in DOMAINS.items():
        p = gdoms.add_parser(
            name, help=entry.help, description=f"Print the task graph of {entry.help}.", parents=[verbose]
        )
        entry.add_arguments(p)
        p.add_argument("--gamma", type=float, default=0.95, help="discount (default 0.95)")
        p.add_argument("--dot", action="store_true", help="Graphviz dot source instead of the text tree")
        p.set_defaults(handler=_graph)
    return parser


# ---- progress ---------------------------------------------------------------------------------------
#: a phase that compiles numba kernels for longer than this says so (a first run: an empty cache)
_COMPILE_NOTE_S = 2.0


def _compile_clock(enabled: bool) -> Any:
    """Return a started :class:`hmdp._jit.CompileClock` when progress is shown, else None."""
    if not enabled:
        return None
    from hmdp._jit import CompileClock

    return CompileClock().__enter__()


def _compile_note(clock: Any, what: str, elapsed: float) -> str:
    """Stop ``clock``; return the closing line of a phase that compiled for long, or ""."""
    if clock is None:
        return ""
    clock.__exit__(None, None, None)
    c = clock.seconds()
    if c <= _COMPILE_NOTE_S:
        return ""
    from hmdp._jit import COMPILE_NOTE

    return f"hmdp: {what}: {elapsed:.1f} s, {c:.1f} s of it {COMPILE_NOTE}\n"


class _Progress:
    """Elapsed time of a phase on stderr, once it has run for ``delay`` seconds.

    On a terminal one line rewritten every ``every`` seconds (erased at the end);
    otherwise (a log file, CI) a plain line every ``log_every`` seconds. While the phase
    has compiled numba kernels for over :data:`_COMPILE_NOTE_S` (a first run) the line
    says so, and a line at the end gives the seconds compiling.
    """

    def __init__(
        self, what: str, *, enabled: bool, delay: float = 1.0, every: float = 0.5, log_every: float = 10.0
    ) -> None:
        self.what, self.enabled, self.delay, self.every, self.log_every = (
            what,
            enabled,
            delay,
            every,
            log_every,
        )
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._clock: Any = None

    def __enter__(self) -> _Progress:
        if self.enabled:
            self._t0 = time.perf_counter()
            self._clock = _compile_clock(True)
            self._thread = threading.Thread(target=self._run, daemon=True)
            self._thread.start()
        return self

    def _line(self, digits: int) -> str:
        line = f"{self.what}: {time.perf_counter() - self._t0:.{digits}f} s elapsed"
        c = self._clock.seconds() if self._clock is not None else 0.0
        if c > _COMPILE_NOTE_S:
            from hmdp._jit import COMPILE_NOTE

            line += f", {c:.{digits}f} s {COMPILE_NOTE}"
        return line

    def _run(self) -> None:
        if self._stop.wait(self.delay):
            return
        stream = sys.stderr
        if not stream.isatty():  # a log, not a terminal: a plain line now and then
            while True:
                stream.write(f"hmdp: {self._line(0)}\n")
                stream.flush()
                if self._stop.wait(self.log_every):
                    return
        width = 0
        while True:  # a terminal: one line, rewritten in place, erased at the end
            line = self._line(1)
            width = max(width, len(line))
            stream.write("\r" + line.ljust(width))
            stream.flush()
            if self._stop.wait(self.every):
                stream.write("\r" + " " * width + "\r")
                stream.flush()
                return

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            note = _compile_note(self._clock, self.what, time.perf_counter() - self._t0)
            if note:
                sys.stderr.write(note)
                sys.stderr.flush()


class _SweepProgress:
    """A tqdm bar on stderr fed by a solver's ``callback(iteration, bound)``.

    The bar appears once the solve has run ``delay`` seconds (so short solves print
    nothing) and shows the sweeps done, their rate and the current guaranteed error
    bound against ``tol``; on a terminal it is redrawn in place and erased at the end,
    elsewhere (a log file, CI) a line is written at most every ``log_every`` seconds.
    tqdm is imported only when a bar is shown. A solve that compiled numba kernels for
    over :data:`_COMPILE_NOTE_S` (a first run) ends with a line that says so.
    """

    def __init__(
        self, what: str, *, tol: float, enabled: bool, delay: float = 1.0, log_every: float = 10.0
    ) -> None:
        self.what, self.tol, self.enabled, self.delay, self.log_every = what, tol, enabled, delay, log_every
        self.bar: Any = None
        self._t0 = time.perf_counter()
        self._clock: Any = None

    def __enter__(self) -> _SweepProgress:
        self._t0 = time.perf_counter()
        self._clock = _compile_clock(self.enabled)
        return self

    def update(self, iteration: int, bound: float) -> None:
        """Solver callback: advance the bar to ``iteration`` and show ``bound``."""
        if self.bar is None:
            if not self.enabled or time.perf_counter() - self._t0 < self.delay:
                return
            from tqdm import tqdm

            tty = sys.stderr.isatty()
            cols = rows = 0
            if tty:
                try:
                    cols, rows = os.get_terminal_size(sys.stderr.fileno())
                except OSError:
                    pass
            self.bar = tqdm(
                ncols=(cols or 80) if tty else None,  # a pty without a size reports 0 x 0
                nrows=(rows or 24) if tty else None,  # (and tqdm hides bars below the last row)
                desc=f"hmdp: {self.what}",
                unit=" sweeps",
                file=sys.stderr,
                leave=False,
                dynamic_ncols=tty and cols > 0,
                mininterval=0.1 if tty else self.log_every,
                ascii=not tty,
            )
        self.bar.set_postfix_str(f"bound {bound:.3g}, tol {self.tol:g}", refresh=False)
        self.bar.update(iteration - self.bar.n)

    def __exit__(self, *exc: object) -> None:
        if self.bar is not None:
            self.bar.close()
        note = _compile_note(self._clock, self.what, time.perf_counter() - self._t0)
        if note:
            sys.stderr.write(note)
            sys.stderr.flush()


# ---- solve ----------------------------------------------------------------------------------------
def _check_solver_args(a: argparse.Namespace, hierarchical: bool) -> None:
    """Refuse options that the chosen solve would ignore or that mean nothing, before any build."""
    from hmdp._errors import HMDPError

    if hierarchical and a.method not in (None, _HIERARCHY_METHOD):
        # solve_hierarchy sweeps every subtask Gauss-Seidel; say so rather than report a method not run
        raise HMDPError(
            f"--method {a.method} applies to flat value iteration only; solve_hierarchy sweeps "
            f"{_HIERARCHY_METHOD} (drop --method, or add --flat)"
        )
    if not hierarchical and a.no_abstraction:
        raise HMDPError(
            "--no-abstraction applies to hierarchical solves only (drop it, or solve with --hierarchical)"
        )
    if a.max_iter < 1:
        raise HMDPError(f"--max-iter must be at least 1; got {a.max_iter}")
    if a.samples < 0:
        raise HMDPError(f"--samples must be 0 or more (0 shows none); got {a.samples}")


def _solve(a: argparse.Namespace) -> int:
    import numpy as np

    from hmdp.solvers import value_iteration

    hierarchical = (a.domain in _HIERARCHICAL_DEFAULT) if a.hierarchical is None else a.hierarchical
    _check_solver_args(a, hierarchical)
    show = not a.no_progress
    _check_size(a)
    t0 = time.perf_counter()
    with _Progress(f"building {a.domain}", enabled=show):
        domain = DOMAINS[a.domain].build(a)
    build_s = time.perf_counter() - t0
    mdp = domain.mdp
    logger.info("built %r in %.3f s", mdp, build_s)
    hierarchical = (a.domain in _HIERARCHICAL_DEFAULT) if a.hierarchical is None else a.hierarchical
    if hierarchical:
        return _solve_hierarchical(a, domain, build_s)
    a.method = a.method or "jacobi"

    t0 = time.perf_counter()
    with _SweepProgress(f"value iteration ({mdp.n_states:,} states)", tol=a.tol, enabled=show) as bar:
        sol = value_iteration(
            mdp, tol=a.tol, max_iter=a.max_iter, method=a.method, callback=bar.update if show else None
        )
    solve_s = time.perf_counter() - t0

    starts = np.flatnonzero(mdp.initial > 0)
    picks = (
        starts[np.linspace(0, starts.size - 1, num=min(a.samples, starts.size)).round().astype(int)]
        if a.samples > 0 and starts.size
        else np.zeros(0, dtype=int)
    )
    samples = [
        {
            "index": int(s),
            "state": mdp.space.state(int(s)).as_dict(),
            "value": float(sol.values[s]),
            "action": mdp.actions[int(sol.policy[s])],
        }
        for s in picks
    ]
    report = {
        "domain": domain.name,
        "params": dict(domain.params),
        "solver": "value_iteration",
        "method": a.method,
        "states": mdp.n_states,
        "actions": mdp.n_actions,
        "nnz": int(mdp.transitions.nnz),
        "build_seconds": build_s,
        "solve_seconds": solve_s,
        "iterations": int(sol.iterations),
        "converged": bool(sol.converged),
        "error_bound": float(sol.error_bound),
        "tol": a.tol,
        "mean_initial_value": float(mdp.initial @ sol.values),
        "samples": samples,
    }
    if a.json:
        json.dump(report, sys.stdout, default=_json_default)
        sys.stdout.write("\n")
    else:
        sys.stdout.write(_table(report))
    return 0


_HIERARCHICAL_DEFAULT = frozenset({"taxi"})


def _check_size(a: argparse.Namespace) -> None:
    """Refuse a domain size whose build and solve exceed the memory budget, before building."""
    entry = DOMAINS[a.domain]
    if entry.estimate is None:
        return
    from hmdp._errors import HMDPError
    from hmdp._space import check_allocation

    try:
        nbytes, size = entry.estimate(a)
    except HMDPError:
        return  # a bad argument: the builder reports it in its own words
    check_allocation(nbytes, what=f"hmdp solve {a.domain} --size {a.size}", size=size)


def _sample_starts(mdp: Any, n: int) -> Any:
    import numpy as np

    starts = np.flatnonzero(mdp.initial > 0)
    if n <= 0 or not starts.size:
        return np.zeros(0, dtype=int)
    return starts[np.linspace(0, starts.size - 1, num=min(n, starts.size)).round().astype(int)]


def _solve_hierarchical(a: argparse.Namespace, domain: Any, build_s: float) -> int:
    import numpy as np

    from hmdp._errors import AbstractionError
    from hmdp.solvers import solve_hierarchy

    graph = domain.graph
    if graph is None:
        from hmdp._errors import HMDPError

        raise HMDPError(f"domain {domain.name!r} has no task graph; use --flat")
    mdp = domain.mdp
    abstraction = not a.no_abstraction
    note = None
    t0 = time.perf_counter()
    with _Progress(
        f"solve_hierarchy on {mdp.n_states:,} states, {len(graph.subtasks)} subtasks",
        enabled=not a.no_progress,
    ):
        try:
            hs = solve_hierarchy(graph, abstraction=abstraction, tol=a.tol, max_iter=a.max_iter)
        except AbstractionError as exc:
            first = str(exc).splitlines()[1] if "\n" in str(exc) else str(exc)
            note = f"unsafe abstraction ({first}); solved on full states instead"
            sys.stderr.write(f"hmdp: note: {note}\n")
            abstraction = False
            hs = solve_hierarchy(graph, abstraction=False, tol=a.tol, max_iter=a.max_iter)
    solve_s = time.perf_counter() - t0
    start = np.flatnonzero(mdp.initial > 0)
    samples = []
    for s in _sample_starts(mdp, a.samples):
        stack: tuple[str, ...] = (graph.root.name,)
        child = hs.policy.act(stack, int(s))
        while not graph.is_primitive(child):
            stack = (*stack, child)
            child = hs.policy.act(stack, int(s))
        samples.append(
            {
                "index": int(s),
                "state": mdp.space.state(int(s)).as_dict(),
                "value": hs.value(int(s)),
                "action": child,
                "stack": list(stack),
            }
        )
    report = {
        "domain": domain.name,
        "params": dict(domain.params),
        "solver": "solve_hierarchy",
        "method": _HIERARCHY_METHOD,
        "abstraction": abstraction,
        "states": mdp.n_states,
        "actions": mdp.n_actions,
        "nnz": int(mdp.transitions.nnz),
        "subtasks": len(graph.subtasks),
        "build_seconds": build_s,
        "solve_seconds": solve_s,
        "timings": dict(hs.timings),
        "iterations": int(sum(s.iterations for s in {id(x): x for x in hs.solutions.values()}.values())),
        "converged": bool(hs.converged),
        "tol": a.tol,
        "stored_values": int(hs.n_stored),
        "stored_values_per_subtask": dict(hs.stored_values),
        "flat_q_values": int(mdp.n_states * mdp.n_actions),
        # the start states are reachable: no need for the full-state pass over the others
        "mean_initial_value": float(mdp.initial[start] @ hs.values_at(start)),
        "samples": samples,
    }
    if note:
        report["note"] = note
    if a.json:
        json.dump(report, sys.stdout, default=_json_default)
        sys.stdout.write("\n")
    else:
        sys.stdout.write(_hier_table(report))
    return 0


def _hier_table(r: dict[str, Any]) -> str:
    params = " ".join(f"{k}={v}" for k, v in r["params"].items())
    t = r["timings"]
    rows = [
        ("states", f"{r['states']:,}"),
        ("actions", str(r["actions"])),
        ("nnz", f"{r['nnz']:,}"),
        ("subtasks", str(r["subtasks"])),
        ("build time", f"{r['build_seconds']:.3f} s (flat model and task graph)"),
        (
            "solve time",
            f"{r['solve_seconds']:.3f} s (check {t['check']:.3f}, abstract models {t['build']:.3f}, "
            f"solves {t['solve']:.3f})",
        ),
        ("iterations", f"{r['iterations']} (value-iteration sweeps, all subtasks)"),
        ("converged", f"{r['converged']} (tol {r['tol']:g} per subtask)"),
        ("stored values", f"{r['stored_values']:,} (flat Q table: {r['flat_q_values']:,})"),
        ("mean value over initial", f"{r['mean_initial_value']:.6f}"),
    ]
    width = max(len(k) for k, _ in rows)
    what = "with state abstraction" if r["abstraction"] else "on full states"
    lines = [f"{r['domain']} ({params}): hierarchical (MAXQ) solve, {what}"]
    lines += [f"  {k:<{width}}  {v}" for k, v in rows]
    lines.append(
        "  stored values per subtask: "
        + ", ".join(f"{k} {v}" for k, v in r["stored_values_per_subtask"].items())
    )
    if r["samples"]:
        lines.append("  sample start states:")
        for s in r["samples"]:
            st = ", ".join(f"{k}={v}" for k, v in s["state"].items())
            lines.append(
                f"    {s['index']:>8}  ({st})  V = {s['value']:.6f}  act {s['action']} "
                f"via {' > '.join(s['stack'])}"
            )
    return "\n".join(lines) + "\n"


def _graph(a: argparse.Namespace) -> int:
    domain = DOMAINS[a.domain].build(a)
    graph = domain.graph
    if graph is None:
        from hmdp._errors import HMDPError

        raise HMDPError(f"domain {domain.name!r} has no task graph")
    sys.stdout.write(graph.to_dot() if a.dot else graph.describe() + "\n")
    return 0


def _json_default(x: Any) -> Any:
    if hasattr(x, "item"):
        return x.item()
    raise TypeError(f"not JSON serializable: {type(x).__name__}")


def _table(r: dict[str, Any]) -> str:
    params = " ".join(f"{k}={v}" for k, v in r["params"].items())
    rows = [
        ("states", f"{r['states']:,}"),
        ("actions", str(r["actions"])),
        ("nnz", f"{r['nnz']:,}"),
        ("build time", f"{r['build_seconds']:.3f} s"),
        ("solve time", f"{r['solve_seconds']:.3f} s"),
        ("iterations", str(r["iterations"])),
        ("converged", f"{r['converged']} (error bound {r['error_bound']:.3g}, tol {r['tol']:g})"),
        ("mean value over initial", f"{r['mean_initial_value']:.6f}"),
    ]
    width = max(len(k) for k, _ in rows)
    lines = [f"{r['domain']} ({params}): flat value iteration, {r['method']}"]
    lines += [f"  {k:<{width}}  {v}" for k, v in rows]
    if r["samples"]:
        lines.append("  sample start states:")
        for s in r["samples"]:
            st = ", ".join(f"{k}={v}" for k, v in s["state"].items())
            lines.append(f"    {s['index']:>8}  ({st})  V = {s['value']:.6f}  act {s['action']}")
    return "\n".join(lines) + "\n"


# ---- entry point -----------------------------------------------------------------------------------
def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``hmdp`` command line; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        stream=sys.stderr,
        format="%(name)s: %(message)s",
    )
    from hmdp._errors import HMDPError

    try:
        return int(args.handler(args))
    except MemoryError as exc:  # our MemoryLimitError (a size over budget), or numpy's own
        text = str(exc) or "out of memory"
        if type(exc) is MemoryError or type(exc).__module__.startswith("numpy"):
            text = f"out of memory: {text}"
        print(f"hmdp: error: {text}", file=sys.stderr)
        return 2
    except HMDPError as exc:
        print(f"hmdp: error: {exc}", file=sys.stderr)
        return 1
    except BrokenPipeError:
        # the reader went away (hmdp ... | head): no traceback; point stdout at devnull so the
        # interpreter's final flush does not raise again (the recipe of Python's signal docs)
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141  # 128 + SIGPIPE, what a shell reports for a command killed by the pipe


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
