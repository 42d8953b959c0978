"""CHIRL results on Taxi and GoalNav (issue 4, "Show: Results"), and reward-map pictures.

What it measures (all on this machine, one process, CPU unless ``--device`` says otherwise):

1. Taxi 5x5 and GoalNav with 64 expert trajectories: for each method (CHIRL and the baselines of
   :mod:`chirl.baselines`), the EVD of the learned policy on the flat task (exact), as a fraction
   of the uniform random policy's EVD, and the success rate of 200 episodes from ``mdp.initial``
   executed by call and return (Taxi: 200-step cap). Targets: CHIRL's fraction <= 5%, success >= 99%.
2. Seconds per epoch of CHIRL (abstract leaves) and DeepMaxEntIRL (flat MDP per context) on flat
   Taxi, measured side by side: the same demonstrations, a whole training run each (``--epochs``),
   epochs interleaved (one CHIRL epoch, one DeepMaxEntIRL epoch, ...) so machine load hits both
   alike. Target: CHIRL >= 5x faster at 5x5.
3. PNG pictures of learned reward maps beside the true ones (GoalNav: each destination; Taxi:
   Nav(t) under Get, Get per passenger location, Put per destination).

Usage::

    python benchmarks/chirl_results.py                      # the full run (a few minutes)
    python benchmarks/chirl_results.py --quick              # fewer epochs and methods (smoke run)
    python benchmarks/chirl_results.py --out DIR --img docs/img --sizes 5,10

It writes ``DIR/chirl_results.json`` and ``DIR/chirl_results.md`` (the tables) and prints the
tables. The numbers recorded in ``docs/chirl.md`` come from this script.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from chirl.baselines import METHODS, make_learner
from chirl.tasks import GoalNavTask, IRLTask, TaxiTask

ALL_METHODS = ("chirl", "chirl-noabs", "hirl", "deepirl", "maxent")


def run_method(
    task: IRLTask, method: str, trajectories: int, epochs: int, seed: int, device: str | None
) -> Any:
    """Train one learner exactly as ``chirl train`` does; return (row dict, learner)."""
    kind = METHODS[method][1]
    hp = task.hyperparameters
    trajs = task.expert_trajectories(trajectories, seed)
    demos = task.demonstrations(trajs, kind)
    learner = make_learner(
        method,
        task.problems(kind),
        demos,
        seed=seed,
        lr=hp["lr"],
        l1=hp["l1"],
        l2=hp["l2"],
        eval_every=0,
        device=device,
    )
    t0 = time.perf_counter()
    res = learner.fit(epochs, progress=False)
    train_s = time.perf_counter() - t0
    ev = task.evaluate(learner.rewards(), kind, episodes=200, rng=seed)
    row = {
        "domain": task.name,
        "method": method,
        "seed": seed,
        "trajectories": trajectories,
        "epochs": epochs,
        "evd": ev.evd,
        "evd_random": ev.evd_random,
        "evd_fraction": ev.evd_fraction,
        "success_rate": ev.success_rate,
        "seconds_per_epoch": res.seconds_per_epoch,  # mean: includes first-call (numba, torch) costs
        "median_seconds_per_epoch": float(np.median([h.seconds for h in res.history])),
        "train_seconds": train_s,
        "final_nll": res.final_nll,
    }
    return row, learner


def timing(size: int, trajectories: int, epochs: int, seed: int, device: str | None) -> dict[str, Any]:
    """Seconds per epoch of CHIRL and DeepMaxEntIRL on Taxi ``size`` x ``size``, interleaved."""
    task = TaxiTask(size=size)
    trajs = task.expert_trajectories(trajectories, seed)
    learners = {}
    for m in ("chirl", "deepirl"):
        kind = METHODS[m][1]
        learners[m] = make_learner(
            m, task.problems(kind), task.demonstrations(trajs, kind), seed=seed, eval_every=0, device=device
        )
    for lr in learners.values():  # warm-up: numba dispatch, torch kernels, caches
        for _ in range(3):
            lr.step()
    times: dict[str, list[float]] = {m: [] for m in learners}
    for _ in range(epochs):
        for m, lr in learners.items():
            t0 = time.perf_counter()
            lr.step()
            times[m].append(time.perf_counter() - t0)
    med = {m: statistics.median(t) for m, t in times.items()}
    mean = {m: statistics.fmean(t) for m, t in times.items()}
    leaf = {m: sum(p.n_states * p.n_actions for p in learners[m].problems.values()) for m in learners}
    return {
        "size": size,
        "flat_states": task.mdp.n_states,
        "epochs_timed": epochs,
        "chirl_median_s": med["chirl"],
        "deepirl_median_s": med["deepirl"],
        "chirl_mean_s": mean["chirl"],
        "deepirl_mean_s": mean["deepirl"],
        "speedup_median": med["deepirl"] / med["chirl"],
        "speedup_mean": mean["deepirl"] / mean["chirl"],
        "chirl_state_action_pairs": leaf["chirl"],
        "deepirl_state_action_pairs": leaf["deepirl"],
    }


# ---- pictures ------------------------------------------------------------------------------------
def _norm(x: np.ndarray) -> np.ndarray:
    lo, hi = np.nanmin(x), np.nanmax(x)
    return (x - lo) / (hi - lo) if hi > lo else np.zeros_like(x)


def _grid(values: np.ndarray, cells: np.ndarray, n: int) -> np.ndarray:
    g = np.full((n, n), np.nan)
    g[cells[:, 0], cells[:, 1]] = values
    return g


def _maps(p: Any, learned: np.ndarray) -> list[tuple[str, np.ndarray]]:
    """Return the true and learned rewards and the optimal values under each, on one leaf."""
    from chirl._maxent import state_reward_model
    from hmdp.solvers import value_iteration

    def values(r: np.ndarray) -> np.ndarray:
        return np.asarray(value_iteration(state_reward_model(p.model, r), tol=1e-10, n_threads=1).values)

    true = np.asarray(p.true_reward, dtype=np.float64)
    return [
        ("true reward", true),
        ("learned reward", learned),
        ("V* (true reward)", values(true)),
        ("V (learned reward)", values(learned)),
    ]


def reward_picture(
    columns: list[tuple[str, np.ndarray, Any, np.ndarray]], n: int, title: str, path: Path
) -> None:
    """One column per context ``(label, cells (S, 2), leaf problem, learned reward)``, four rows of maps."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(1.9 * len(columns), 8.0), layout="constrained")
    axes = fig.subplots(4, len(columns), squeeze=False)
    for j, (label, cells, prob, learned) in enumerate(columns):
        for i, (name, vals) in enumerate(_maps(prob, learned)):
            ax = axes[i, j]
            ax.imshow(_norm(_grid(vals, cells, n)), cmap="viridis", vmin=0, vmax=1)
            ax.set_title(f"{label}\n{name}", fontsize=7)
            ax.set_xticks([])
            ax.set_yticks([])
    fig.suptitle(title, fontsize=9)
    fig.savefig(os.fspath(path), format="png", dpi=100)


def goalnav_picture(task: GoalNavTask, learner: Any, path: Path) -> None:
    """Draw true and learned rewards (and the values they induce) on the cells, one column per destination."""
    n = int(task.domain.params["size"])
    learned = learner.rewards()
    cols = []
    for p in task.problems("abstract"):
        cells = np.stack(np.divmod(np.arange(p.n_states), n), axis=1)
        cols.append((p.context.label, cells, p, learned[p.context]))
    reward_picture(
        cols,
        n,
        "GoalNav: true vs learned CHIRL reward, and the optimal values they induce "
        "(each map min-max normalised)",
        path,
    )


def taxi_picture(task: TaxiTask, learner: Any, path: Path) -> None:
    """Draw each Nav(t) context (under Get and under Put): true beside learned, rewards and values."""
    n = int(task.domain.params["size"])
    probs = {p.context.label: p for p in task.problems("abstract")}
    learned = {c.label: r for c, r in learner.rewards().items()}
    cols = []
    for parent in ("Get", "Put"):
        for t in task.domain.landmarks:
            p = probs[f"{parent}/Nav({t})"]
            cells = task.space.decode(p.representatives)[:, :2]
            cols.append((p.context.label, cells, p, learned[p.context.label]))
    reward_picture(
        cols,
        n,
        "Taxi: true vs learned CHIRL reward of the Nav(t) contexts, and the optimal "
        "values they induce (each map min-max normalised)",
        path,
    )


# ---- report ---------------------------------------------------------------------------------------
def _fmt(x: Any, spec: str = ".3g") -> str:
    return "nan" if x is None or (isinstance(x, float) and not np.isfinite(x)) else format(x, spec)


def markdown(results: dict[str, Any]) -> str:
    lines = [f"Machine: {results['machine']}", ""]
    lines += [
        "| domain | method | EVD | random EVD | EVD / random | success | median s / epoch |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in results["accuracy"]:
        lines.append(
            f"| {r['domain']} | {r['method']} | {_fmt(r['evd'])} | {_fmt(r['evd_random'])} | "
            f"{_fmt(100 * r['evd_fraction'], '.2f')}% | {_fmt(100 * r['success_rate'], '.1f')}% | "
            f"{_fmt(r['median_seconds_per_epoch'] * 1e3, '.1f')} ms |"
        )
    lines += [
        "",
        "| Taxi | flat states | CHIRL s/epoch | DeepMaxEntIRL s/epoch | speed-up (median) | (mean) |",
        "|---|---|---|---|---|---|",
    ]
    for t in results["timing"]:
        lines.append(
            f"| {t['size']}x{t['size']} | {t['flat_states']} | {t['chirl_median_s'] * 1e3:.1f} ms | "
            f"{t['deepirl_median_s'] * 1e3:.1f} ms | {t['speedup_median']:.2f}x | {t['speedup_mean']:.2f}x |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--epochs", type=int, default=500, help="training epochs (default 500, the paper's)")
    p.add_argument("--trajectories", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--methods", default=",".join(ALL_METHODS))
    p.add_argument("--domains", default="taxi,goalnav")
    p.add_argument("--sizes", default="5,10", help="Taxi sizes of the timing comparison")
    p.add_argument("--timing-epochs", type=int, default=None, help="epochs timed (default: --epochs)")
    p.add_argument("--out", default="benchmarks/results")
    p.add_argument("--img", default="docs/img", help="where the PNG pictures go ('' to skip)")
    p.add_argument("--device", default=None)
    p.add_argument("--docs", default=None, help="a page whose <!-- chirl-results --> block gets the tables")
    p.add_argument("--quick", action="store_true", help="100 epochs, CHIRL and DeepMaxEntIRL, 5x5 timing")
    a = p.parse_args(argv)
    if a.quick:
        a.epochs, a.methods, a.sizes, a.timing_epochs = 100, "chirl,deepirl", "5", 15
    if a.timing_epochs is None:
        a.timing_epochs = a.epochs
    methods = [m for m in a.methods.split(",") if m]
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    try:
        load = os.getloadavg()
    except OSError:  # pragma: no cover
        load = (float("nan"),) * 3
    machine = (
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, load average "
        f"{load[0]:.2f} at start, python {platform.python_version()}"
    )
    results: dict[str, Any] = {"machine": machine, "command": " ".join(sys.argv)}
    results.update(accuracy=[], timing=[])
    tasks: dict[str, IRLTask] = {}
    for dom in (d for d in a.domains.split(",") if d):
        tasks[dom] = TaxiTask() if dom == "taxi" else GoalNavTask()
        for m in methods:
            row, learner = run_method(tasks[dom], m, a.trajectories, a.epochs, a.seed, a.device)
            results["accuracy"].append(row)
            print(
                f"{dom:8s} {m:12s} evd {row['evd']:.4g} ({100 * row['evd_fraction']:.2f}% of random) "
                f"success {100 * row['success_rate']:.1f}% "
                f"{1e3 * row['median_seconds_per_epoch']:.1f} ms/epoch (median)",
                flush=True,
            )
            if m == "chirl" and a.img:
                img = Path(a.img)
                img.mkdir(parents=True, exist_ok=True)
                task = tasks[dom]
                if isinstance(task, TaxiTask):
                    taxi_picture(task, learner, img / "chirl_taxi_rewards.png")
                elif isinstance(task, GoalNavTask):
                    goalnav_picture(task, learner, img / "chirl_goalnav_rewards.png")
    for size in (int(s) for s in a.sizes.split(",") if s):
        t = timing(size, a.trajectories, a.timing_epochs, a.seed, a.device)
        results["timing"].append(t)
        print(
            f"timing taxi {size}x{size}: CHIRL {1e3 * t['chirl_median_s']:.1f} ms, DeepMaxEntIRL "
            f"{1e3 * t['deepirl_median_s']:.1f} ms per epoch: {t['speedup_median']:.2f}x",
            flush=True,
        )
    try:
        results["machine"] += f"; load average {os.getloadavg()[0]:.2f} at end"
    except OSError:  # pragma: no cover
        pass
    (out / "chirl_results.json").write_text(json.dumps(results, indent=1))
    md = markdown(results)
    (out / "chirl_results.md").write_text(md + "\n")
    if a.docs:
        page = Path(a.docs)
        text = page.read_text()
        start, end = "<!-- chirl-results:start -->", "<!-- chirl-results:end -->"
        if start in text and end in text:
            head, rest = text.split(start, 1)
            _, tail = rest.split(end, 1)
            page.write_text(f"{head}{start}\n{md}\n{end}{tail}")
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
