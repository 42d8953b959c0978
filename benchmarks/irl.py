"""One MaxEnt IRL iteration on slippery n x n gridworlds: ours beside imitation 1.0.1's tabular MCE IRL.

Usage (from the repository root, with the main ``.venv``)::

    .venv/bin/python benchmarks/irl.py            # n = 5, 10, 20, 40; 1 and 2 threads
    .venv/bin/python benchmarks/irl.py --quick    # n = 5, 10 only
    .venv/bin/python benchmarks/irl.py --json out.json --markdown out.md

One iteration, on both sides, is: the reward net forward (a linear ``torch`` layer on one-hot
state features, float64, the same initial weights), the soft value iteration backward pass,
the occupancy forward pass, ``backward()`` of the reward with the gradient ``mu_R - mu_D`` and
one Adam step. Three variants are measured on the same grid and the same demonstrations:

* ``imitation``: ``MCEIRL._train_step`` (``mce_partition_fh`` + ``mce_occupancy_measures``), finite
  horizon H = 4 n, undiscounted, dense (S, A, S) transitions; run in its own virtual environment
  ``.venv-imitation/`` (imitation pins gymnasium 0.29), created here when missing.
* ``ours-fh``: ``hmdp.solvers.soft_value_iteration(model, rewards=r, horizon=H)`` and the finite-horizon
  occupancy on the sparse weight form, the same horizon, undiscounted: like for like, the same
  numbers as imitation (checked here to 1e-8 on every run).
* ``ours-disc``: our discounted form, gamma = 0.99, infinite horizon: soft value iteration to its
  stopping rule, then ``occupancy(model, pi, nu_D)`` with the demonstrations' signed start vector
  ``nu_D`` and ``mu_D`` the demonstration pair counts (the exact gradient of ``chirl/_maxent.py``).

After the fixed number of iterations (from the same initialisation) each learned reward is scored by
its EVD under the true reward: finite horizon for the two finite-horizon learners, discounted
(gamma 0.99) for ``ours-disc`` (its own criterion). Every timing is a median over the iterations,
as wall time and as process CPU time (``time.process_time``, which leaves out the time spent
waiting for a core on a shared machine). Each side runs in a subprocess with its thread count
fixed through the environment (OMP/OPENBLAS/MKL/NUMBA_NUM_THREADS); imitation's torch gets the
same count, ours runs its reward net on one torch thread (a sparse one-hot product of S entries,
which a second thread only delays). The reward net is the same linear layer on both sides;
imitation feeds it the dense one-hot observation matrix (as ``MCEIRL`` does), ours a sparse one.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from gridworld import (  # the benchmark folder is not a package
    GridWorld,
    dense_transitions,
    evd_discounted,
    evd_finite,
    make_grid,
    sample_demonstrations,
)

logger = logging.getLogger("benchmarks.irl")

ROOT = Path(__file__).resolve().parent.parent
IMITATION_VENV = ROOT / ".venv-imitation"
IMITATION_SIDE = Path(__file__).resolve().parent / "_imitation_side.py"
GAMMA = 0.99
DISC_TOL = 1e-6


# ---- the shared problem ------------------------------------------------------------------------------
def write_problem(
    path: Path, n: int, *, trajectories: int, iterations: int, lr: float, seed: int, full_arrays: bool = False
) -> GridWorld:
    """Build grid n, sample demonstrations and initial weights, and write them all to ``path`` (npz)."""
    grid = make_grid(n, seed=seed)
    states, actions = sample_demonstrations(grid, trajectories, seed=seed + 1)
    rng = np.random.default_rng(seed + 2)
    np.savez(
        path,
        n=n,
        slip=grid.slip,
        horizon=grid.horizon,
        successors=grid.successors,
        probabilities=grid.probabilities,
        reward=grid.reward,
        initial=grid.initial,
        demo_states=states,
        demo_actions=actions,
        init_weight=rng.normal(0.0, 0.01, grid.n_states),
        init_bias=np.zeros(1),
        lr=lr,
        iterations=iterations,
        full_arrays=full_arrays,
    )
    return grid


def load_problem(path: Path) -> tuple[GridWorld, dict[str, np.ndarray]]:
    """Read a problem written by :func:`write_problem`."""
    d = dict(np.load(path))
    grid = GridWorld(
        n=int(d["n"]),
        slip=float(d["slip"]),
        horizon=int(d["horizon"]),
        successors=d["successors"],
        probabilities=d["probabilities"],
        reward=d["reward"],
        initial=d["initial"],
    )
    return grid, d


def thread_env(threads: int) -> dict[str, str]:
    """Return the environment of a side's subprocess, pinned to ``threads`` threads."""
    env = dict(os.environ)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
        env[var] = str(threads)
    return env


# ---- our side ------------------------------------------------------------------------------------------
def weight_form(grid: GridWorld, gamma: float) -> Any:
    """Return the grid as an :class:`hmdp.SMDP`: weights ``gamma * T`` (rows ``s * A + a``), zero rewards.

    gamma = 1 (the finite-horizon, undiscounted setting) has no terminal states, which a
    :class:`hmdp.TabularMDP` refuses at gamma = 1; the weight form takes it as it is.
    """
    import scipy.sparse as sp

    from hmdp import SMDP

    S, A = grid.n_states, grid.n_actions
    rows = np.repeat(np.arange(S * A), 3)
    W = sp.csr_matrix(
        (gamma * grid.probabilities.reshape(-1), (rows, grid.successors.reshape(-1))), shape=(S * A, S)
    )
    return SMDP.from_arrays(W, np.zeros((S, A)))


class OurLearner:
    """Our MaxEnt IRL iteration: torch linear reward, hmdp soft VI and occupancy (finite or discounted)."""

    def __init__(self, grid: GridWorld, data: dict[str, np.ndarray], *, discounted: bool) -> None:
        import torch

        self.grid = grid
        self.discounted = discounted
        self.H = grid.horizon
        S = grid.n_states
        self.model = weight_form(grid, GAMMA if discounted else 1.0)
        states, actions = data["demo_states"], data["demo_actions"]
        N = states.shape[0]
        if discounted:
            # chirl/_maxent.py: mu_D = demo pair counts, nu_D(s) = sum_t [1{s_t = s} - W(s_t, a_t, s)]
            pairs_s = states[:, :-1].reshape(-1)
            pairs_a = actions.reshape(-1)
            self.mu_D = np.bincount(pairs_s, minlength=S) / N
            succ = grid.successors[pairs_s, pairs_a].reshape(-1)
            prob = GAMMA * grid.probabilities[pairs_s, pairs_a].reshape(-1)
            self.start = self.mu_D - np.bincount(succ, weights=prob, minlength=S) / N
        else:
            # imitation's convention: every observed state s_0 .. s_H counts, per trajectory
            self.mu_D = np.bincount(states.reshape(-1), minlength=S) / N
            self.start = grid.initial.copy()
        self.net = torch.nn.Linear(S, 1, dtype=torch.float64)
        with torch.no_grad():
            self.net.weight.copy_(torch.as_tensor(data["init_weight"]).reshape(1, S))
            self.net.bias.copy_(torch.as_tensor(data["init_bias"]).reshape(1))
        self.opt = torch.optim.Adam(self.net.parameters(), lr=float(data["lr"]))
        # one-hot state features, stored sparse (COO): the same linear reward as a dense eye(S)
        # input (imitation's observation matrix), without reading S*S zeros twice per iteration
        self.features = torch.eye(S, dtype=torch.float64).to_sparse()
        self.last: dict[str, np.ndarray] = {}

    def reward(self) -> np.ndarray:
        """Return the current reward, shape (S,)."""
        import torch

        with torch.no_grad():
            return self.forward().numpy().copy()

    def forward(self) -> Any:
        """Compute the reward tensor [S]: ``features @ weight.T + bias``."""
        import torch

        return torch.sparse.mm(self.features, self.net.weight.t()).squeeze(1) + self.net.bias

    def step(self) -> dict[str, float]:
        """One iteration; returns the time of each part in seconds."""
        import torch

        from hmdp.solvers import occupancy, soft_value_iteration

        c0 = time.process_time()
        t0 = time.perf_counter()
        r = self.forward()
        r_np = r.detach().numpy()
        t1 = time.perf_counter()
        if self.discounted:
            soft = soft_value_iteration(self.model, rewards=r_np, tol=DISC_TOL)
        else:
            soft = soft_value_iteration(self.model, rewards=r_np, horizon=self.H)
        t2 = time.perf_counter()
        mu = occupancy(self.model, soft.policy, self.start)  # a (H, S, A) policy: the finite-horizon sum
        t3 = time.perf_counter()
        self.opt.zero_grad()
        r.backward(torch.as_tensor(mu - self.mu_D, dtype=r.dtype))
        self.opt.step()
        t4 = time.perf_counter()
        c4 = time.process_time()
        if not self.last:
            self.last = {
                "r0": r_np.copy(),
                "V0": np.asarray(soft.values[0] if not self.discounted else soft.values).copy(),
                "pi0": np.asarray(soft.policy[0] if not self.discounted else soft.policy).copy(),
                "Dcum": np.asarray(mu).copy(),
                "grad_weight": self.net.weight.grad.detach().numpy().reshape(-1).copy(),  # type: ignore[union-attr]
                "grad_bias": self.net.bias.grad.detach().numpy().reshape(1).copy(),  # type: ignore[union-attr]
                "demo_om": self.mu_D.copy(),
                "sweeps": np.array(soft.iterations),
            }
        return {
            "net": t1 - t0,
            "backward": t2 - t1,
            "forward": t3 - t2,
            "backprop": t4 - t3,
            "total": t4 - t0,
            "cpu": c4 - c0,
        }


def run_ours(data_path: Path, out_path: Path, threads: int, discounted: bool) -> None:
    """Our side in this process (a subprocess of the benchmark): warm up, iterate, write npz.

    ``threads`` is informational: the caller pins numba (and BLAS) through the environment.
    """
    import torch

    # The reward net of ours is a sparse one-hot product (S entries): it gains nothing from a second
    # torch thread and, on a shared machine, waits for it; the planning kernels get the numba threads.
    torch.set_num_threads(1)  # ``threads`` reaches numba through NUMBA_NUM_THREADS (the caller's env)
    grid, data = load_problem(data_path)
    OurLearner(grid, data, discounted=discounted).step()  # warm-up: numba cache load, torch init
    learner = OurLearner(grid, data, discounted=discounted)
    parts: dict[str, list[float]] = {}
    for _ in range(int(data["iterations"])):
        for k, v in learner.step().items():
            parts.setdefault(k, []).append(v)
    out = {f"times_{k}": np.array(v) for k, v in parts.items()}
    out.update(learner.last)
    out["learned_reward"] = learner.reward()
    np.savez(out_path, **out)  # type: ignore[arg-type]  # numpy's stub wants positional arrays


# ---- imitation's side ---------------------------------------------------------------------------------
def ensure_imitation_venv(venv: Path = IMITATION_VENV) -> Path:
    """Create ``.venv-imitation`` with torch 2.13.0 (CPU, first) and imitation 1.0.1 when missing."""
    python = venv / "bin" / "python"
    probe = [str(python), "-c", "import imitation.algorithms.mce_irl, seals.base_envs"]
    if python.exists() and subprocess.run(probe, capture_output=True).returncode == 0:
        return python
    logger.warning("creating %s (torch==2.13.0 first, then imitation==1.0.1; a few minutes)", venv)
    base = getattr(sys, "_base_executable", None) or sys.executable
    subprocess.run([base, "-m", "venv", str(venv)], check=True)
    pip = [str(python), "-m", "pip", "install", "-q"]
    subprocess.run([*pip, "torch==2.13.0"], check=True)  # the CPU wheel; a looser pin fetches CUDA
    subprocess.run([*pip, "imitation==1.0.1"], check=True)
    subprocess.run(probe, check=True)
    return python


def run_side(cmd: list[str], threads: int) -> None:
    """Run one side's subprocess with its thread count; raise with its output if it fails."""
    proc = subprocess.run(cmd, env=thread_env(threads), capture_output=True, text=True, cwd=ROOT)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")


def write_fixture(path: Path, *, n: int = 3, trajectories: int = 8, iterations: int = 3) -> None:
    """Run imitation's side on a tiny grid and write its inputs and outputs as JSON (the test fixture)."""
    python_imit = ensure_imitation_venv()
    with tempfile.TemporaryDirectory(prefix="irl-fixture-") as tmp:
        data = Path(tmp) / "grid.npz"
        out = Path(tmp) / "imitation.npz"
        write_problem(data, n, trajectories=trajectories, iterations=iterations, lr=0.05, seed=0)
        cmd = [str(python_imit), str(IMITATION_SIDE), "--data", str(data), "--out", str(out), "--full-arrays"]
        run_side(cmd, 1)
        inputs = dict(np.load(data))
        result = dict(np.load(out))
    keep_in = (
        "n",
        "slip",
        "horizon",
        "reward",
        "initial",
        "demo_states",
        "demo_actions",
        "init_weight",
        "init_bias",
        "lr",
        "iterations",
    )
    keep_out = ("V", "pi", "D", "Dcum", "demo_om", "grad_weight", "grad_bias", "learned_reward")
    fixture = {
        "about": "imitation 1.0.1 MCE IRL on a 3 x 3 slippery grid; from benchmarks/irl.py --write-fixture",
        "versions": json.loads(str(result["versions"])),
        "inputs": {k: inputs[k].tolist() for k in keep_in},
        "imitation": {k: result[k].tolist() for k in keep_out},
    }
    path.write_text(json.dumps(fixture, separators=(",", ":")) + "\n")


# ---- the benchmark ---------------------------------------------------------------------------------
def median_ms(x: np.ndarray) -> float:
    """Median of seconds, in milliseconds."""
    return float(np.median(x) * 1e3)


def cross_check(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> float:
    """Largest absolute difference over the first iteration's V_0, pi_0, Dcum, mu_D and gradient."""
    return max(float(np.max(np.abs(a[k] - b[k]))) for k in ("V0", "pi0", "Dcum", "demo_om", "grad_weight"))


def load_load() -> str:
    """Describe the load averages and the number of CPUs, for the record."""
    la = os.getloadavg()
    return f"load average {la[0]:.2f} {la[1]:.2f} {la[2]:.2f} on {os.cpu_count()} CPUs"


def benchmark(args: argparse.Namespace) -> list[dict[str, Any]]:
    """Run every size and thread count; return one row per (n, threads)."""
    python_imit = None if args.no_imitation else ensure_imitation_venv()
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="irl-bench-") as tmp:
        for n in args.sizes:
            data = Path(tmp) / f"grid{n}.npz"
            grid = write_problem(
                data,
                n,
                trajectories=args.trajectories,
                iterations=args.iterations,
                lr=args.lr,
                seed=args.seed,
            )
            T = dense_transitions(grid)
            S, H = grid.n_states, grid.horizon
            init_reward = np.load(data)["init_weight"]
            evd_init = evd_finite(T, grid.reward, init_reward, H, grid.initial)
            for threads in args.threads:
                load_before, load1_before = load_load(), os.getloadavg()[0]
                res: dict[str, dict[str, np.ndarray]] = {}
                for side in ("ours-fh", "ours-disc", "imitation"):
                    out = Path(tmp) / f"{side}-{n}-{threads}.npz"
                    if side == "imitation":
                        if python_imit is None:
                            continue
                        cmd = [str(python_imit), str(IMITATION_SIDE), "--data", str(data), "--out", str(out)]
                        cmd += ["--threads", str(threads)]
                    else:
                        cmd = [
                            sys.executable,
                            str(Path(__file__).resolve()),
                            "--worker",
                            side,
                            "--data",
                            str(data),
                            "--out",
                            str(out),
                        ]
                        cmd += ["--worker-threads", str(threads)]
                    logger.info("n=%d threads=%d: %s", n, threads, side)
                    run_side(cmd, threads)
                    res[side] = dict(np.load(out))
                row: dict[str, Any] = {
                    "n": n,
                    "S": S,
                    "H": H,
                    "threads": threads,
                    "iterations": args.iterations,
                    "trajectories": args.trajectories,
                    "evd_init": evd_init,
                    "load_before": load_before,
                    "load_after": load_load(),
                    "load1_before": load1_before,
                    "load1_after": os.getloadavg()[0],
                }
                fh, disc = res["ours-fh"], res["ours-disc"]
                row["ours_fh_ms"] = median_ms(fh["times_total"])
                row["ours_fh_cpu_ms"] = median_ms(fh["times_cpu"])
                row["ours_disc_cpu_ms"] = median_ms(disc["times_cpu"])
                row["ours_fh_backward_ms"] = median_ms(fh["times_backward"])
                row["ours_fh_forward_ms"] = median_ms(fh["times_forward"])
                row["ours_fh_net_ms"] = median_ms(fh["times_net"] + fh["times_backprop"])
                row["ours_fh_evd"] = evd_finite(T, grid.reward, fh["learned_reward"], H, grid.initial)
                row["ours_disc_ms"] = median_ms(disc["times_total"])
                row["ours_disc_backward_ms"] = median_ms(disc["times_backward"])
                row["ours_disc_forward_ms"] = median_ms(disc["times_forward"])
                row["ours_disc_sweeps"] = int(disc["sweeps"])
                row["ours_disc_evd"] = evd_discounted(
                    T, grid.reward, disc["learned_reward"], GAMMA, grid.initial
                )
                row["ours_disc_evd_init"] = evd_discounted(T, grid.reward, init_reward, GAMMA, grid.initial)
                if "imitation" in res:
                    im = res["imitation"]
                    row["imitation_ms"] = median_ms(im["times_iteration"])
                    row["imitation_cpu_ms"] = median_ms(im["cpu_iteration"])
                    row["speedup_fh_cpu"] = row["imitation_cpu_ms"] / row["ours_fh_cpu_ms"]
                    row["imitation_backward_ms"] = median_ms(im["times_backward"])
                    row["imitation_forward_ms"] = median_ms(im["times_forward"])
                    row["imitation_evd"] = evd_finite(T, grid.reward, im["learned_reward"], H, grid.initial)
                    row["speedup_fh"] = row["imitation_ms"] / row["ours_fh_ms"]
                    row["speedup_disc"] = row["imitation_ms"] / row["ours_disc_ms"]
                    row["max_abs_diff_first_iteration"] = cross_check(fh, im)
                    row["max_abs_diff_learned_reward"] = float(
                        np.max(np.abs(fh["learned_reward"] - im["learned_reward"]))
                    )
                    row["versions"] = json.loads(str(im["versions"]))
                rows.append(row)
                logger.info("%s", json.dumps(row))
    return rows


HEADER = (
    "| n | S | H | threads | imitation ms | ours-fh ms | speed-up | ours-disc ms (sweeps) | speed-up "
    "| CPU ms: imitation / ours-fh (speed-up) | EVD imitation | EVD ours-fh | EVD ours-disc | max diff |\n"
    "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|---:|---:|---:|"
)
PARTS_HEADER = (
    "| n | threads | imitation backward / forward ms | ours-fh backward / forward / net ms "
    "| ours-disc backward / forward ms | load before / after |\n"
    "|---:|---:|---|---|---|---|"
)


def _cell(r: dict[str, Any], key: str, fmt: str) -> str:
    return format(r[key], fmt) if key in r else "-"


def format_row(r: dict[str, Any]) -> str:
    """One row of the main table (medians per iteration)."""

    def c(key: str, fmt: str) -> str:
        return _cell(r, key, fmt)

    cells = [
        str(r["n"]),
        str(r["S"]),
        str(r["H"]),
        str(r["threads"]),
        c("imitation_ms", ".1f"),
        c("ours_fh_ms", ".2f"),
        c("speedup_fh", ".0f") + "x",
        f"{r['ours_disc_ms']:.2f} ({r['ours_disc_sweeps']})",
        c("speedup_disc", ".0f") + "x",
        f"{c('imitation_cpu_ms', '.1f')} / {c('ours_fh_cpu_ms', '.2f')} ({c('speedup_fh_cpu', '.0f')}x)",
        c("imitation_evd", ".4f"),
        c("ours_fh_evd", ".4f"),
        c("ours_disc_evd", ".4f"),
        c("max_abs_diff_first_iteration", ".1e"),
    ]
    return "| " + " | ".join(cells) + " |"


def format_parts(r: dict[str, Any]) -> str:
    """One row of the breakdown table."""

    def c(key: str, fmt: str) -> str:
        return _cell(r, key, fmt)

    cells = [
        str(r["n"]),
        str(r["threads"]),
        f"{c('imitation_backward_ms', '.1f')} / {c('imitation_forward_ms', '.1f')}",
        " / ".join(c(k, ".2f") for k in ("ours_fh_backward_ms", "ours_fh_forward_ms", "ours_fh_net_ms")),
        f"{c('ours_disc_backward_ms', '.2f')} / {c('ours_disc_forward_ms', '.2f')}",
        f"{r['load1_before']:.1f} / {r['load1_after']:.1f}",
    ]
    return "| " + " | ".join(cells) + " |"


def tables(rows: list[dict[str, Any]]) -> str:
    """Both markdown tables."""
    main_t = HEADER + "\n" + "\n".join(format_row(r) for r in rows)
    parts_t = PARTS_HEADER + "\n" + "\n".join(format_parts(r) for r in rows)
    return main_t + "\n\n" + parts_t + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description="One MaxEnt IRL iteration: ours vs imitation 1.0.1's MCE IRL."
    )
    parser.add_argument("--quick", action="store_true", help="n = 5, 10 only")
    parser.add_argument("--sizes", type=lambda s: [int(x) for x in s.split(",")], default=None)
    parser.add_argument("--threads", type=lambda s: [int(x) for x in s.split(",")], default=[1, 2])
    parser.add_argument("--iterations", type=int, default=20, help="iterations per run (timed, then EVD)")
    parser.add_argument("--trajectories", type=int, default=64)
    parser.add_argument("--lr", type=float, default=0.05)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-imitation", action="store_true", help="ours only (no .venv-imitation)")
    parser.add_argument("--json", type=Path, default=None, help="write the rows as JSON here")
    parser.add_argument("--markdown", type=Path, default=None, help="write the table as markdown here")
    parser.add_argument(
        "--write-fixture", type=Path, default=None, help="write the test fixture JSON and stop"
    )
    parser.add_argument("--worker", choices=["ours-fh", "ours-disc"], help=argparse.SUPPRESS)
    parser.add_argument("--worker-threads", type=int, default=1, help=argparse.SUPPRESS)
    parser.add_argument("--data", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", stream=sys.stderr)
    if args.worker:
        run_ours(args.data, args.out, args.worker_threads, discounted=args.worker == "ours-disc")
        return 0
    if args.write_fixture:
        write_fixture(args.write_fixture)
        return 0
    if args.sizes is None:
        args.sizes = [5, 10] if args.quick else [5, 10, 20, 40]
    print(f"# MaxEnt IRL iteration, {platform.processor() or platform.machine()}, {load_load()}")
    rows = benchmark(args)
    print(tables(rows), flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))
    if args.markdown:
        args.markdown.write_text(tables(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
