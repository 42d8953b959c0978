"""Cost of one EM iteration's E-step against one CHIRL epoch (docs/unlabelled.md, issue 21).

One EM iteration of :meth:`chirl.CHIRL.fit_unlabelled` is one E-step plus the M-step's CHIRL
epochs. This script times, side by side on the same trajectories and the same rewards (a CHIRL
learner after a few labelled epochs, so that the policies are not uniform):

- ``epoch``: one CHIRL epoch (``learner.step()``: a soft value iteration, the occupancy and a
  gradient step per context);
- ``policies``: the E-step's soft value iteration per context (:func:`chirl._infer.soft_log_policies`);
- ``fwd-bwd``: the E-step's forward-backward pass given those policies (:func:`chirl.infer_contexts`
  with the policy tables), also per step of the trajectories;
- ``E-step``: both, the whole of :func:`chirl.infer_contexts` from the learner.

Cases: Taxi 5x5 and 10x10 (MAXQ call stacks, depth 3: Root -> Get/Put -> Nav(t) -> moves),
GoalNav and JctNav (contexts fixed for an episode: depth 1, no returns). A second table times the
forward-backward pass on prefixes of growing length of one Taxi 10x10 episode set, to show its
growth with trajectory length. Each time is the median of ``--repeats`` runs, one thread.

Usage::

    python benchmarks/em.py                       # 16 trajectories per case, 7 repeats (~2 min)
    python benchmarks/em.py --trajectories 8 --repeats 3
    python benchmarks/em.py --trajectories 16 --repeats 5 --json em.json   # the rows as JSON too
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "NUMBA_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from typing import Any  # noqa: E402

import torch  # noqa: E402

from chirl import CHIRL, infer_contexts  # noqa: E402
from chirl._infer import soft_log_policies  # noqa: E402
from chirl.tasks import GoalNavTask, JctNavTask, TaxiTask  # noqa: E402


def median_time(fn: Callable[[], Any], repeats: int) -> float:
    """Return the median wall time of ``fn()`` over ``repeats`` calls (after one untimed call)."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def case(name: str, task: Any, n: int, repeats: int, warm_epochs: int) -> dict[str, Any]:
    """Time one CHIRL epoch and one E-step (and its parts) on ``n`` expert trajectories of ``task``."""
    tr = task.expert_trajectories(n, 0)
    probs = task.problems("abstract")
    learner = CHIRL(probs, task.demonstrations(tr, "abstract"), seed=0)
    for _ in range(warm_epochs):
        learner.step()
    graph = getattr(task, "graph", None)
    first = graph if graph is not None else task.hierarchy
    kw = {"hierarchy": task.hierarchy} if graph is not None else {}
    pol = soft_log_policies(learner.problems, learner.rewards())
    t_epoch = median_time(learner.step, repeats)
    t_pol = median_time(lambda: soft_log_policies(learner.problems, learner.rewards()), repeats)
    t_fb = median_time(lambda: infer_contexts(first, tr, pol, problems=probs, **kw), repeats)
    t_e = median_time(lambda: infer_contexts(first, tr, learner, **kw), repeats)
    post = infer_contexts(first, tr, learner, **kw)
    depth = max(len(z) for z in post.latent) if graph is not None else 1  # frames of the deepest stack
    return {
        "case": name,
        "depth": depth,
        "latent": len(post.latent),
        "n": n,
        "mean_T": tr.n_pairs / n,
        "epoch": t_epoch,
        "policies": t_pol,
        "fb": t_fb,
        "fb_per_step": t_fb / tr.n_pairs,
        "e_step": t_e,
    }


def lengths(task: Any, n: int, repeats: int, warm_epochs: int) -> list[tuple[int, int, float]]:
    """Forward-backward seconds on the first ``T`` steps of the Taxi episodes that long, for growing ``T``.

    Returns (T, episodes at least T long, seconds) per ``T``.
    """
    tr = task.expert_trajectories(n, 0)
    probs = task.problems("abstract")
    learner = CHIRL(probs, task.demonstrations(tr, "abstract"), seed=0)
    for _ in range(warm_epochs):
        learner.step()
    pol = soft_log_policies(learner.problems, learner.rewards())

    def fb(items: list[Any]) -> Any:
        return infer_contexts(task.graph, items, pol, problems=probs, hierarchy=task.hierarchy)

    out = []
    T = 4
    while True:
        items = [(s[: T + 1], a[:T]) for s, a in zip(tr.states, tr.actions, strict=True) if len(a) >= T]
        if not items:
            break
        out.append((T, len(items), median_time(lambda items=items: fb(items), repeats)))
        T *= 2
    return out


def main() -> None:
    """Run the cases and print the two tables."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--trajectories", type=int, default=16)
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--warm-epochs", type=int, default=5, help="labelled epochs before timing")
    p.add_argument("--json", default=None, help="also write the rows, settings and machine as JSON here")
    a = p.parse_args()
    if a.trajectories < 1 or a.repeats < 1 or a.warm_epochs < 0:
        p.error("--trajectories and --repeats must be >= 1 and --warm-epochs >= 0")
    load0 = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    torch.set_num_threads(1)
    tasks = [
        ("taxi 5x5", lambda: TaxiTask(size=5)),
        ("taxi 10x10", lambda: TaxiTask(size=10)),
        ("goalnav", GoalNavTask),
        ("jctnav", JctNavTask),
    ]
    rows = [case(name, make(), a.trajectories, a.repeats, a.warm_epochs) for name, make in tasks]
    print(
        f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cores, 1 thread, "
        f"{a.trajectories} trajectories, median of {a.repeats}"
    )
    print(
        "| case | depth | latent values | mean T | CHIRL epoch (ms) | E-step (ms) | of it: policies (ms) "
        "| forward-backward (ms) | fwd-bwd per step (us) | E-step / epoch |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['case']} | {r['depth']} | {r['latent']} | {r['mean_T']:.1f} | {1e3 * r['epoch']:.1f} "
            f"| {1e3 * r['e_step']:.1f} | {1e3 * r['policies']:.1f} | {1e3 * r['fb']:.1f} "
            f"| {1e6 * r['fb_per_step']:.1f} | {r['e_step'] / r['epoch']:.2f} |"
        )
    print()
    n_long = 4 * a.trajectories
    print(f"forward-backward on the first T steps of those of {n_long} Taxi 10x10 episodes at least T long")
    print("| T | episodes | forward-backward (ms) | per episode (ms) | per step (us) |")
    print("|---:|---:|---:|---:|---:|")
    by_length = lengths(TaxiTask(size=10), n_long, a.repeats, a.warm_epochs)
    for T, k, t in by_length:
        print(f"| {T} | {k} | {1e3 * t:.2f} | {1e3 * t / k:.2f} | {1e6 * t / (T * k):.1f} |")
    if a.json:
        record = {
            "settings": {"trajectories": a.trajectories, "repeats": a.repeats, "warm_epochs": a.warm_epochs},
            "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, 1 thread",
            "load_avg": [load0, os.getloadavg()[0] if hasattr(os, "getloadavg") else None],
            "cases": rows,  # seconds
            "lengths": [{"T": T, "episodes": k, "fb_s": t} for T, k, t in by_length],
        }
        with open(a.json, "w", encoding="utf-8") as fh:
            json.dump(record, fh, indent=1)


if __name__ == "__main__":
    main()
