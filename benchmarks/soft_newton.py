"""Soft value iteration against soft policy iteration (Newton) on CHIRL's leaves and random models.

Both are ``hmdp.solvers.soft_value_iteration(model, rewards=r, tol=1e-8, n_threads=1, method=...)``:
``"value-iteration"`` (Jacobi sweeps of the soft Bellman operator ``T``) and ``"policy-iteration"``
(Newton on ``V = T V``: one exact sparse LU solve ``(I - P_pi) V' = T V - P_pi V`` a step). Models:

- CHIRL leaves: JctNav's (1024 states), Taxi 20 x 20's Get (1604) and one Nav (400), the Taxi
  20 x 20 flat leaf (8000), Taxi 5 x 5's Get (104) and one Nav (25);
- random models (``solver_overhead.small_model``: 4 actions, 3 successors per pair, 10% terminal
  states, gamma 0.95) at S = 1e3, 1e4, 1e5;
- a GoalNav grid of 99,856 states (``goalnav.make_mdp(size=158)``: 158 x 158 cells x 4 destinations).

State rewards ``r = 0.3 * normal(S)``. Timed, as medians of ``--repeats`` calls (``--repeats-large``
above 50,000 states) after one warm-up call, in process CPU time (``time.process_time``, one core for
everything; wall time is in the JSON too):

- ``cold``: from ``V = 0``;
- ``warm``: ``values0=`` the previous call's values, the reward moved by ``1e-2 * normal(S)`` before
  each call (as CHIRL's learner does between epochs); both methods see the same reward sequence;
- ``PI first``: the first policy-iteration call on the model (it also finds the fill-reducing
  order that later calls reuse, ``prep.lazy["lu_order"]``);
- ``occupancy``: ``occupancy(model, policy, start)`` (exact, uniform start).

Iterations are the results' ``iterations``: sweeps of value iteration; bound checks of policy
iteration, with one LU solve between consecutive checks (so one solve fewer than checks).

Every pair of results (cold, and each warm step) must agree, ``max |V_vi - V_pi| <= 2 tol``: both
carry the guarantee ``||V - V*||_inf <= tol``; the run stops with an error otherwise. ``LU fill``
is ``nnz(L + U) / nnz(I - P_pi)`` under the order policy iteration uses (``dense``: the model is
solved by a dense LU). On models above ``--probe-above`` states, exact occupancy and then policy
iteration are first run once in a forked child, killed after ``--pi-budget`` CPU seconds or at
``--pi-memory`` GiB: a sparse LU of a random graph fills in (at 1e4 states one factorization takes
about 40 s of CPU), and such rows say what happened instead.

Usage (from the repository root)::

    .venv/bin/python benchmarks/soft_newton.py --out docs/results/soft_newton.json
    .venv/bin/python benchmarks/soft_newton.py --quick      # models of up to 2000 states
"""

from __future__ import annotations

import os

if __name__ == "__main__":  # not on import (the tests): it would leak into their subprocesses
    # One core for every part (numba gets n_threads=1 below; OpenBLAS runs the dense LU of small
    # models): process CPU time is then the time of one core. Set these variables to override.
    for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

import argparse
import json
import multiprocessing as mp
import platform
import resource
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import scipy
import scipy.sparse as sp
import scipy.sparse.linalg as spla

sys.path.insert(0, str(Path(__file__).resolve().parent))
from solver_overhead import small_model  # the benchmark folder is not a package

from hmdp.solvers import occupancy, soft_value_iteration
from hmdp.solvers._common import prepare, use_dense

TOL = 1e-8
METHODS = ("value-iteration", "policy-iteration")
QUICK_MAX_STATES = 2000
LARGE_STATES = 50_000  # models above this use --repeats-large (a second or more a call)


@dataclass
class Case:
    """One model of the benchmark."""

    name: str
    model: Any  # TabularMDP or SMDP
    n_states: int


def _leaf(problems: list[Any], subtask: str) -> Any:
    """Return the model of the first leaf of ``subtask`` (``Nav`` matches ``Nav(t)``)."""
    for p in problems:
        if p.subtask is not None and (p.subtask == subtask or p.subtask.startswith(subtask + "(")):
            return p.model
    raise LookupError(f"no leaf for subtask {subtask!r} among {[p.subtask for p in problems]}")


def build_cases(quick: bool, only: set[str] | None = None) -> list[Case]:
    """Build the benchmark's models, smallest groups first (a CHIRL domain only when needed)."""

    def want(*names: str) -> bool:
        return only is None or any(n in only for n in names)

    cases: list[Case] = []

    def add(name: str, model: Any) -> None:
        S = int(model.n_states)
        if want(name) and (not quick or S <= QUICK_MAX_STATES):
            cases.append(Case(name, model, S))

    if want("taxi5-nav", "taxi5-get", "jctnav", "taxi20-nav", "taxi20-get", "taxi20-flat"):
        import chirl.tasks as cd  # imported only when a CHIRL leaf is asked for

        if want("taxi5-nav", "taxi5-get"):
            t5 = cd.TaxiTask(size=5).problems("abstract")
            add("taxi5-nav", _leaf(t5, "Nav"))
            add("taxi5-get", _leaf(t5, "Get"))
        if want("jctnav"):
            add("jctnav", cd.JctNavTask().problems("abstract")[0].model)
        if want("taxi20-nav", "taxi20-get", "taxi20-flat"):
            task = cd.TaxiTask(size=20)
            t20 = task.problems("abstract")
            add("taxi20-nav", _leaf(t20, "Nav"))
            add("taxi20-get", _leaf(t20, "Get"))
            if want("taxi20-flat") and not quick:
                add("taxi20-flat", task.problems("flat")[0].model)
    for S in (1_000, 10_000, 100_000):
        name = f"random-{S:.0e}".replace("+0", "")
        if want(name) and (not quick or S <= QUICK_MAX_STATES):
            add(name, small_model(S))
    if want("goalnav-1e5") and not quick:
        from hmdp.domains import goalnav

        # make_mdp, not make: make also builds dense one-hot cell features, S x N^2 (20 GB here)
        add("goalnav-1e5", goalnav.make_mdp(size=158))
    return cases


def timed(fn: Callable[[], Any], repeats: int) -> tuple[float, float, list[Any]]:
    """(median CPU seconds, median wall seconds, results) of ``repeats`` calls after one warm-up."""
    fn()
    cpu, wall, out = [], [], []
    for _ in range(repeats):
        c, w = time.process_time(), time.perf_counter()
        out.append(fn())
        cpu.append(time.process_time() - c)
        wall.append(time.perf_counter() - w)
    return statistics.median(cpu), statistics.median(wall), out


def solve(model: Any, r: np.ndarray, method: str, values0: np.ndarray | None = None) -> Any:
    res = soft_value_iteration(model, rewards=r, tol=TOL, n_threads=1, method=method, values0=values0)
    if not res.converged:
        raise RuntimeError(f"{method} did not converge (bound {res.error_bound:.3g})")
    return res


def _probe_child(fn: Callable[[], Any], memory_gib: float, conn: Any) -> None:
    """Run ``fn`` once under an address-space limit and send "ok" or the error."""
    try:
        page = os.sysconf("SC_PAGE_SIZE")
        with open("/proc/self/statm") as f:
            vsz = int(f.read().split()[0]) * page
        limit = vsz + int(memory_gib * 2**30)
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
        fn()
        conn.send(("ok", ""))
    except BaseException as e:  # report whatever stopped it, MemoryError included
        conn.send(("error", f"{type(e).__name__}: {e}"))
    finally:
        conn.close()


def _cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a process so far (Linux ``/proc``)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def probe(fn: Callable[[], Any], budget_s: float, memory_gib: float) -> str | None:
    """None if one call of ``fn`` in a forked child ends within the budget, else why not.

    The budget is the child's CPU time, not wall time, so that a loaded machine (a
    background sweep) does not kill a call that fits.
    """
    ctx = mp.get_context("fork")  # the child inherits the built model: no rebuild, no pickling
    recv, send = ctx.Pipe(duplex=False)
    child = ctx.Process(target=_probe_child, args=(fn, memory_gib, send))
    child.start()
    send.close()
    assert child.pid is not None
    cpu = 0.0
    while not recv.poll(0.05):
        try:
            cpu = _cpu_seconds(child.pid)
        except (OSError, IndexError, ValueError):  # exited between the poll and the read
            if not child.is_alive():
                break
            continue
        if cpu > budget_s:
            child.kill()
            child.join()
            return f"> {budget_s:g} s CPU (killed)"
    try:
        msg = recv.recv()
    except EOFError:
        msg = ("error", f"child died (exit code {child.exitcode})")
    child.join()
    if msg[0] == "ok":
        return None
    return f"{msg[1]} after {cpu:.1f} s CPU (limit {memory_gib:g} GiB)"


def lu_fill(model: Any, policy: np.ndarray) -> float | None:
    """nnz(L + U) / nnz(I - P_pi) of SuperLU under hmdp's ordering (None: dense LU)."""
    prep = prepare(model)
    if use_dense(prep):
        return None
    S, A = prep.n_states, prep.n_actions
    W = sp.csr_matrix((prep.weights, prep.indices, prep.indptr), shape=(S * A, S))
    keep = np.where(prep.terminal[:, None], 0.0, np.where(prep.available, policy, 0.0)).ravel()
    G = sp.csr_matrix((keep, (np.repeat(np.arange(S), A), np.arange(S * A))), shape=(S, S * A))
    M = sp.csc_matrix(sp.eye(S) - G @ W)
    M.eliminate_zeros()
    lu = spla.splu(M.T.tocsc(), permc_spec="MMD_AT_PLUS_A")  # what hmdp factors (M^T, same order)
    return float((lu.L.nnz + lu.U.nnz - S) / M.nnz)


def _time_method(m: Any, r: np.ndarray, steps: list[np.ndarray], method: str, repeats: int) -> dict[str, Any]:
    """First-call, cold and warm timings of one method (results kept under ``_`` keys)."""
    c0, w0 = time.process_time(), time.perf_counter()
    first = solve(m, r, method)
    first_cpu, first_wall = time.process_time() - c0, time.perf_counter() - w0
    cold_cpu, cold_wall, cold = timed(lambda: solve(m, r, method), repeats)
    state: dict[str, Any] = {"v": first.values, "r": r.copy(), "k": 0}

    def warm_call() -> Any:
        state["r"] = state["r"] + steps[state["k"]]
        state["k"] += 1
        res = solve(m, state["r"], method, values0=state["v"])
        state["v"] = res.values
        return res

    warm_cpu, warm_wall, warm = timed(warm_call, repeats)
    its = [x.iterations for x in warm]
    return {
        "first_cpu_s": first_cpu,
        "first_wall_s": first_wall,
        "cold_cpu_s": cold_cpu,
        "cold_wall_s": cold_wall,
        "cold_iterations": int(cold[0].iterations),
        "warm_cpu_s": warm_cpu,
        "warm_wall_s": warm_wall,
        "warm_iterations": int(statistics.median(its)),
        "warm_iterations_range": [int(min(its)), int(max(its))],
        "_cold": cold[0],
        "_warm": warm,
    }


def run_case(
    case: Case, repeats: int, budget_s: float, memory_gib: float, probe_above: int
) -> dict[str, Any]:
    """Measure one model; raises RuntimeError when the two methods disagree by more than 2 tol."""
    m, S = case.model, case.n_states
    rng = np.random.default_rng(0)
    r = rng.normal(size=S) * 0.3
    steps = [1e-2 * rng.normal(size=S) for _ in range(repeats + 1)]  # warm-up step + repeats
    start = np.full(S, 1.0 / S)
    prep = prepare(m)
    row: dict[str, Any] = {
        "repeats": repeats,
        "model": case.name,
        "states": S,
        "actions": prep.n_actions,
        "nnz": int(prep.indices.size),
    }
    vi = _time_method(m, r, steps, "value-iteration", repeats)
    policy = vi["_cold"].policy
    big = S > probe_above
    skip_occ = probe(lambda: occupancy(m, policy, start), budget_s, memory_gib) if big else None
    if skip_occ is None:
        row["occupancy_cpu_s"], row["occupancy_wall_s"], _ = timed(
            lambda: occupancy(m, policy, start), repeats
        )
    else:
        row["occupancy_skipped"] = skip_occ
    if skip_occ is not None:  # policy iteration factors the same pattern at every step
        skip_pi: str | None = f"the single LU of occupancy did not fit ({skip_occ})"
    else:
        skip_pi = probe(lambda: solve(m, r, "policy-iteration"), budget_s, memory_gib) if big else None
    row["value-iteration"] = {k: v for k, v in vi.items() if not k.startswith("_")}
    if skip_pi is not None:
        row["policy_iteration_skipped"] = skip_pi
        return row
    pi = _time_method(m, r, steps, "policy-iteration", repeats)
    row["policy-iteration"] = {k: v for k, v in pi.items() if not k.startswith("_")}
    pairs = [(vi["_cold"], pi["_cold"]), *zip(vi["_warm"], pi["_warm"], strict=True)]
    row["max_abs_dv"] = max(float(np.abs(a.values - b.values).max()) for a, b in pairs)
    if not row["max_abs_dv"] <= 2 * TOL + 1e-12:
        raise RuntimeError(
            f"{case.name}: value iteration and policy iteration disagree by {row['max_abs_dv']:.3g} "
            f"> 2 tol = {2 * TOL:g}; each is guaranteed within tol of V*"
        )
    row["lu_fill"] = lu_fill(m, pi["_cold"].policy)
    row["ratio_cold"] = vi["cold_cpu_s"] / pi["cold_cpu_s"]
    row["ratio_warm"] = vi["warm_cpu_s"] / pi["warm_cpu_s"]
    return row


def _ms(x: float) -> str:
    return f"{x * 1e3:.2f}" if x < 0.01 else f"{x * 1e3:.1f}" if x < 1 else f"{x * 1e3:.0f}"


def markdown_row(row: dict[str, Any]) -> str:
    """One line of the table (``HEADER``)."""
    vi = row["value-iteration"]
    pi = row.get("policy-iteration")
    name = f"{row['model']} | {row['states']}"
    v_cold = f"{_ms(vi['cold_cpu_s'])} ({vi['cold_iterations']})"
    v_warm = f"{_ms(vi['warm_cpu_s'])} ({vi['warm_iterations']})"
    occ = _ms(row["occupancy_cpu_s"]) if "occupancy_cpu_s" in row else f"not run: {row['occupancy_skipped']}"
    if pi is None:
        why = f"not run: {row['policy_iteration_skipped']}"
        return f"| {name} | {v_cold} | {why} | - | {v_warm} | - | - | - | - | {occ} | - |"
    p_cold = f"{_ms(pi['cold_cpu_s'])} ({pi['cold_iterations']})"
    lo, hi = pi["warm_iterations_range"]
    p_warm = f"{_ms(pi['warm_cpu_s'])} ({lo}-{hi})" if lo != hi else f"{_ms(pi['warm_cpu_s'])} ({lo})"
    fill = "dense" if row["lu_fill"] is None else f"{row['lu_fill']:.1f}"
    return (
        f"| {name} | {v_cold} | {p_cold} | {row['ratio_cold']:.1f} | {v_warm} | {p_warm} | "
        f"{row['ratio_warm']:.1f} | {_ms(pi['first_cpu_s'])} | {fill} | {occ} | {row['max_abs_dv']:.1e} |"
    )


HEADER = (
    "| model | S | VI cold ms (sweeps) | PI cold ms (iterations) | VI/PI cold | VI warm ms (sweeps) | "
    "PI warm ms (iterations) | VI/PI warm | PI first call ms | LU fill | occupancy ms | "
    "max abs(V_vi - V_pi) |\n"
    "|---|---|---|---|---|---|---|---|---|---|---|---|"
)


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    ap.add_argument("--quick", action="store_true", help=f"only models of up to {QUICK_MAX_STATES} states")
    ap.add_argument("--repeats", type=int, default=7, help="timed calls per measurement (median)")
    ap.add_argument(
        "--repeats-large", type=int, default=3, help=f"--repeats for models above {LARGE_STATES} states"
    )
    ap.add_argument("--models", default=None, help="comma-separated model names (default: all)")
    ap.add_argument("--pi-budget", type=float, default=4.0, help="CPU seconds for each probe call")
    ap.add_argument("--pi-memory", type=float, default=4.0, help="GiB of address space for each probe")
    ap.add_argument("--probe-above", type=int, default=QUICK_MAX_STATES, help="probe models above S states")
    ap.add_argument("--out", default=None, help="write the rows as JSON here")
    args = ap.parse_args(argv)
    if args.repeats < 1 or args.repeats_large < 1:
        ap.error("--repeats and --repeats-large must be >= 1")
    only = None if args.models is None else {x.strip() for x in args.models.split(",") if x.strip()}

    t_start = time.perf_counter()
    load_start = _load()
    command = " ".join(
        [os.path.basename(sys.executable), *(sys.argv if argv is None else ["soft_newton.py", *argv])]
    )
    print("## Soft value iteration vs soft policy iteration\n")
    print(f"- command: `{command}`")
    print(
        f"- machine: {platform.machine()} {platform.processor() or ''}".rstrip()
        + f", os.cpu_count() = {os.cpu_count()}"
    )
    print(f"- python {platform.python_version()}, numpy {np.__version__}, scipy {scipy.__version__}")
    print(
        f"- OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}, "
        f"numba n_threads=1, tol={TOL:g}"
    )
    print(f"- load average at start (1, 5, 15 min): {load_start} (a background sweep may be running)")
    print(
        f"- times: process CPU ms, medians of {args.repeats} calls ({args.repeats_large} above "
        f"{LARGE_STATES} states) after one warm-up; wall times in --out\n"
    )

    # compile / load the numba kernels of both paths before any timing
    tiny = small_model(200, seed=3)
    for method in METHODS:
        res = solve(tiny, np.zeros(200), method)
        occupancy(tiny, res.policy, np.full(200, 1 / 200))
    t_build = time.perf_counter()
    cases = build_cases(args.quick, only)
    build_s = time.perf_counter() - t_build
    print(HEADER, flush=True)
    rows = []
    for case in cases:
        repeats = args.repeats if case.n_states <= LARGE_STATES else args.repeats_large
        row = run_case(case, repeats, args.pi_budget, args.pi_memory, args.probe_above)
        rows.append(row)
        print(markdown_row(row), flush=True)
    load_end = _load()
    total_s = time.perf_counter() - t_start
    print(f"\n- load average at end: {load_end}; models built in {build_s:.1f} s; total {total_s:.0f} s wall")
    if args.out:
        out = {
            "command": command,
            "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform()},
            "versions": {
                "python": platform.python_version(),
                "numpy": np.__version__,
                "scipy": scipy.__version__,
            },
            "load_start": load_start,
            "load_end": load_end,
            "tol": TOL,
            "repeats": args.repeats,
            "total_wall_s": total_s,
            "rows": rows,
        }
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
