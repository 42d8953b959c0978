"""Probe of Bellman-sweep kernel variants at S = 1e6 (docs/benchmarks.md, "Flat solvers").

Same random model as ``benchmarks/solvers.py``. Times (medians of interleaved rounds, ms) at 1 and 2 numba
threads: scipy's action-major baseline, the gather-only probe, the production kernel for this
model (``hard_sweeps(prep.scattered)``: on a large scattered model the prefetching
``sweep_range_far`` serial and ``bellman_sweep_far`` over 256 chunks), the plain loop
without prefetching (``sweep_range`` / ``bellman_sweep``, with 2 / 16 / 256 chunks), that loop with
``fastmath`` + ``error_model="numpy"``, with fixed-trip ``for`` rows, and with a software
prefetch of ``v[idx[k + D]]`` at D = 8 and 128 (the production distance is 32). Every variant
is checked to give the production kernel's values (exactly; fastmath to rounding). Usage::

    python benchmarks/sweep_variants.py [S] [rounds]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
from collections.abc import Callable
from typing import Any

import numba
import numpy as np
from numba import njit, prange

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from benchmarks.solvers import GAMMA, action_major, gather_probe, interleaved, random_model
from hmdp.solvers import _kernels as K
from hmdp.solvers._common import prepare


def _variant(fastmath: bool, for_rows: bool) -> Callable[..., Any]:
    """Return the plain loop with ``fastmath`` (and the numpy error model), or with ``for`` rows."""

    @njit(fastmath=fastmath, error_model="numpy" if fastmath else "python")
    def sweep(indptr, indices, weights, rmask, terminal, tv, v, v_out, lo, hi):  # pragma: no cover
        n_actions = rmask.shape[1]
        dmin = np.inf
        dmax = -np.inf
        row = lo * n_actions
        k = indptr[row]
        for s in range(lo, hi):
            best = -np.inf
            for a in range(n_actions):
                acc = rmask[s, a]
                if for_rows:
                    for j in range(indptr[row], indptr[row + 1]):
                        acc += weights[j] * v[np.uint32(indices[j])]
                else:
                    end = indptr[row + 1]
                    while k < end:
                        acc += weights[k] * v[np.uint32(indices[k])]
                        k += 1
                best = max(best, acc)
                row += 1
            if terminal[s]:
                best = tv[s]
            else:
                d = best - v[s]
                dmin = min(dmin, d)
                dmax = max(dmax, d)
            v_out[s] = best
        return dmin, dmax

    return sweep


def _parallel(kern: Callable[..., Any]) -> Callable[..., Any]:
    @njit(parallel=True)
    def par(
        indptr, indices, weights, rmask, terminal, tv, v, v_out, n_chunks, lo_o, hi_o
    ):  # pragma: no cover
        n = rmask.shape[0]
        for c in prange(n_chunks):
            lo = n * c // n_chunks
            hi = n * (c + 1) // n_chunks
            a, b = kern(indptr, indices, weights, rmask, terminal, tv, v, v_out, lo, hi)
            lo_o[c] = a
            hi_o[c] = b

    return par


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("S", nargs="?", type=lambda x: int(float(x)), default=1_000_000, help="states (1e6)")
    ap.add_argument("rounds", nargs="?", type=int, default=11, help="interleaved timing rounds (11)")
    args = ap.parse_args(argv)
    if args.S < 1 or args.rounds < 1:
        ap.error(f"S and rounds must be at least 1; got {args.S} and {args.rounds}")
    S, rounds = args.S, args.rounds
    mdp, _ = random_model(S)
    p = prepare(mdp)
    v = np.random.default_rng(1).random(S)
    ref = np.empty(S)
    out = np.empty(S)
    K.sweep_range(*p.hard_args, v, ref, 0, S)
    P, R = action_major(mdp)
    serial, par = K.hard_sweeps(p.scattered, greedy=False)
    variants = {
        "production": serial,
        "no-prefetch": K.sweep_range,
        "fastmath": _variant(True, False),
        "for-rows": _variant(False, True),
        # the production loop at other prefetch distances (its own factory)
        "prefetch8": K._make_sweep_range(8),
        "prefetch128": K._make_sweep_range(128),
    }
    parallel = {"production": par, "no-prefetch": K.bellman_sweep}
    for name, kern in variants.items():
        kern(*p.hard_args, v, out, 0, S)
        # fastmath may reassociate the row sums: equal to rounding, the others bit for bit
        assert (
            np.allclose(out, ref, rtol=1e-13, atol=0) if name == "fastmath" else np.array_equal(out, ref)
        ), name
    print(f"# S = {S:,}; load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    sv = np.random.default_rng(1).random(S)
    for nt in (1, 2):
        numba.set_num_threads(nt)
        cells: dict[str, tuple[int, Callable[[], Any]]] = {
            "scipy": (1, lambda: (R + GAMMA * (P @ sv).reshape(R.shape)).max(axis=0)),
            "gather": (nt, lambda: gather_probe(p, v)),
        }
        for name, kern in variants.items():
            wrap = parallel[name] if name in parallel else _parallel(kern)
            cells[f"{name} serial"] = (nt, lambda kern=kern: kern(*p.hard_args, v, out, 0, S))
            for nc in (2, 16, 256) if name == "no-prefetch" else (256,):
                lo, hi = np.empty(nc), np.empty(nc)
                cells[f"{name} {nc} chunks"] = (
                    nt,
                    lambda wrap=wrap, nc=nc, lo=lo, hi=hi: wrap(*p.hard_args, v, out, nc, lo, hi),
                )
        row = {k: statistics.median(x) * 1e3 for k, x in interleaved(cells, rounds).items()}
        print(f"{nt} thread(s): " + ", ".join(f"{k} {x:.1f} ms" for k, x in row.items()), flush=True)
    print(f"# load average at end {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
