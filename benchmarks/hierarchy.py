"""Benchmark of the hierarchical (MAXQ) solver against flat value iteration on Taxi.

For Taxi with N in 5, 10, 20, 30, 50 and k in 4, 8, 16 landmarks (``S = N^2 (k+1) k`` flat
states; 680,000 at N = 50, k = 16), one run:

- the model (flat ``TabularMDP`` and its task graph) is built once and shared; its build
  time is reported apart (``taxi.make_mdp`` and ``taxi_graph.build``);
- flat: :func:`hmdp.solvers.value_iteration` (Jacobi, tol 1e-8), the faster of 1 and all
  numba threads (on a shared, loaded machine the parallel sweep can lose);
- hierarchical: :func:`hmdp.solvers.solve_hierarchy` with state abstraction and the safety
  check: the first solve of a graph with a fresh ``HierarchyCache`` (it runs the check and finds
  the abstract state sets, kept in the cache) and later solves with the same cache (best of
  three), split into building the abstract subtask models and solving them; then, timed
  apart, the full-state pass over the states outside the checked scope (not reachable from
  ``mdp.initial``), run on first use of their values;
- wall and CPU (``time.process_time``) seconds and the load average (JSON ``load_avg``), peak
  traced memory (``tracemalloc``, numpy allocations included), stored values (flat: S x A Q
  values; hierarchical: completion values C(i, s, a) over active abstract states and callable
  children), and the largest difference of the values over the reachable non-terminal states
  and over all of them.

Writes a markdown table to stdout (and ``--out`` as JSON) and a PNG plot. Usage::

    python benchmarks/hierarchy.py                 # the full grid, a few minutes
    python benchmarks/hierarchy.py --quick         # N in 5, 10, 20 and k in 4, 8
    python benchmarks/hierarchy.py --slip 0.2 --sizes 50 --terminals 16
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
import tracemalloc
from typing import Any

import numpy as np

from hmdp.domains import taxi, taxi_graph
from hmdp.solvers import HierarchyCache, solve_hierarchy, value_iteration

DIETTERICH = {"flat Q values": 3000, "MAXQ values with abstraction": 632}


def timed(fn: Any, *args: Any, **kwargs: Any) -> tuple[Any, float, float, float]:
    """Return (result, wall s, CPU s, peak traced MiB) of a call; memory from a second, traced call."""
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn(*args, **kwargs)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    tracemalloc.start()
    fn(*args, **kwargs)
    peak = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    return out, wall, cpu, peak


def clocked(fn: Any, *args: Any, **kwargs: Any) -> tuple[Any, float]:
    """Return (result, wall seconds) of one call."""
    t0 = time.perf_counter()
    return fn(*args, **kwargs), time.perf_counter() - t0


def run_one(n: int, k: int, slip: float, tol: float) -> dict[str, Any]:
    mdp, t_mdp = clocked(taxi.make_mdp, n, k, slip)
    graph, t_graph = clocked(taxi_graph.build, mdp, taxi.landmarks(n, k))
    _, t_reach = clocked(lambda: graph.reachable)
    runs = []
    for threads in (1, None):
        t0, c0 = time.perf_counter(), time.process_time()
        flat = value_iteration(mdp, tol=tol, n_threads=threads)
        runs.append((time.perf_counter() - t0, time.process_time() - c0, threads, flat))
    f_wall, f_cpu, f_threads, flat = min(runs, key=lambda x: x[0])
    tracemalloc.start()
    value_iteration(mdp, tol=tol, n_threads=1)
    f_mem = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    # first solve: the safety check and the abstract state sets (kept in the fresh cache), then the solve
    cache = HierarchyCache()
    t0, c0 = time.perf_counter(), time.process_time()
    first = solve_hierarchy(graph, check=True, tol=1e-9, cache=cache)
    first_wall, first_cpu = time.perf_counter() - t0, time.process_time() - c0
    # later solves of the same graph with the same cache (the analysis reused): the best of three
    best = (np.inf, np.inf, None)
    for _ in range(3):
        t0, c0 = time.perf_counter(), time.process_time()
        hs = solve_hierarchy(graph, check=True, tol=1e-9, cache=cache)
        w, c = time.perf_counter() - t0, time.process_time() - c0
        if w < best[0]:
            best = (w, c, hs)
    h_wall, h_cpu, hs = best
    tracemalloc.start()
    solve_hierarchy(graph, check=True, tol=1e-9, cache=cache)
    h_mem = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    live = ~mdp.terminal & graph.reachable
    idx = np.flatnonzero(live)
    diff = float(np.abs(hs.values_at(idx) - flat.values[idx]).max())
    # the states outside the checked scope (not reachable from mdp.initial): solved on full states on first
    # use; timed apart, and the values compared at every non-terminal state
    t0, c0 = time.perf_counter(), time.process_time()
    all_values = hs.values
    out_wall, out_cpu = time.perf_counter() - t0, time.process_time() - c0
    diff_all = float(np.abs(all_values - flat.values)[~mdp.terminal].max())
    return {
        "N": n,
        "k": k,
        "slip": slip,
        "states": mdp.n_states,
        "nnz": int(mdp.transitions.nnz),
        "build_mdp_s": t_mdp,
        "build_graph_s": t_graph,
        "reachable_s": t_reach,
        "flat_s": f_wall,
        "flat_cpu_s": f_cpu,
        "flat_threads": "all" if f_threads is None else f_threads,
        "flat_sweeps": int(flat.iterations),
        "flat_mem_mib": f_mem,
        "flat_stored": mdp.n_states * mdp.n_actions,
        "first_s": first_wall,
        "first_cpu_s": first_cpu,
        "first_check_s": first.timings["check"],
        "hier_s": h_wall,
        "hier_cpu_s": h_cpu,
        "hier_check_s": hs.timings["check"],
        "hier_models_s": hs.timings["build"],
        "hier_solve_s": hs.timings["solve"],
        "hier_mem_mib": h_mem,
        "outside_states": int(hs.outside.sum()),
        "outside_s": out_wall,
        "outside_cpu_s": out_cpu,
        "hier_stored": hs.n_stored,
        "stored_per_subtask": dict(hs.stored_values),
        "max_diff": diff,
        "max_diff_all": diff_all,
        "mean_initial_flat": float(mdp.initial @ flat.values),
        "mean_initial_hier": float(mdp.initial @ all_values),
        "speedup": f_wall / h_wall,
        "speedup_cpu": f_cpu / h_cpu,
        "speedup_first": f_wall / first_wall,
        # the machine's load when the row was done (1, 5, 15 minutes): wall times on a shared machine
        # are inflated by it, CPU times much less
        "load_avg": list(os.getloadavg()),
    }


def table(rows: list[dict[str, Any]]) -> str:
    head = (
        "| N | k | states | flat VI s (sweeps) / CPU s | first solve s (check + analysis) | "
        "solve s = models + solve / CPU s | speed-up wall / CPU | speed-up, first solve | "
        "peak MiB flat / hier | stored flat / hier | outside states, full-state pass s | "
        "max abs diff reachable / all |"
    )
    sep = "|" + "---|" * 12
    lines = [head, sep]
    for r in rows:
        lines.append(
            f"| {r['N']} | {r['k']} | {r['states']:,} | {r['flat_s']:.3f} ({r['flat_sweeps']}) / "
            f"{r['flat_cpu_s']:.3f} | {r['first_s']:.3f} ({r['first_check_s']:.3f}) | "
            f"{r['hier_s']:.3f} = {r['hier_models_s']:.3f} + {r['hier_solve_s']:.3f} / "
            f"{r['hier_cpu_s']:.3f} | "
            f"{r['speedup']:.1f}x / {r['speedup_cpu']:.1f}x | {r['speedup_first']:.1f}x | "
            f"{r['flat_mem_mib']:.0f} / {r['hier_mem_mib']:.0f} | "
            f"{r['flat_stored']:,} / {r['hier_stored']:,} | {r['outside_states']:,}, {r['outside_s']:.3f} | "
            f"{r['max_diff']:.1e} / {r['max_diff_all']:.1e} |"
        )
    return "\n".join(lines)


def plot(rows: list[dict[str, Any]], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    for k, marker in zip(sorted({r["k"] for r in rows}), "osD^", strict=False):
        rs = sorted((r for r in rows if r["k"] == k), key=lambda r: r["states"])
        S = [r["states"] for r in rs]
        ax1.loglog(S, [r["flat_s"] for r in rs], marker=marker, ls="-", color="C0", label=f"flat VI, k={k}")
        ax1.loglog(
            S, [r["hier_s"] for r in rs], marker=marker, ls="--", color="C1", label=f"solve_hierarchy, k={k}"
        )
        ax1.loglog(
            S,
            [r["first_s"] for r in rs],
            marker=marker,
            ls=":",
            color="C2",
            label=f"first solve_hierarchy (check + analysis), k={k}",
        )
        ax2.loglog(
            S, [r["flat_stored"] for r in rs], marker=marker, ls="-", color="C0", label=f"flat Q, k={k}"
        )
        ax2.loglog(
            S, [r["hier_stored"] for r in rs], marker=marker, ls="--", color="C1", label=f"MAXQ C, k={k}"
        )
    ax1.set_xlabel("flat states")
    ax1.set_ylabel("seconds (wall)")
    ax1.set_title("Taxi: flat value iteration vs hierarchical solve")
    ax1.legend(fontsize=6)
    ax2.set_xlabel("flat states")
    ax2.set_ylabel("stored values")
    ax2.set_title("stored values")
    ax2.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="N in 5, 10, 20 and k in 4, 8")
    p.add_argument("--sizes", type=str, default=None, help="comma-separated N (default 5,10,20,30,50)")
    p.add_argument("--terminals", type=str, default=None, help="comma-separated k (default 4,8,16)")
    p.add_argument("--slip", type=float, default=0.0)
    p.add_argument("--tol", type=float, default=1e-8, help="flat value iteration tolerance")
    p.add_argument("--out", type=str, default=None, help="write the rows as JSON here")
    p.add_argument(
        "--plot",
        type=str,
        default=None,
        help="PNG path (default docs/img/hierarchy_benchmark.png for the full grid, none with --quick)",
    )
    a = p.parse_args(argv)
    if a.plot is None and not (a.quick or a.sizes or a.terminals):
        a.plot = "docs/img/hierarchy_benchmark.png"
    sizes = [5, 10, 20] if a.quick else [5, 10, 20, 30, 50]
    ks = [4, 8] if a.quick else [4, 8, 16]
    if a.sizes:
        sizes = [int(x) for x in a.sizes.split(",")]
    if a.terminals:
        ks = [int(x) for x in a.terminals.split(",")]
    # warm the numba caches and the solver's code paths
    solve_hierarchy(taxi.make(10, 4).graph)
    value_iteration(taxi.make_mdp(5, 4))
    rows = []
    for n in sizes:
        for k in ks:
            if k > n * n:
                continue
            r = run_one(n, k, a.slip, a.tol)
            rows.append(r)
            print(
                f"N={n} k={k} S={r['states']:,}: flat {r['flat_s']:.3f}s, hierarchical {r['hier_s']:.3f}s "
                f"(first {r['first_s']:.3f}s), max diff {r['max_diff_all']:.1e}, "
                f"load {os.getloadavg()[0]:.1f}",
                file=sys.stderr,
                flush=True,
            )
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"load average at the end "
        f"{', '.join(f'{x:.1f}' for x in os.getloadavg())}; slip {a.slip}\n"
    )
    print(table(rows))
    five = [r for r in rows if r["N"] == 5 and r["k"] == 4]
    if five:
        r = five[0]
        print(
            f"\nTaxi 5x5, k=4: flat Q values {r['flat_stored']:,} (Dietterich 2000: "
            f"{DIETTERICH['flat Q values']:,}); hierarchical {r['hier_stored']:,} "
            f"(Dietterich's MAXQ with his five "
            f"abstraction conditions: {DIETTERICH['MAXQ values with abstraction']}); per subtask: "
            + ", ".join(f"{k} {v}" for k, v in r["stored_per_subtask"].items())
        )
    if a.out:
        with open(a.out, "w") as f:
            json.dump(rows, f, indent=1)
    if a.plot:
        os.makedirs(os.path.dirname(a.plot) or ".", exist_ok=True)
        plot(rows, a.plot)
        print(f"\nplot: {a.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
