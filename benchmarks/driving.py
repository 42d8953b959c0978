"""Benchmark of the driving pipeline's batched soft value iteration (chirl.roads._softvi).

One batch of ``--batch`` cost maps (``--size`` x ``--size`` cells, 8 moves, exit value 0 off the grid,
gamma 0.95; rewards ``-exp(0.5 z)`` with ``z`` a smoothed standard normal field, seed 0) is solved
to ``max |V_{k+1} - V_k| < --tol`` (default 1e-6) from ``V = 0`` by

- ``numba``: ``soft_value_iteration(..., backend="numba")`` (one grid per thread; vectorised
  exp/log over rows; each grid stops on its own);
- ``torch baseline``: a straightforward vectorised torch implementation of the same Jacobi recursion,
  written here (zero-padded values, 8 shifted views, ``torch.stack``, ``torch.logsumexp``);
- ``torch (ours)``: ``soft_value_iteration(..., backend="torch")`` (the same recursion into a
  preallocated Q tensor), the path taken on CUDA.

All three return values and the log-policy; the script stops with an error unless every pair agrees
within ``2 gamma / (1 - gamma) tol`` (each is within ``gamma / (1 - gamma) tol`` of the fixed point).
Timed in the same process on the same batch, at 1 and 2 threads (``numba.set_num_threads`` and
``torch.set_num_threads``), as medians of ``--repeats`` calls after a warm-up call. Throughput is
grids solved per second and state-action backups per second (``B H W 8 sweeps / s``). Also timed:
``occupancy`` (numba and torch backends, tol 1e-10) from the ego cell, and a CUDA column when
``torch.cuda.is_available()``.

``OMP_WAIT_POLICY`` is set to ``passive`` unless already set: numba's OpenMP pool and torch's
spin-wait at their barriers, and on a shared 2-core machine torch's 2-thread times then collapse
(10x and worse, measured); passive waiting is the fair setting for both. The load average is
printed; quote medians.

Usage (from the repository root)::

    .venv/bin/python benchmarks/driving.py                 # batch 64, 5 repeats (a few minutes)
    .venv/bin/python benchmarks/driving.py --quick         # batch 16, 3 repeats
    .venv/bin/python benchmarks/driving.py --json out.json
"""

from __future__ import annotations

import os

if __name__ == "__main__":  # not on import (the tests): it would leak into their subprocesses
    os.environ.setdefault("OMP_WAIT_POLICY", "passive")

import argparse
import json
import platform
import statistics
import sys
import time
from collections.abc import Callable
from functools import partial
from typing import Any

import numba
import numpy as np
import torch

from chirl.roads._softvi import MOVES, occupancy, soft_value_iteration

GAMMA = 0.95


def cost_maps(batch: int, size: int, seed: int = 0) -> np.ndarray:
    """Rewards (B, H, W): ``-exp(0.5 z)``, z a 5x5-box-smoothed standard normal field, standardised."""
    rng = np.random.default_rng(seed)
    z = rng.normal(size=(batch, size + 4, size + 4))
    k = np.zeros((batch, size, size))
    for di in range(5):
        for dj in range(5):
            k += z[:, di : di + size, dj : dj + size]
    k = (k - k.mean()) / k.std()
    return -np.exp(0.5 * k)


def torch_baseline(r: torch.Tensor, gamma: float, tol: float, max_iter: int = 10_000) -> tuple[Any, Any, int]:
    """Plain vectorised soft VI: (values, log_policy, sweeps); stops when every grid is below tol."""
    _, H, W = r.shape
    v = torch.zeros_like(r)
    shifts = MOVES.tolist()

    def q_of(v: torch.Tensor) -> torch.Tensor:
        vp = torch.nn.functional.pad(v, (1, 1, 1, 1))  # the exit: value 0
        return torch.stack(
            [r + gamma * vp[:, 1 + dr : 1 + dr + H, 1 + dc : 1 + dc + W] for dr, dc in shifts], 1
        )

    it = 0
    with torch.no_grad():
        while it < max_iter:
            vn = torch.logsumexp(q_of(v), dim=1)
            it += 1
            done = bool(((vn - v).abs().amax(dim=(1, 2)) < tol).all())
            v = vn
            if done:
                break
        q = q_of(v)
        log_policy = q - torch.logsumexp(q, dim=1, keepdim=True)
    return v, log_policy, it


def timed(fn: Callable[[], Any], repeats: int, sync: Callable[[], None] | None = None) -> tuple[float, Any]:
    """Median wall time of ``repeats`` calls after one warm-up call, and the last result."""
    out = fn()
    if sync:
        sync()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        if sync:
            sync()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def fmt_t(x: float | None) -> str:
    if x is None or not np.isfinite(x):
        return "-"
    return f"{x * 1e3:.1f} ms" if x < 1 else f"{x:.2f} s"


def table(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    line = "| " + " | ".join(h.ljust(w) for h, w in zip(header, widths, strict=True)) + " |"
    sep = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
    body = ["| " + " | ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) + " |" for r in rows]
    return "\n".join([line, sep, *body])


def check_agree(name: str, a: Any, b: Any, bound: float) -> float:
    diff = float(np.abs(np.asarray(a) - np.asarray(b)).max())
    if not diff <= bound:
        raise SystemExit(f"{name}: max difference {diff:.3g} exceeds {bound:.3g}")
    return diff


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="batch 16, 3 repeats")
    ap.add_argument("--batch", type=int, default=None, help="grids per batch (default 64, quick 16)")
    ap.add_argument("--size", type=int, default=64, help="grid side (default 64)")
    ap.add_argument("--tol", type=float, default=1e-6, help="stop at max |V_{k+1} - V_k| < tol")
    ap.add_argument("--repeats", type=int, default=None, help="timed calls (default 5, quick 3)")
    ap.add_argument("--threads", default="1,2", help="comma-separated thread counts")
    ap.add_argument("--json", default=None, help="write raw numbers to this file")
    args = ap.parse_args(argv)
    B = args.batch or (16 if args.quick else 64)
    N = args.size
    repeats = args.repeats or (3 if args.quick else 5)
    threads = [int(t) for t in args.threads.split(",") if t]
    tol = args.tol
    bound = 2 * GAMMA / (1 - GAMMA) * tol
    load0 = os.getloadavg()
    print(
        f"# chirl.roads soft VI benchmark  ({platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} CPUs, numba {numba.__version__}, torch {torch.__version__}, "
        f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', '')})"
    )
    print(f"# command: {' '.join([os.path.basename(sys.executable), *sys.argv])}")
    print(f"# load average at start: {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}")
    print(f"# batch {B} grids of {N} x {N} x 8 moves, gamma {GAMMA}, tol {tol:g}, medians of {repeats}")
    r = cost_maps(B, N)
    rt = torch.from_numpy(r)
    start = np.zeros_like(r)
    start[:, min(52, N - 1), N // 2] = 1.0
    raw: dict[str, Any] = {
        "batch": B,
        "size": N,
        "gamma": GAMMA,
        "tol": tol,
        "repeats": repeats,
        "load_start": load0,
    }
    rows = []
    for nt in threads:
        numba.set_num_threads(nt)
        torch.set_num_threads(nt)
        t_nb, sol = timed(lambda: soft_value_iteration(r, GAMMA, tol=tol, backend="numba"), repeats)
        t_base, (v_b, lp_b, it_b) = timed(lambda: torch_baseline(rt, GAMMA, tol), repeats)
        t_ours_t, sol_t = timed(lambda: soft_value_iteration(rt, GAMMA, tol=tol, backend="torch"), repeats)
        d1 = check_agree("numba vs torch baseline (values)", sol.values, v_b.numpy(), bound)
        check_agree("numba vs torch baseline (log-policy)", sol.log_policy, lp_b.numpy(), 2 * bound)
        d2 = check_agree("numba vs torch backend (values)", sol.values, sol_t.values.numpy(), bound)
        t_occ, d_nb = timed(partial(occupancy, sol.log_policy, start, GAMMA, backend="numba"), repeats)
        t_occ_t, d_t = timed(partial(occupancy, sol_t.log_policy, start, GAMMA, backend="torch"), repeats)
        d3 = check_agree("occupancy numba vs torch", d_nb, d_t.numpy(), 1e-4)
        row = {
            "threads": nt,
            "numba_s": t_nb,
            "numba_sweeps": sol.iterations,
            "torch_baseline_s": t_base,
            "torch_baseline_sweeps": it_b,
            "torch_ours_s": t_ours_t,
            "torch_ours_sweeps": sol_t.iterations,
            "occupancy_numba_s": t_occ,
            "occupancy_torch_s": t_occ_t,
            "max_diff_values_baseline": d1,
            "max_diff_values_torch_ours": d2,
            "max_diff_occupancy": d3,
        }
        rows.append(row)
        print(
            f"{nt} thread(s): numba {fmt_t(t_nb)} ({sol.iterations} sweeps), torch baseline {fmt_t(t_base)} "
            f"({it_b}), torch ours {fmt_t(t_ours_t)}; occupancy numba {fmt_t(t_occ)}, torch {fmt_t(t_occ_t)}",
            flush=True,
        )
    raw["cpu"] = rows
    cuda = None
    if torch.cuda.is_available():  # pragma: no cover - needs a GPU
        rc = rt.cuda()
        sync = torch.cuda.synchronize
        t_cb, (_, _, it_cb) = timed(lambda: torch_baseline(rc, GAMMA, tol), repeats, sync)
        t_co, sol_c = timed(lambda: soft_value_iteration(rc, GAMMA, tol=tol), repeats, sync)
        check_agree("CUDA torch vs numba", sol_c.values.cpu().numpy(), sol.values, bound)
        cuda = {
            "device": torch.cuda.get_device_name(),
            "torch_baseline_s": t_cb,
            "torch_baseline_sweeps": it_cb,
            "torch_ours_s": t_co,
            "torch_ours_sweeps": sol_c.iterations,
        }
        raw["cuda"] = cuda
    load1 = os.getloadavg()
    raw["load_end"] = load1

    def gps(t: float) -> str:
        return f"{B / t:.1f}"

    def backups(t: float, sweeps: int) -> str:
        return f"{B * N * N * 8 * sweeps / t / 1e6:.0f} M"

    print(f"\n## Soft VI to tol {tol:g}: {B} grids of {N} x {N} x 8 (medians of {repeats})\n")
    hdr = [
        "threads",
        "numba",
        "torch baseline",
        "torch (ours)",
        "grids/s numba",
        "grids/s baseline",
        "backups/s numba",
        "backups/s baseline",
        "baseline / numba",
        "torch ours / numba",
    ]
    body = []
    for x in rows:
        body.append(
            [
                str(x["threads"]),
                fmt_t(x["numba_s"]),
                fmt_t(x["torch_baseline_s"]),
                fmt_t(x["torch_ours_s"]),
                gps(x["numba_s"]),
                gps(x["torch_baseline_s"]),
                backups(x["numba_s"], x["numba_sweeps"]),
                backups(x["torch_baseline_s"], x["torch_baseline_sweeps"]),
                f"{x['torch_baseline_s'] / x['numba_s']:.1f}x",
                f"{x['torch_ours_s'] / x['numba_s']:.1f}x",
            ]
        )
    if cuda:  # pragma: no cover - needs a GPU
        body.append(
            [
                f"CUDA {cuda['device']}",
                "-",
                fmt_t(cuda["torch_baseline_s"]),
                fmt_t(cuda["torch_ours_s"]),
                "-",
                gps(cuda["torch_baseline_s"]),
                "-",
                backups(cuda["torch_baseline_s"], cuda["torch_baseline_sweeps"]),
                "-",
                "-",
            ]
        )
    print(table(hdr, body))
    print(
        f"\nSweeps: numba {rows[0]['numba_sweeps']} (slowest grid; each grid stops on its own), "
        f"torch baseline {rows[0]['torch_baseline_sweeps']}. Max |V_numba - V_baseline| = "
        f"{max(x['max_diff_values_baseline'] for x in rows):.2g} (bound {bound:.2g})."
    )
    print(f"\n## Occupancy from the ego cell to 1e-10 (medians of {repeats})\n")
    print(
        table(
            ["threads", "numba", "torch (ours)", "torch / numba"],
            [
                [
                    str(x["threads"]),
                    fmt_t(x["occupancy_numba_s"]),
                    fmt_t(x["occupancy_torch_s"]),
                    f"{x['occupancy_torch_s'] / x['occupancy_numba_s']:.1f}x",
                ]
                for x in rows
            ],
        )
    )
    print(f"\n# numba threading layer: {numba.threading_layer()}")
    print(f"# load average at end: {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(raw, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
