"""How an IRL learner's epoch cost changes over a training run (Taxi, CHIRL against DeepMaxEntIRL).

The Figure 5b sweeps (docs/results.md) report each run's mean seconds per epoch. Over the first
10 epochs and over a whole 500-epoch run the ratio between learners differs, because their epochs
change differently as the reward settles. This script shows why: it trains the learners side by
side on one Taxi grid, epochs interleaved (one epoch of each in turn, so machine load hits all
alike), and prints per window of epochs the mean seconds per epoch, the seconds of those spent in
the leaf solves (``maxent_step``: soft value iteration and occupancy, all contexts together), the
fresh factorizations of ``I - P_pi`` per epoch, the ratio of each learner's epoch to CHIRL's and
the ratio of its solves to CHIRL's solves. The rest of an epoch is the reward network's forward
and backward pass, the optimizer step and bookkeeping.

Before timing, each method trains one untimed epoch on one trajectory (as ``chirl bench`` does),
so that numba's kernel loading is not in epoch 0; epoch 0 still has no warm start.

Usage::

    python benchmarks/epoch_profile.py                        # Taxi 20x20, 500 epochs (~2.5 min)
    python benchmarks/epoch_profile.py --size 10 --epochs 200 --out /tmp/profile.json

It writes ``--out`` (JSON: the settings, the machine, each method's per-epoch seconds and
factorization counts, and the table) and prints the table. An existing ``--out`` is refused
before anything runs (docs/ quote the stored records); ``--overwrite`` replaces it.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Self

from tqdm.auto import tqdm

import chirl._learner as _learner_mod
import hmdp.solvers._cache as _cache_mod
import hmdp.solvers._common as _common_mod
import hmdp.solvers._soft as _soft_mod
from chirl.baselines import METHODS, make_learner
from chirl.tasks import TaxiTask

_FACTOR_USERS = (_common_mod, _soft_mod, _cache_mod)  # modules that call policy_factor by name


class _Patched:
    """Replaces ``name`` in ``modules`` by ``self.wrap(original)`` while active, then restores it."""

    modules: tuple[Any, ...]
    name: str

    def __init__(self) -> None:
        self._orig: Callable[..., Any] = getattr(self.modules[0], self.name)

    def wrap(self, orig: Callable[..., Any]) -> Callable[..., Any]:
        """Return the stand-in for ``orig`` while active; subclasses record their measure in it."""
        raise NotImplementedError

    def __enter__(self) -> Self:
        wrapped = self.wrap(self._orig)
        for mod in self.modules:
            setattr(mod, self.name, wrapped)
        return self

    def __exit__(self, *exc: object) -> None:
        for mod in self.modules:
            setattr(mod, self.name, self._orig)


class FactorCounter(_Patched):
    """Counts calls of ``hmdp.solvers._common.policy_factor`` while active (measurement only)."""

    modules = _FACTOR_USERS
    name = "policy_factor"

    def __init__(self) -> None:
        super().__init__()
        self.count = 0

    def wrap(self, orig: Callable[..., Any]) -> Callable[..., Any]:
        """``orig``, counting each call."""

        def counted(*args: Any, **kwargs: Any) -> Any:
            self.count += 1
            return orig(*args, **kwargs)

        return counted


class SolveTimer(_Patched):
    """Sums the seconds spent in the learner's ``maxent_step`` calls while active (measurement only)."""

    modules = (_learner_mod,)
    name = "maxent_step"

    def __init__(self) -> None:
        super().__init__()
        self.seconds = 0.0

    def wrap(self, orig: Callable[..., Any]) -> Callable[..., Any]:
        """``orig``, adding each call's wall time to ``seconds``."""

        def timed(*args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return orig(*args, **kwargs)
            finally:
                self.seconds += time.perf_counter() - t0

        return timed


def windows_of(bounds: list[int], epochs: int) -> list[tuple[int, int]]:
    """Half-open epoch windows ``[a, b)`` from sorted bounds, clipped to ``epochs``."""
    edges = sorted({0, epochs} | {b for b in bounds if 0 < b < epochs})
    return list(itertools.pairwise(edges))


def profile(
    size: int, methods: list[str], epochs: int, trajectories: int, seed: int
) -> dict[str, dict[str, list[float]]]:
    """Per method: ``seconds``, ``solve_seconds`` and ``factorizations`` of each epoch, interleaved."""
    task = TaxiTask(size=size)
    hp = task.hyperparameters
    trajs = task.expert_trajectories(trajectories, seed)
    one = task.expert_trajectories(1, seed + 1)
    learners = {}
    for m in methods:
        kind = METHODS[m][1]
        opts = dict(seed=seed, eval_every=0, lr=hp["lr"], l1=hp["l1"], l2=hp["l2"])
        # untimed warm-up on one trajectory: numba kernels and the leaf models' cached forms
        make_learner(m, task.problems(kind), task.demonstrations(one, kind), **opts).step()
        learners[m] = make_learner(m, task.problems(kind), task.demonstrations(trajs, kind), **opts)
    keys = ("seconds", "solve_seconds", "factorizations")
    out: dict[str, dict[str, list[float]]] = {m: {k: [] for k in keys} for m in methods}
    with FactorCounter() as counter, SolveTimer() as solves:
        for _ in tqdm(range(epochs), desc=f"Taxi {size}x{size} epochs", leave=False):
            for m, learner in learners.items():
                before, solve_before = counter.count, solves.seconds
                t0 = time.perf_counter()
                learner.step()
                out[m]["seconds"].append(time.perf_counter() - t0)
                out[m]["solve_seconds"].append(solves.seconds - solve_before)
                out[m]["factorizations"].append(float(counter.count - before))
    return out


def table(data: dict[str, dict[str, list[float]]], bounds: list[int], reference: str) -> str:
    """Markdown table: per window, each method's mean s/epoch, solve s/epoch, factorizations/epoch, ratios.

    ``data[m]`` holds per-epoch lists ``seconds`` and ``factorizations`` and, optionally,
    ``solve_seconds`` (records written before the solve timer existed lack it; their solve
    columns are left out).
    """
    methods = list(data)
    epochs = len(data[methods[0]]["seconds"])
    with_solves = all("solve_seconds" in data[m] for m in methods)
    cols = ["seconds", "solve_seconds", "factorizations"] if with_solves else ["seconds", "factorizations"]
    names = {
        "seconds": "s/epoch",
        "solve_seconds": "solves s/epoch",
        "factorizations": "factorizations/epoch",
    }
    digits = {"seconds": 4, "solve_seconds": 4, "factorizations": 1}
    others = [m for m in methods if m != reference]
    head = ["epochs"] + [f"{m} {names[k]}" for m in methods for k in cols]
    head += [f"{m} / {reference}" for m in others]
    if with_solves:
        head += [f"{m} solves / {reference} solves" for m in others]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]

    def row(label: str, a: int, b: int) -> str:
        mean = {(m, k): statistics.fmean(data[m][k][a:b]) for m in methods for k in cols}
        cells = [label] + [f"{mean[m, k]:.{digits[k]}f}" for m in methods for k in cols]
        cells += [f"{mean[m, 'seconds'] / mean[reference, 'seconds']:.1f}x" for m in others]
        if with_solves:
            cells += [f"{mean[m, 'solve_seconds'] / mean[reference, 'solve_seconds']:.1f}x" for m in others]
        return "| " + " | ".join(cells) + " |"

    for a, b in windows_of(bounds, epochs):
        lines.append(row(f"{a}" if b == a + 1 else f"{a} to {b - 1}", a, b))
    lines.append(row(f"all {epochs}", 0, epochs))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--size", type=int, default=20, help="Taxi grid side (default 20)")
    p.add_argument("--epochs", type=int, default=500, help="training epochs (default 500, the paper's)")
    p.add_argument("--trajectories", type=int, default=16)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--methods", default="chirl,deepirl", help="comma-separated; the first is the reference")
    p.add_argument("--windows", default="0,1,10,50,100,200", help="window bounds (epochs)")
    p.add_argument("--out", default="benchmarks/results/epoch_profile.json")
    p.add_argument(
        "--overwrite", action="store_true", help="replace --out if it exists (docs/ cite the stored records)"
    )
    a = p.parse_args(argv)
    out = Path(a.out)
    # Checked before the run, not after it: a stored record is what docs/results.md quotes, and a
    # collision found only at the end would waste minutes of timing.
    if out.exists() and not a.overwrite:
        p.error(f"--out {out} exists; pass a new path, or --overwrite to replace it")
    methods = [m.strip() for m in a.methods.split(",") if m.strip()]
    unknown = [m for m in methods if m not in METHODS]
    if unknown or not methods:
        p.error(f"unknown methods {unknown}; known: {', '.join(METHODS)}")
    bounds = [int(b) for b in a.windows.split(",")]
    load0 = os.getloadavg()[0]
    data = profile(a.size, methods, a.epochs, a.trajectories, a.seed)
    text = table(data, bounds, methods[0])
    machine = (
        f"Taxi {a.size}x{a.size}, {a.trajectories} trajectories, seed {a.seed}, {a.epochs} epochs "
        f"interleaved; {platform.machine()}, {os.cpu_count()} cores, load average {load0:.2f} at start, "
        f"{os.getloadavg()[0]:.2f} at end"
    )
    print(machine + "\n\n" + text)
    out.parent.mkdir(parents=True, exist_ok=True)
    record = {"settings": vars(a), "machine": machine, "table": text, "epochs": data}
    out.write_text(json.dumps(record, indent=1), encoding="utf-8")


if __name__ == "__main__":
    main()
