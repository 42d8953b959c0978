"""Per-call cost of the flat solvers on small models (the regime of CHIRL's leaves).

Random models with S states (4 actions, 3 successors per pair, 10% terminal states,
gamma 0.95), state rewards re-drawn slightly per call as CHIRL's learner does between
epochs. Timed (medians over ``--repeats`` calls, microseconds):

- ``soft cold``: ``soft_value_iteration(m, rewards=r, tol=1e-8)`` from zero;
- ``soft warm``: the same with ``values0=`` the previous call's values (reward moved by 1e-3);
- ``occupancy``: ``occupancy(m, soft.policy, start)`` (exact);
- ``value_iteration``: hard VI to 1e-8.

Usage::

    python benchmarks/solver_overhead.py [--sizes 25,104,500] [--repeats 200]
"""

from __future__ import annotations

import argparse
import inspect
import os
import statistics
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import scipy.sparse as sp

from hmdp import TabularMDP
from hmdp.solvers import occupancy, soft_value_iteration, value_iteration


def small_model(S: int, A: int = 4, k: int = 3, seed: int = 0) -> TabularMDP:
    """Build a random model with 10% terminal states (at least one)."""
    rng = np.random.default_rng(seed)
    rows = np.repeat(np.arange(S * A), k)
    cols = rng.integers(0, S, size=S * A * k)
    p = rng.random(S * A * k) + 0.1
    T = sp.csr_matrix((p, (rows, cols)), shape=(S * A, S))
    T = sp.csr_matrix(sp.diags(1.0 / np.asarray(T.sum(axis=1)).ravel()) @ T)
    term = np.zeros(S, dtype=bool)
    term[rng.choice(S, size=max(1, S // 10), replace=False)] = True
    return TabularMDP(T, rng.random((S, A)), 0.95, terminal=term)


def median_us(fn: Callable[[], Any], repeats: int) -> float:
    fn()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts) * 1e6


def _row(S: int, repeats: int, warm_ok: bool) -> str:
    m = small_model(S)
    rng = np.random.default_rng(1)
    r = rng.normal(size=S)
    start = np.full(S, 1.0 / S)
    cold = soft_value_iteration(m, rewards=r, tol=1e-8)
    state = {"v": cold.values, "r": r}

    def warm_call() -> Any:
        state["r"] = state["r"] + 1e-3 * rng.normal(size=S)
        res = soft_value_iteration(m, rewards=state["r"], tol=1e-8, values0=state["v"])
        state["v"] = res.values
        return res

    t_cold = median_us(lambda: soft_value_iteration(m, rewards=r, tol=1e-8), repeats)
    warm = "-"
    if warm_ok:
        t_warm = median_us(warm_call, repeats)
        warm = f"{t_warm:.0f} us ({warm_call().iterations})"
    t_occ = median_us(lambda: occupancy(m, cold.policy, start), repeats)
    t_vi = median_us(lambda: value_iteration(m, tol=1e-8), repeats)
    return f"| {S} | {t_cold:.0f} us ({cold.iterations}) | {warm} | {t_occ:.0f} us | {t_vi:.0f} us |"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="25,104,500")
    ap.add_argument("--repeats", type=int, default=200)
    args = ap.parse_args(argv)
    warm_ok = "values0" in inspect.signature(soft_value_iteration).parameters
    print(f"# command: {' '.join([os.path.basename(sys.executable), *sys.argv])}")
    print(f"# load average: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print("| S | soft cold (sweeps) | soft warm (sweeps) | occupancy | value_iteration |")
    print("|---|---|---|---|---|")
    for S in [int(x) for x in args.sizes.split(",")]:
        print(_row(S, args.repeats, warm_ok), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
