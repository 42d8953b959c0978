"""Benchmark of the flat solvers: Bellman sweeps, bandwidth, and solves to epsilon.

Random sparse MDPs (S states, 6 actions, 4 successors per pair drawn uniformly with
replacement, Dirichlet-like probabilities, rewards uniform in [0, 1), gamma 0.95), and
Taxi 50x50 with 16 terminals when :mod:`hmdp.domains.taxi` is present. Compared:

- ours: the sweep ``value_iteration`` runs (``hmdp.solvers._kernels.hard_sweeps``: serial
  ``sweep_range`` on 1 thread or below 20,000 states, else ``bellman_sweep``; their prefetching
  ``*_far`` forms on large scattered models) at 1 and 2 numba threads;
- scipy: stacked CSR in action-major layout (rows ``a*S + s``), ``max_a R + gamma P v``;
- QuantEcon ``DiscreteDP`` in its state-action-pair form (``bellman_operator``);
- pymdptoolbox ``ValueIteration`` (sweep time at 1e3; stock construct + solve at 1e3, 1e4);
- probes: streaming memory bandwidth (numpy sum over a 1 GB array; numba ``prange`` sum at
  1 and 2 threads) and a gather-only kernel (``sum_k w[k] v[idx[k]]``, no rows, rewards or
  max, prefetching where the sweep does) that bounds what a sweep over the same arrays can reach.

Sweeps are timed in interleaved rounds (ours, the probe and scipy alternate in each round);
timings are medians over ``--repeats`` rounds, ratios medians of per-round ratios. Usage::

    python benchmarks/solvers.py                       # full: 1e3..1e6, ~7 minutes
    python benchmarks/solvers.py --sizes 1e3,1e4 --quick
"""

from __future__ import annotations

import argparse
import copy
import gc
import json
import os
import platform
import statistics
import sys
import time
import warnings
from collections.abc import Callable
from typing import Any

import numba
import numpy as np
import scipy.sparse as sp
from numba import njit, prange

from hmdp import TabularMDP
from hmdp.solvers import _kernels as K
from hmdp.solvers import policy_iteration, value_iteration
from hmdp.solvers._common import PARALLEL_MIN_STATES, chunked, prepare
from hmdp.solvers._prefetch import AHEAD, prefetch

GAMMA = 0.95
A = 6
SUCC = 4


# ---- probes ------------------------------------------------------------------------------------
@njit(parallel=True, fastmath=True, cache=True)
def _par_sum(x):  # pragma: no cover - jitted (fastmath: a vectorized, bandwidth-bound reduction)
    n_chunks = 64
    part = np.zeros(n_chunks)
    n = x.shape[0]
    for c in prange(n_chunks):
        acc = 0.0
        for i in range(n * c // n_chunks, n * (c + 1) // n_chunks):
            acc += x[i]
        part[c] = acc
    return part.sum()


def _make_gather_probe(ahead: int) -> Any:
    @njit(parallel=True, cache=True)
    def probe(indices, weights, v):  # pragma: no cover - jitted
        """``sum_k w[k] * v[idx[k]]``: a sweep's gathers alone (``ahead`` > 0: prefetched as the sweep)."""
        n_chunks = 64
        part = np.zeros(n_chunks)
        n = indices.shape[0]
        for c in prange(n_chunks):
            acc = 0.0
            for k in range(n * c // n_chunks, n * (c + 1) // n_chunks):
                if ahead > 0 and k + ahead < n:  # a closure constant: compiled away at 0
                    prefetch(v, np.uint32(indices[k + ahead]))
                acc += weights[k] * v[np.uint32(indices[k])]
            part[c] = acc
        return part.sum()

    return probe


_gather_plain = _make_gather_probe(0)
_gather_far = _make_gather_probe(AHEAD)


def gather_probe(prep: Any, v: np.ndarray) -> float:
    """Run the gather probe as the model's sweeps gather (prefetching on large scattered models)."""
    return float((_gather_far if prep.scattered else _gather_plain)(prep.indices, prep.weights, v))


def median_time(fn: Callable[[], Any], repeats: int, warmup: int = 1) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def bandwidth(gb: float, repeats: int) -> dict[str, float]:
    """Streaming read bandwidth in GB/s: numpy sum (1 thread) and numba prange sum (1 and 2 threads)."""
    x = np.ones(int(gb * 1e9 / 8))
    out = {"bytes": float(x.nbytes)}
    out["numpy_1t"] = x.nbytes / median_time(lambda: x.sum(), repeats) / 1e9
    for nt in (1, 2):
        numba.set_num_threads(nt)
        out[f"numba_{nt}t"] = x.nbytes / median_time(lambda: _par_sum(x), repeats) / 1e9
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    return out


# ---- models ------------------------------------------------------------------------------------
def random_model(S: int, seed: int = 0) -> tuple[TabularMDP, float]:
    """Build the random benchmark MDP (through the validating constructor); returns it and the build time."""
    t = time.perf_counter()
    rng = np.random.default_rng(seed)
    rows = S * A
    indices = rng.integers(0, S, size=rows * SUCC, dtype=np.int64).astype(np.int32)
    p = rng.random(rows * SUCC) + 0.01
    p = (p.reshape(rows, SUCC) / p.reshape(rows, SUCC).sum(axis=1, keepdims=True)).reshape(-1)
    indptr = np.arange(0, rows * SUCC + 1, SUCC, dtype=np.int64)
    T = sp.csr_matrix((p, indices, indptr), shape=(rows, S))
    R = rng.random((S, A))
    mdp = TabularMDP(T, R, GAMMA)
    return mdp, time.perf_counter() - t


def action_major(mdp: TabularMDP) -> tuple[sp.csr_matrix, np.ndarray]:
    """Stacked CSR with rows a*S + s (the layout scipy/mdptoolbox users build) and R (A, S)."""
    S, An = mdp.n_states, mdp.n_actions
    order = (np.arange(S)[None, :] * An + np.arange(An)[:, None]).reshape(-1)  # row a*S+s <- s*A+a
    P = sp.csr_matrix(mdp.transitions[order])
    return P, np.ascontiguousarray(mdp.rewards.T)


def sweep_bytes(prep: Any) -> int:
    """Bytes streamed per sweep: weights, indices, indptr and rewards."""
    return int(prep.weights.nbytes + prep.indices.nbytes + prep.indptr.nbytes + prep.rewards.nbytes)


# ---- measurements ------------------------------------------------------------------------------
def interleaved(cells: dict[str, tuple[int, Callable[[], Any]]], rounds: int) -> dict[str, list[float]]:
    """Seconds of each cell ``name -> (numba threads, fn)`` in each of ``rounds`` rounds.

    Every round runs every cell once, in turn (after one warm-up call each), rather than one
    cell's repeats in a row: on a shared VM the memory system's speed drifts by 2x within a
    minute, and a drift then lands on all cells alike. Per-round ratios and medians of the
    times are the numbers to compare.
    """
    for nt, fn in cells.values():
        numba.set_num_threads(nt)
        fn()
    ts: dict[str, list[float]] = {k: [] for k in cells}
    for _ in range(rounds):
        for k, (nt, fn) in cells.items():
            numba.set_num_threads(nt)
            t = time.perf_counter()
            fn()
            ts[k].append(time.perf_counter() - t)
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    return ts


def per_round(top: list[float], bottom: list[float]) -> float:
    """Median over rounds of ``top / bottom`` (two cells' times from :func:`interleaved`)."""
    return statistics.median(t / b for t, b in zip(top, bottom, strict=True))


def time_sweeps(prep: Any, P: sp.csr_matrix, R: np.ndarray, repeats: int) -> dict[str, float]:
    """Medians: our sweep as value_iteration runs it, the gather probe, on 1 and 2 threads; scipy's.

    Ours is serial below PARALLEL_MIN_STATES or on 1 thread, and the prefetching form on large
    scattered models (``prep.scattered``); all five alternate in each round (:func:`interleaved`).
    """
    S = prep.n_states
    v = np.random.default_rng(1).random(S)
    out = np.empty(S)
    serial, par = K.hard_sweeps(prep.scattered, greedy=False)  # the kernels value_iteration picks

    def ours() -> Any:
        return chunked(prep, serial, par, *prep.hard_args, v, out)

    def gather() -> Any:
        return gather_probe(prep, v)

    def stacked() -> Any:
        return (R + GAMMA * (P @ v).reshape(R.shape)).max(axis=0)

    two = 2 if numba.config.NUMBA_NUM_THREADS >= 2 else 1
    cells = {
        "ours_1t": (1, ours),
        "ours_2t": (two, ours),
        "gather_1t": (1, gather),
        "gather_2t": (two, gather),
    }
    cells["scipy"] = (1, stacked)
    ts = interleaved(cells, repeats)
    res = {k: statistics.median(x) for k, x in ts.items()}
    res["scipy_over_ours_1t"] = statistics.median(
        b / a for a, b in zip(ts["ours_1t"], ts["scipy"], strict=True)
    )
    res["scipy_over_ours_2t"] = statistics.median(
        b / a for a, b in zip(ts["ours_2t"], ts["scipy"], strict=True)
    )
    return res


#: sweeps in the per-call comparison (issue 23: ``value_iteration(mdp, max_iter=20)``)
CALL_SWEEPS = 20


def time_per_call(
    mdp: TabularMDP, prep: Any, P: sp.csr_matrix, R: np.ndarray, repeats: int
) -> dict[str, float]:
    """20 sweeps three ways, 2 threads: bare kernel loop, the public ``value_iteration``, scipy.

    ``value_iteration(tol=0, max_iter=20)`` runs exactly 20 Jacobi sweeps and then the greedy
    ``q`` and policy; its model preparation is cached on the model (as in any repeated call), so
    the difference to the bare loop is the per-call work around the sweeps.
    """
    S = prep.n_states
    v0 = np.zeros(S)
    serial, par = K.hard_sweeps(prep.scattered, greedy=False)

    def bare() -> np.ndarray:
        v, out = v0.copy(), np.empty(S)
        for _ in range(CALL_SWEEPS):
            chunked(prep, serial, par, *prep.hard_args, v, out)
            v, out = out, v
        return v

    def public() -> np.ndarray:
        return value_iteration(mdp, tol=0, max_iter=CALL_SWEEPS).values

    def stacked() -> np.ndarray:
        v = v0.copy()
        for _ in range(CALL_SWEEPS):
            v = (R + GAMMA * (P @ v).reshape(R.shape)).max(axis=0)
        return v

    gap = float(np.abs(public() - bare()).max())  # the same 20 iterates (no midpoint shift at tol=0)
    nt = numba.get_num_threads()
    ts = interleaved({"bare": (nt, bare), "vi": (nt, public), "scipy": (nt, stacked)}, repeats)
    return {
        "bare_20": statistics.median(ts["bare"]),
        "vi_20": statistics.median(ts["vi"]),
        "scipy_20": statistics.median(ts["scipy"]),
        "vi_over_bare": per_round(ts["vi"], ts["bare"]),
        "scipy_over_vi": per_round(ts["scipy"], ts["vi"]),
        "vi_vs_bare_maxdiff": gap,
    }


def quantecon_ddp(mdp: TabularMDP) -> Any:
    from quantecon.markov import DiscreteDP

    S, An = mdp.n_states, mdp.n_actions
    s_idx = np.repeat(np.arange(S), An)
    a_idx = np.tile(np.arange(An), S)
    return DiscreteDP(mdp.rewards.reshape(-1), mdp.transitions, GAMMA, s_idx, a_idx)


def time_quantecon(ddp: Any, S: int, repeats: int) -> float:
    v = np.random.default_rng(1).random(S)
    return median_time(lambda: ddp.bellman_operator(v), repeats)


def mdptoolbox_lists(mdp: TabularMDP) -> list[sp.csr_matrix]:
    S, An = mdp.n_states, mdp.n_actions
    T = mdp.transitions
    return [sp.csr_matrix(T[np.arange(S) * An + a]) for a in range(An)]


def pymdptoolbox_solve(mdp: TabularMDP, epsilon: float) -> tuple[float, float, int, Any]:
    """Stock ValueIteration: (construct s, run s, iterations, V)."""
    import mdptoolbox.mdp

    Ps = mdptoolbox_lists(mdp)
    R = mdp.rewards.copy()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t = time.perf_counter()
        vi = mdptoolbox.mdp.ValueIteration(Ps, R, GAMMA, epsilon=epsilon, max_iter=10_000)
        t_build = time.perf_counter() - t
        t = time.perf_counter()
        vi.run()
        t_run = time.perf_counter() - t
    return t_build, t_run, int(vi.iter), np.asarray(vi.V)


def pymdptoolbox_sweep(mdp: TabularMDP, repeats: int) -> float:
    """Time of mdptoolbox's Bellman operator (built without the stock constructor's checks)."""
    import mdptoolbox.mdp

    vi = mdptoolbox.mdp.ValueIteration.__new__(mdptoolbox.mdp.ValueIteration)
    vi.P = mdptoolbox_lists(mdp)
    vi.R = tuple(np.ascontiguousarray(mdp.rewards[:, a]) for a in range(mdp.n_actions))
    vi.S, vi.A, vi.discount = mdp.n_states, mdp.n_actions, GAMMA
    vi.V = np.random.default_rng(1).random(mdp.n_states)
    return median_time(lambda: vi._bellmanOperator(), repeats)


def our_solves(mdp: TabularMDP, eps: float, repeats: int) -> dict[str, Any]:
    """Solve to ||V - V*|| <= eps: Jacobi VI, Gauss-Seidel VI, modified PI (1 and 2 threads).

    Repeated solves reuse the model's cached weight form; ``vi_first_call`` times a first
    solve on a fresh copy (weight form W = gamma T built and validated inside the call).
    """
    out: dict[str, Any] = {}
    fresh = copy.copy(mdp)  # __getstate__ drops the cached weight form
    t = time.perf_counter()
    value_iteration(fresh, tol=eps)
    out["vi_first_call"] = time.perf_counter() - t
    del fresh
    runs = (
        ("vi_jacobi", (1, 2), repeats, lambda nt: value_iteration(mdp, tol=eps, n_threads=nt)),
        (
            "mpi",
            (1, 2),
            repeats,
            lambda nt: policy_iteration(mdp, evaluation="modified", tol=eps, n_threads=nt),
        ),
        # Gauss-Seidel's sup-norm rule needs ~10x the sweeps on this model: timed once
        ("vi_gs", (2,), 1, lambda nt: value_iteration(mdp, tol=eps, method="gauss-seidel", n_threads=nt)),
    )
    for name, thread_counts, reps, fn in runs:
        for nt in thread_counts:
            if name != "vi_gs":
                fn(nt)  # warm-up: a first call loads its kernels (the "1st call" column times that)
            times = []
            for _ in range(max(1, reps)):
                t = time.perf_counter()
                res = fn(nt)
                times.append(time.perf_counter() - t)
            out[f"{name}_{nt}t"] = statistics.median(times)
            out[f"{name}_iter"] = res.iterations
            out[f"{name}_bound"] = float(res.error_bound)
            if name == "mpi":
                out["mpi_eval_sweeps"] = res.evaluation_sweeps
            out[f"{name}_values"] = res.values
    return out


# ---- report --------------------------------------------------------------------------------------
def fmt_t(x: float | None) -> str:
    if x is None or not np.isfinite(x):
        return "-"
    return f"{x * 1e3:.2f} ms" if x < 1 else f"{x:.2f} s"


def table(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    line = "| " + " | ".join(h.ljust(w) for h, w in zip(header, widths, strict=True)) + " |"
    sep = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
    body = ["| " + " | ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) + " |" for r in rows]
    return "\n".join([line, sep, *body])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="1e3,1e4,1e5,1e6", help="comma-separated state counts")
    ap.add_argument(
        "--quick", action="store_true", help="fewer repeats, 256 MB bandwidth probe, no QuantEcon solve"
    )
    ap.add_argument("--repeats", type=int, default=None, help="timing repeats (default 7, quick 3)")
    ap.add_argument("--eps", type=float, default=1e-6, help="solve tolerance ||V - V*||_inf")
    ap.add_argument("--no-qe-solve", action="store_true", help="skip QuantEcon's full value iteration")
    ap.add_argument("--no-taxi", action="store_true", help="skip the Taxi 50x50 row")
    ap.add_argument("--sweeps-only", action="store_true", help="time sweeps and probes only (no solves)")
    ap.add_argument(
        "--per-call",
        action="store_true",
        help="time 20-sweep calls at every size (default: the parallel sizes)",
    )
    ap.add_argument("--json", default=None, help="write raw numbers to this file")
    args = ap.parse_args(argv)
    sizes = [int(float(s)) for s in args.sizes.split(",") if s]
    repeats = args.repeats or (3 if args.quick else 7)
    solve_repeats = 1 if args.quick else 3
    load0 = os.getloadavg()
    print(
        f"# hmdp flat-solver benchmark  ({platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} CPUs, numba {numba.__version__}, numpy {np.__version__})"
    )
    print(f"# command: {' '.join([os.path.basename(sys.executable), *sys.argv])}")
    print(f"# load average at start: {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}")
    raw: dict[str, Any] = {"sizes": {}, "load_start": load0}

    bw = bandwidth(0.25 if args.quick else 1.0, 3 if args.quick else 5)
    raw["bandwidth"] = bw
    print(
        f"\nStreaming read bandwidth ({bw['bytes'] / 1e9:.2f} GB array): numpy sum 1 thread "
        f"{bw['numpy_1t']:.1f} GB/s; numba prange sum 1 thread {bw['numba_1t']:.1f} GB/s, "
        f"2 threads {bw['numba_2t']:.1f} GB/s"
    )
    bw2 = max(bw["numba_2t"], bw["numpy_1t"])

    sweep_rows, solve_rows = [], []
    for S in sizes:
        mdp, t_build = random_model(S)
        prep = prepare(mdp)
        nnz = int(prep.indices.shape[0])
        nbytes = sweep_bytes(prep)
        r: dict[str, Any] = {"S": S, "nnz": nnz, "build_s": t_build, "bytes": nbytes}
        P, R = action_major(mdp)
        r.update(time_sweeps(prep, P, R, repeats))
        if S >= PARALLEL_MIN_STATES or args.per_call:
            numba.set_num_threads(2 if numba.config.NUMBA_NUM_THREADS >= 2 else 1)
            r["per_call"] = time_per_call(mdp, prep, P, R, repeats)
            numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
        del P, R
        ddp = quantecon_ddp(mdp)
        r["quantecon"] = time_quantecon(ddp, S, repeats)
        if S <= 1_000:
            r["mdptoolbox"] = pymdptoolbox_sweep(mdp, repeats)
        sweep_rows.append(r)
        print(
            f"S={S:.0e}: nnz {nnz}, ours {fmt_t(r['ours_1t'])} / {fmt_t(r['ours_2t'])} (1/2 threads), "
            f"scipy {fmt_t(r['scipy'])}, quantecon {fmt_t(r['quantecon'])}",
            flush=True,
        )

        raw["sizes"][str(S)] = {"sweep": r}
        if args.sweeps_only:
            del mdp, prep, ddp
            gc.collect()
            continue
        # solves to eps
        s: dict[str, Any] = {"S": S}
        s.update(our_solves(mdp, args.eps, solve_repeats))
        if not args.no_qe_solve and not (args.quick and S > 100_000):
            t = time.perf_counter()
            qres = ddp.solve(method="value_iteration", epsilon=args.eps, max_iter=10_000)
            s["qe_vi"] = time.perf_counter() - t
            s["qe_vi_iter"] = int(qres.num_iter)
            s["qe_vs_ours"] = float(np.abs(qres.v - s["vi_jacobi_values"]).max())
        if S <= 10_000:
            tb, tr, it, v_mt = pymdptoolbox_solve(mdp, 0.01)
            s["mdptoolbox_build"], s["mdptoolbox_run"], s["mdptoolbox_iter"] = tb, tr, it
            t = time.perf_counter()
            Ps = mdptoolbox_lists(mdp)
            m2 = TabularMDP.from_arrays(Ps, mdp.rewards, GAMMA)
            ours = value_iteration(m2, tol=0.01 * (1 - GAMMA) / (2 * GAMMA))
            s["ours_build_solve"] = time.perf_counter() - t
            s["ours_build_solve_iter"] = ours.iterations
            s["mdptoolbox_vs_ours"] = float(np.abs(v_mt - ours.values).max())
        for k in [k for k in s if k.endswith("_values")]:
            del s[k]
        solve_rows.append(s)
        raw["sizes"][str(S)] = {"sweep": r, "solve": s}
        del mdp, prep, ddp
        gc.collect()

    taxi_row = None
    if not args.no_taxi:
        try:
            from hmdp.domains import taxi
        except ImportError:
            print("\n(Taxi row skipped: hmdp.domains.taxi is not available)")
        else:
            t = time.perf_counter()
            tm = taxi.make(size=50, terminals=16).mdp
            t_build = time.perf_counter() - t
            prep = prepare(tm)
            taxi_row = {
                "S": tm.n_states,
                "nnz": int(prep.indices.shape[0]),
                "build_s": t_build,
                "bytes": sweep_bytes(prep),
            }
            P, R = action_major(tm)
            taxi_row.update(time_sweeps(prep, P, R, repeats))
            if not args.sweeps_only:
                for nt in (1, 2):
                    t = time.perf_counter()
                    res = value_iteration(tm, tol=args.eps, n_threads=nt)
                    taxi_row[f"solve_{nt}t"] = time.perf_counter() - t
                taxi_row["solve_iter"] = res.iterations
                t = time.perf_counter()
                res = value_iteration(tm, tol=args.eps, method="gauss-seidel")
                taxi_row["solve_gs"] = time.perf_counter() - t
                taxi_row["solve_gs_iter"] = res.iterations
            raw["taxi"] = taxi_row

    # ---- tables
    print(
        f"\n## Time per Bellman sweep (interleaved rounds, median of {repeats}; ratios: median per round)\n"
    )
    print(f"(ours 2t: below {PARALLEL_MIN_STATES:,} states the solvers run the serial kernel on any threads)")
    hdr = [
        "S",
        "nnz",
        "ours 1t",
        "ours 2t",
        "scipy (action-major)",
        "QuantEcon",
        "mdptoolbox",
        "scipy/ours 2t",
        "scipy/ours 1t",
        "QE/ours 2t",
        "gather 2t",
        "ceiling scipy/gather",
    ]
    rows = []
    for r in sweep_rows + ([dict(taxi_row, label="Taxi 50x50 k=16")] if taxi_row else []):
        rows.append(
            [
                r.get("label", f"{r['S']:.0e}"),
                f"{r['nnz']:,}",
                fmt_t(r["ours_1t"]),
                fmt_t(r["ours_2t"]),
                fmt_t(r["scipy"]),
                fmt_t(r.get("quantecon")),
                fmt_t(r.get("mdptoolbox")),
                f"{r['scipy_over_ours_2t']:.2f}x",
                f"{r['scipy_over_ours_1t']:.2f}x",
                f"{r['quantecon'] / r['ours_2t']:.1f}x" if "quantecon" in r else "-",
                fmt_t(r["gather_2t"]),
                f"{r['scipy'] / r['gather_2t']:.2f}x",
            ]
        )
    print(table(hdr, rows))

    pc = [r for r in sweep_rows if "per_call" in r]
    if pc:
        print(f"\n## Per-call overhead: {CALL_SWEEPS} sweeps on 2 threads (interleaved rounds, medians)\n")
        hdr = [
            "S",
            f"{CALL_SWEEPS} bare kernel sweeps",
            f"value_iteration(max_iter={CALL_SWEEPS})",
            "public / bare (per round)",
            f"scipy {CALL_SWEEPS} sweeps",
            "scipy / public (per round)",
            "max |diff| public vs bare",
        ]
        rows = []
        for r in pc:
            c = r["per_call"]
            rows.append(
                [
                    f"{r['S']:.0e}",
                    fmt_t(c["bare_20"]),
                    fmt_t(c["vi_20"]),
                    f"{c['vi_over_bare']:.2f}x",
                    fmt_t(c["scipy_20"]),
                    f"{c['scipy_over_vi']:.2f}x",
                    f"{c['vi_vs_bare_maxdiff']:.1e}",
                ]
            )
        print(table(hdr, rows))

    print("\n## Throughput and bandwidth (bytes of weights + indices + indptr + rewards per sweep)\n")
    hdr = ["S", "MB/sweep", "nnz/s 1t", "nnz/s 2t", "GB/s 1t", "GB/s 2t", "% of 2t stream", "% of 1t stream"]
    rows = []
    for r in sweep_rows + ([dict(taxi_row, label="Taxi 50x50 k=16")] if taxi_row else []):
        rows.append(
            [
                r.get("label", f"{r['S']:.0e}"),
                f"{r['bytes'] / 1e6:.0f}",
                f"{r['nnz'] / r['ours_1t'] / 1e6:.0f} M",
                f"{r['nnz'] / r['ours_2t'] / 1e6:.0f} M",
                f"{r['bytes'] / r['ours_1t'] / 1e9:.1f}",
                f"{r['bytes'] / r['ours_2t'] / 1e9:.1f}",
                f"{100 * r['bytes'] / r['ours_2t'] / 1e9 / bw2:.0f}%",
                f"{100 * r['bytes'] / r['ours_1t'] / 1e9 / bw['numba_1t']:.0f}%",
            ]
        )
    print(table(hdr, rows))

    if solve_rows:
        print(f"\n## Solve to ||V-V*|| <= {args.eps:g} (median of {solve_repeats},GS once; iter = sweeps)\n")
        hdr = [
            "S",
            "VI Jacobi 1t",
            "VI Jacobi 2t",
            "iter",
            "1st call 2t",
            "VI GS 2t",
            "iter",
            "MPI 1t",
            "MPI 2t",
            "iter (+eval)",
            "QuantEcon VI",
            "iter",
            "QE / best ours",
            "max |V_QE - V_ours|",
        ]
        rows = []
        for s in solve_rows:
            best = min(s["vi_jacobi_2t"], s["vi_gs_2t"], s["mpi_2t"])
            rows.append(
                [
                    f"{s['S']:.0e}",
                    fmt_t(s["vi_jacobi_1t"]),
                    fmt_t(s["vi_jacobi_2t"]),
                    str(s["vi_jacobi_iter"]),
                    fmt_t(s["vi_first_call"]),
                    fmt_t(s["vi_gs_2t"]),
                    str(s["vi_gs_iter"]),
                    fmt_t(s["mpi_1t"]),
                    fmt_t(s["mpi_2t"]),
                    f"{s['mpi_iter']} (+{s['mpi_eval_sweeps']})",
                    fmt_t(s.get("qe_vi")),
                    str(s.get("qe_vi_iter", "-")),
                    f"{s['qe_vi'] / best:.0f}x" if "qe_vi" in s else "-",
                    f"{s['qe_vs_ours']:.1e}" if "qe_vs_ours" in s else "-",
                ]
            )
        print(table(hdr, rows))
    mt = [s for s in solve_rows if "mdptoolbox_build" in s]
    if mt:
        print("\n## Construct + solve vs stock pymdptoolbox ValueIteration (epsilon 0.01, its span rule)\n")
        hdr = [
            "S",
            "mdptoolbox construct",
            "mdptoolbox run",
            "iter",
            "ours construct + solve",
            "iter",
            "ratio",
        ]
        rows = []
        for s in mt:
            tot = s["mdptoolbox_build"] + s["mdptoolbox_run"]
            rows.append(
                [
                    f"{s['S']:.0e}",
                    fmt_t(s["mdptoolbox_build"]),
                    fmt_t(s["mdptoolbox_run"]),
                    str(s["mdptoolbox_iter"]),
                    fmt_t(s["ours_build_solve"]),
                    str(s["ours_build_solve_iter"]),
                    f"{tot / s['ours_build_solve']:.0f}x",
                ]
            )
        print(table(hdr, rows))
    if taxi_row and "solve_1t" in taxi_row:
        print(
            f"\nTaxi 50x50, 16 terminals: S = {taxi_row['S']:,}, built in {taxi_row['build_s']:.2f} s; "
            f"value_iteration to {args.eps:g}: Jacobi {fmt_t(taxi_row['solve_1t'])} (1 thread), "
            f"{fmt_t(taxi_row['solve_2t'])} (2 threads), {taxi_row['solve_iter']} sweeps; Gauss-Seidel "
            f"(breadth-first order, first call incl. ordering) {fmt_t(taxi_row['solve_gs'])}, "
            f"{taxi_row['solve_gs_iter']} sweeps"
        )
    load1 = os.getloadavg()
    raw["load_end"] = load1
    print(f"\n# load average at end: {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f} (the machine is shared)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(raw, f, indent=1, default=float)
    return 0


if __name__ == "__main__":
    sys.exit(main())
