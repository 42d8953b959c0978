"""The soft solver inside IRL training: milliseconds per epoch under each solver strategy.

CHIRL's epoch is one soft solve and one occupancy solve per leaf (and DeepMaxEntIRL's, per
context on the flat MDP), with rewards that change a little between epochs. This script trains
each (task, method) under four strategies of :func:`hmdp.solvers.soft_value_iteration`, with
the same demonstrations, seed and start, and interleaves their epochs (one epoch of each
strategy in turn) so that machine load hits all alike:

``vi``
    value iteration from the last epoch's values;
``pi``
    soft policy iteration (a factorization per Newton step);
``auto-nomem``
    ``method="auto"`` without memory between epochs: up to 50 sweeps, then Newton steps whose
    factorization is reused as chord steps within the call;
``auto``
    the default: ``"auto"`` with one :class:`hmdp.solvers.SolverCache` per context, so after a
    solve that needed Newton steps the next skips the sweeps, and its chord steps start from
    the occupancy's factorization of the last policy.

Every strategy reaches the same fixed point to ``tol`` (1e-8), so the learners' NLLs agree to
that tolerance; the script checks it. It prints mean and median milliseconds per epoch (after
``--warmup`` epochs) and the ratio of each to ``auto``, at each ``--threads`` (torch and numba
threads), and writes the rows as JSON with ``--out``. Usage::

    python benchmarks/irl_epochs.py                    # Taxi 10, Taxi 20, JctNav; CHIRL and DeepIRL
    python benchmarks/irl_epochs.py --quick            # Taxi 5 only, a few epochs (smoke run)
    python benchmarks/irl_epochs.py --cases taxi20 --methods chirl --epochs 30 --threads 1,2
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from typing import Any

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

STRATEGIES = ("vi", "pi", "auto-nomem", "auto")
CASES = {"taxi5": ("taxi", {"size": 5}), "taxi10": ("taxi", {"size": 10}), "taxi20": ("taxi", {"size": 20})}
CASES["jctnav"] = ("jctnav", {})
DEFAULT_CASES = ("taxi10", "taxi20", "jctnav")
#: the strategies' NLLs at the first epoch (same parameters): equal to the solver tolerance ...
FIRST_NLL_RTOL = 1e-8
#: ... and after all epochs: the float32 reward network amplifies those 1e-10 differences about
#: tenfold every five epochs (1e-6 after 22 on Taxi 20x20, for every pair of strategies alike)
FINAL_NLL_RTOL = 1e-4


def _solver_options(strategy: str) -> dict[str, Any]:
    return {"vi": {"method": "value-iteration"}, "pi": {"method": "policy-iteration"}}.get(strategy, {})


def make_learners(case: str, method: str, trajectories: int, seed: int) -> dict[str, Any]:
    """One learner per strategy, all on the same task, demonstrations, seed and device (CPU)."""
    from chirl.baselines import METHODS, make_learner
    from chirl.tasks import make_task

    domain, opts = CASES[case]
    task = make_task(domain, **opts)
    kind = METHODS[method][1]
    demos = task.demonstrations(task.expert_trajectories(trajectories, seed), kind)
    problems = task.problems(kind)
    return {
        s: make_learner(
            method, problems, demos, seed=seed, eval_every=0, device="cpu", solver_options=_solver_options(s)
        )
        for s in STRATEGIES
    }


def step(strategy: str, learner: Any) -> float:
    """One epoch; seconds. ``auto-nomem`` forgets the solver memory first."""
    if strategy == "auto-nomem":
        learner._caches.clear()  # the learner's per-context SolverCache objects (benchmark only)
    t0 = time.perf_counter()
    learner.step()
    return time.perf_counter() - t0


def run(case: str, method: str, threads: int, epochs: int, warmup: int, trajectories: int, seed: int) -> dict:
    """Train the four strategies side by side; one result row."""
    import numba
    import torch

    numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
    torch.set_num_threads(threads)
    learners = make_learners(case, method, trajectories, seed)
    for lr in learners.values():
        lr.torch_threads = threads
    times: dict[str, list[float]] = {s: [] for s in STRATEGIES}
    for e in range(warmup + epochs):
        for s, lr in learners.items():
            t = step(s, lr)
            if e >= warmup:
                times[s].append(t)
    nll = {s: lr.history[-1].nll for s, lr in learners.items()}
    for which, rtol in ((0, FIRST_NLL_RTOL), (warmup + epochs - 1, FINAL_NLL_RTOL)):
        got = {s: lr.history[which].nll for s, lr in learners.items()}
        ref = got["auto"]
        for s, v in got.items():  # same fixed points to tol: the training runs stay together
            if not abs(v - ref) <= rtol * (1.0 + abs(ref)):
                raise AssertionError(
                    f"{case}/{method}: NLL of epoch {which + 1} under {s} is {v!r}, under auto {ref!r}"
                )
    mean = {s: statistics.fmean(t) for s, t in times.items()}
    med = {s: statistics.median(t) for s, t in times.items()}
    return {
        "case": case,
        "method": method,
        "threads": threads,
        "epochs_timed": epochs,
        "warmup": warmup,
        "mean_ms": {s: 1e3 * v for s, v in mean.items()},
        "median_ms": {s: 1e3 * v for s, v in med.items()},
        "ratio_mean_to_auto": {s: mean[s] / mean["auto"] for s in STRATEGIES},
        "final_nll": nll,
    }


def table(rows: list[dict]) -> str:
    """Markdown table: mean (median) ms per epoch and the mean's ratio to ``auto``."""
    head = (
        "| case | method | threads | "
        + " | ".join(STRATEGIES)
        + " | "
        + " | ".join(f"{s} / auto" for s in STRATEGIES[:-1])
    )
    lines = [head + " |", "|" + "---|" * (3 + 2 * len(STRATEGIES) - 1)]
    for r in rows:
        cells = [f"{r['mean_ms'][s]:.1f} ({r['median_ms'][s]:.1f})" for s in STRATEGIES]
        ratios = [f"{r['ratio_mean_to_auto'][s]:.2f}" for s in STRATEGIES[:-1]]
        lines.append(f"| {r['case']} | {r['method']} | {r['threads']} | " + " | ".join(cells + ratios) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    ap.add_argument("--cases", default=",".join(DEFAULT_CASES), help=f"of {', '.join(CASES)}")
    ap.add_argument("--methods", default="chirl,deepirl")
    ap.add_argument("--threads", default="1,2", help="torch and numba threads, comma-separated")
    ap.add_argument("--epochs", type=int, default=20, help="timed epochs per strategy")
    ap.add_argument("--warmup", type=int, default=2, help="untimed first epochs (numba, torch start-up)")
    ap.add_argument("--trajectories", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="Taxi 5x5, 1 thread, 3 epochs")
    ap.add_argument("--out", default=None, help="write the rows as JSON here")
    a = ap.parse_args(argv)
    if a.quick:
        a.cases, a.threads, a.epochs, a.warmup = "taxi5", "1", 3, 1
    cases = [c for c in a.cases.split(",") if c]
    bad = [c for c in cases if c not in CASES]
    if bad:
        ap.error(f"unknown case(s) {', '.join(bad)}; cases: {', '.join(CASES)}")
    threads = [int(t) for t in a.threads.split(",") if t]
    load = os.getloadavg()[0]
    rows = []
    for t in threads:
        for c in cases:
            for m in (m for m in a.methods.split(",") if m):
                rows.append(run(c, m, t, a.epochs, a.warmup, a.trajectories, a.seed))
                print(table(rows[-1:]).splitlines()[-1], flush=True)
    print()
    print(table(rows))
    print(f"\nload average {load:.2f} at the start, {os.getloadavg()[0]:.2f} at the end; {platform.node()}")
    if a.out:
        meta = {"load_start": load, "load_end": os.getloadavg()[0], "argv": sys.argv[1:]}
        with open(a.out, "w") as f:
            json.dump({"meta": meta, "rows": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
