"""Exact value of executed hierarchical policies vs the solver, the flat optimum and Monte Carlo.

For Taxi at several sizes: solve the hierarchy, compute the exact value of call-and-return
execution (``hmdp.execution.evaluate``, the state-by-stack chain), compare it with the
solver's root value, the flat optimum and a Monte Carlo average of ``execute`` episodes;
then drive gymnasium's own Taxi-v4 (deterministic and rainy) with the solver's policy.

    .venv/bin/python benchmarks/execution.py [--sizes 5,10,20] [--episodes 2000]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from hmdp import ExecutionError
from hmdp.domains import taxi
from hmdp.execution import evaluate, execute
from hmdp.solvers import solve_hierarchy, value_iteration

TERMINALS = {5: 4, 10: 4, 20: 8, 30: 8, 50: 16}


def discounted(graph, policy, seed: int, gamma: float) -> float:
    try:
        return execute(graph, policy, rng=seed, max_steps=1000).discounted_return(gamma)
    except ExecutionError as exc:  # a policy that loops: gamma^1000 makes the partial return exact enough
        return exc.episode.discounted_return(gamma)  # type: ignore[attr-defined]


def model_rows(sizes: list[int], slip: float, episodes: int) -> None:
    for n in sizes:
        d = taxi.make(size=n, terminals=TERMINALS.get(n, 4), slip=slip)
        hs = solve_hierarchy(d.graph)
        flat = value_iteration(d.mdp, tol=1e-10).values
        t0 = time.perf_counter()
        ev = evaluate(d.graph, hs.policy)
        t_eval = time.perf_counter() - t0
        reps = episodes if n <= 10 else max(200, episodes // 4)
        t0 = time.perf_counter()
        rets = np.array([discounted(d.graph, hs.policy, s, d.mdp.gamma) for s in range(reps)])
        t_mc = (time.perf_counter() - t0) / reps
        se = rets.std(ddof=1) / np.sqrt(reps)
        start = d.mdp.initial > 0
        print(
            f"N={n:3d} k={TERMINALS.get(n, 4):2d} slip={slip}: S={d.mdp.n_states:7d}  "
            f"exact {ev.value:10.6f}  "
            f"solver {d.mdp.initial @ hs.values:10.6f}  flat {d.mdp.initial @ flat:10.6f}  "
            f"MC({reps}) {rets.mean():9.4f} +- {se:.4f} (z {(rets.mean() - ev.value) / se:+.2f})  "
            f"max|exact - solver| {np.abs(ev.values - hs.values)[start].max():.1e}  "
            f"chain {ev.n_nodes} nodes in {t_eval:.2f} s  MC {t_mc * 1e3:.1f} ms/episode",
            flush=True,
        )


def gymnasium_rows(episodes: int) -> None:
    import gymnasium

    for rainy in (False, True):
        d = taxi.make(size=5, terminals=4, slip=0.2 if rainy else 0.0)
        hs = solve_hierarchy(d.graph)
        flat = value_iteration(d.mdp, tol=1e-11).values
        env = gymnasium.make("Taxi-v4", is_rainy=rainy)
        diff = []
        for seed in range(episodes):
            ep = execute(d.graph, hs.policy, env=env, rng=seed)
            diff.append(ep.discounted_return(d.mdp.gamma) - flat[ep.states[0].index])
        x = np.asarray(diff)
        exact = int(np.sum(np.abs(x) < 1e-9))
        print(
            f"gymnasium Taxi-v4 {'rainy' if rainy else 'deterministic'}: {episodes} episodes, "
            f"mean(return - V*(s0)) {x.mean():+.4f} +- {x.std(ddof=1) / np.sqrt(episodes):.4f}, "
            f"{exact} exactly optimal",
            flush=True,
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="5,10,20")
    ap.add_argument("--slip", type=float, default=0.2)
    ap.add_argument("--episodes", type=int, default=2000)
    args = ap.parse_args()
    model_rows([int(x) for x in args.sizes.split(",")], args.slip, args.episodes)
    gymnasium_rows(min(args.episodes, 2000))


if __name__ == "__main__":
    main()
