"""How an IRL learner's epoch cost changes over a training run (Taxi, CHIRL against DeepMaxEntIRL).

The Figure 5b sweeps (docs/results.md) report each run's mean seconds per epoch. Over the first
10 epochs and over a whole 500-epoch run the ratio between learners differs, because their epochs
change differently as the reward settles. This script shows why: it trains the learners side by
side on one Taxi grid, epochs interleaved (one epoch of each in turn, so machine load hits all
alike), and prints per window of epochs the mean seconds per epoch, the fresh factorizations of
``I - P_pi`` per epoch (all contexts together) and the ratio of each learner's time to CHIRL's.

Before timing, each method trains one untimed epoch on one trajectory (as ``chirl bench`` does),
so that numba's kernel loading is not in epoch 0; epoch 0 still has no warm start.

Usage::

    python benchmarks/epoch_profile.py                        # Taxi 20x20, 500 epochs (~2.5 min)
    python benchmarks/epoch_profile.py --size 10 --epochs 200 --out /tmp/profile.json

It writes ``--out`` (JSON: the settings, the machine, each method's per-epoch seconds and
factorization counts, and the table) and prints the table.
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
from typing import Any

from tqdm.auto import tqdm

import hmdp.solvers._cache as _cache_mod
import hmdp.solvers._common as _common_mod
import hmdp.solvers._soft as _soft_mod
from chirl.baselines import METHODS, make_learner
from chirl.domains import TaxiTask

_FACTOR_USERS = (_common_mod, _soft_mod, _cache_mod)  # modules that call policy_factor by name


class FactorCounter:
    """Counts calls of ``hmdp.solvers._common.policy_factor`` while active (measurement only)."""

    def __init__(self) -> None:
        self.count = 0
        self._orig: Callable[..., Any] = _common_mod.policy_factor

    def __enter__(self) -> FactorCounter:
        orig = self._orig

        def counted(*args: Any, **kwargs: Any) -> Any:
            self.count += 1
            return orig(*args, **kwargs)

        for mod in _FACTOR_USERS:
            mod.policy_factor = counted  # type: ignore[attr-defined]
        return self

    def __exit__(self, *exc: object) -> None:
        for mod in _FACTOR_USERS:
            mod.policy_factor = self._orig  # type: ignore[attr-defined]


def windows_of(bounds: list[int], epochs: int) -> list[tuple[int, int]]:
    """Half-open epoch windows ``[a, b)`` from sorted bounds, clipped to ``epochs``."""
    edges = sorted({0, epochs} | {b for b in bounds if 0 < b < epochs})
    return list(itertools.pairwise(edges))


def profile(
    size: int, methods: list[str], epochs: int, trajectories: int, seed: int
) -> dict[str, dict[str, list[float]]]:
    """Per method: ``seconds`` and ``factorizations`` of each epoch, epochs interleaved."""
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
    out: dict[str, dict[str, list[float]]] = {m: {"seconds": [], "factorizations": []} for m in methods}
    with FactorCounter() as counter:
        for _ in tqdm(range(epochs), desc=f"Taxi {size}x{size} epochs", leave=False):
            for m, learner in learners.items():
                before = counter.count
                t0 = time.perf_counter()
                learner.step()
                out[m]["seconds"].append(time.perf_counter() - t0)
                out[m]["factorizations"].append(float(counter.count - before))
    return out


def table(data: dict[str, dict[str, list[float]]], bounds: list[int], reference: str) -> str:
    """Markdown table: per window, each method's mean s/epoch and factorizations/epoch, ratios."""
    methods = list(data)
    epochs = len(data[methods[0]]["seconds"])
    head = ["epochs"]
    for m in methods:
        head += [f"{m} s/epoch", f"{m} factorizations/epoch"]
    others = [m for m in methods if m != reference]
    head += [f"{m} / {reference}" for m in others]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for a, b in windows_of(bounds, epochs):
        cells = [f"{a}" if b == a + 1 else f"{a} to {b - 1}"]
        mean = {m: statistics.fmean(data[m]["seconds"][a:b]) for m in methods}
        for m in methods:
            cells += [f"{mean[m]:.4f}", f"{statistics.fmean(data[m]['factorizations'][a:b]):.1f}"]
        cells += [f"{mean[m] / mean[reference]:.1f}x" for m in others]
        lines.append("| " + " | ".join(cells) + " |")
    whole = {m: statistics.fmean(data[m]["seconds"]) for m in methods}
    cells = [f"all {epochs}"]
    for m in methods:
        cells += [f"{whole[m]:.4f}", f"{statistics.fmean(data[m]['factorizations']):.1f}"]
    cells += [f"{whole[m] / whole[reference]:.1f}x" for m in others]
    lines.append("| " + " | ".join(cells) + " |")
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
    a = p.parse_args(argv)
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
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    record = {"settings": vars(a), "machine": machine, "table": text, "epochs": data}
    out.write_text(json.dumps(record, indent=1), encoding="utf-8")


if __name__ == "__main__":
    main()
