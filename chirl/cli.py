"""The ``chirl`` command line.

::

    chirl train {taxi,goalnav,jctnav} --trajectories N --epochs E
                [--method {chirl,hirl,deepirl,maxent,chirl-noabs}] [--seed S] [--json] [--out DIR]
                [--lr LR] [--l1 L1] [--l2 L2] [--episodes 200] [--eval-every K]
                [--size N] [--slip P] [--terminals K] [--map-seed M] [--device DEV] [--no-progress]
    chirl bench DOMAIN --methods ... --trajectories ... --repeats R --out DIR   (see chirl.bench)
    chirl plot DIR [DIR ...] [--out IMGDIR]                                     (see chirl.plots)

``train`` builds the task (:mod:`chirl.domains`), draws ``N`` expert trajectories with seed
``S``, turns them into context-labelled demonstrations on the leaf problems of the method
(:data:`chirl.baselines.METHODS`), trains for ``E`` epochs with the paper's hyper-parameters
for the domain (overridable), plans the learned rewards into a policy and measures it on the
flat task (:meth:`chirl.domains.IRLTask.evaluate`). It prints a short report, or with
``--json`` one JSON object on stdout with at least ``evd``, ``evd_random``, ``success_rate``,
``seconds_per_epoch`` and ``epochs``. ``--out DIR`` writes ``history.csv``, ``history.json``,
``result.json``, the demonstrations (``demonstrations.npz``) and a checkpoint
(``checkpoint/``, :meth:`chirl.CHIRL.save`).

:func:`train` is the same run as a function (used by ``chirl bench`` and the benchmarks).
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import math
import os
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = ["DOMAIN_OPTIONS", "build_parser", "main", "make_task_cached", "train"]

logger = logging.getLogger("chirl.cli")

#: options each domain's task accepts (the rest are refused with a clear message)
DOMAIN_OPTIONS: dict[str, tuple[str, ...]] = {
    "taxi": ("size", "terminals", "slip", "gamma"),
    "goalnav": ("size", "slip", "gamma"),
    "jctnav": ("size", "slip", "gamma", "map_seed"),
}

_TASKS: dict[tuple[str, tuple[tuple[str, Any], ...]], Any] = {}


def make_task_cached(domain: str, **options: Any) -> Any:
    """Build a :class:`chirl.domains.IRLTask`, once per process for the same domain and options."""
    from chirl._errors import CHIRLError
    from chirl.domains import make_task

    known = DOMAIN_OPTIONS.get(domain)
    if known is None:
        raise CHIRLError(f"unknown domain {domain!r}; domains: {', '.join(DOMAIN_OPTIONS)}")
    opts = {k: v for k, v in options.items() if v is not None}
    bad = [k for k in opts if k not in known]
    if bad:
        raise CHIRLError(f"domain {domain!r} has no option {', '.join(bad)}; options: {', '.join(known)}")
    if "map_seed" in opts:
        opts["seed"] = opts.pop("map_seed")
    key = (domain, tuple(sorted(opts.items())))
    task = _TASKS.get(key)
    if task is None:
        task = make_task(domain, **opts)
        _TASKS[key] = task
    return task


def _clean(x: Any) -> Any:
    """JSON-safe: NaN and infinities become None."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    return x


def train(
    domain: str,
    *,
    method: str = "chirl",
    trajectories: int = 64,
    epochs: int = 500,
    seed: int = 0,
    lr: float | None = None,
    l1: float | None = None,
    l2: float | None = None,
    episodes: int = 200,
    eval_every: int = 0,
    out: str | os.PathLike[str] | None = None,
    progress: bool = False,
    device: str | None = None,
    domain_options: Mapping[str, Any] | None = None,
    learner_options: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """One ``chirl train`` run; returns the JSON object the command prints.

    Parameters
    ----------
    domain : {"taxi", "goalnav", "jctnav"}
    method : {"chirl", "chirl-noabs", "hirl", "deepirl", "maxent"}
    trajectories : int
        Number of expert trajectories (episodes from the task's start distribution).
    epochs : int
        Training epochs.
    seed : int
        Seeds the expert trajectories, the network initialisation and the evaluation episodes.
    lr, l1, l2 : float, optional
        Default: the paper's values for the domain (appendix table).
    episodes : int
        Episodes executed for the success rate.
    eval_every : int
        Record the flat-task EVD in the history every ``eval_every`` epochs (0: only at the end).
    out : path, optional
        Directory for history, result, demonstrations and checkpoint.
    progress : bool
        tqdm progress bar on stderr.
    device : str, optional
        Torch device of the reward network (default CUDA when available).
    domain_options : mapping, optional
        Task options (:data:`DOMAIN_OPTIONS`).
    learner_options : mapping, optional
        Further keyword arguments of the learner (``model_options``, ``contexts_per_epoch``, ...).

    Returns
    -------
    dict
        ``evd``, ``evd_random``, ``evd_fraction``, ``evd_normalized``, ``success_rate``,
        ``mean_return``, ``seconds_per_epoch``, ``epochs``, ``final_nll``, the run's settings and sizes.
    """
    from chirl.baselines import METHODS, make_learner

    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; methods: {', '.join(METHODS)}")
    for name, val, lo in (
        ("trajectories", trajectories, 1),
        ("epochs", epochs, 0),
        ("episodes", episodes, 0),
    ):
        if isinstance(val, bool) or not isinstance(val, int) or val < lo:
            raise ValueError(f"{name} must be an int >= {lo}; got {val!r}")
    t_build = time.perf_counter()
    task = make_task_cached(domain, **dict(domain_options or {}))
    kind = METHODS[method][1]
    hp = dict(task.hyperparameters)
    config = {
        "lr": float(hp["lr"] if lr is None else lr),
        "l1": float(hp["l1"] if l1 is None else l1),
        "l2": float(hp["l2"] if l2 is None else l2),
    }
    trajs = task.expert_trajectories(int(trajectories), int(seed))
    demos = task.demonstrations(trajs, kind)
    problems = task.problems(kind)
    build_seconds = time.perf_counter() - t_build

    def history_evd(learner: Any) -> dict[str, float]:
        ev = task.evaluate(learner.rewards(), kind, episodes=0)
        return {"evd": ev.evd, "evd_fraction": ev.evd_fraction}

    learner = make_learner(
        method,
        problems,
        demos,
        seed=int(seed),
        eval_every=int(eval_every),
        evaluate=history_evd if eval_every else None,
        device=device,
        **config,
        **dict(learner_options or {}),
    )
    ckpt = Path(out) / "checkpoint" if out is not None else None
    t0 = time.perf_counter()
    res = learner.fit(
        int(epochs), progress=progress, checkpoint=ckpt, checkpoint_every=max(int(epochs) // 5, 1)
    )
    train_seconds = time.perf_counter() - t0
    t1 = time.perf_counter()
    ev = task.evaluate(learner.rewards(), kind, episodes=int(episodes), rng=int(seed))
    eval_seconds = time.perf_counter() - t1
    result: dict[str, Any] = {
        "domain": domain,
        "method": method,
        "kind": kind,
        "trajectories": int(trajectories),
        "seed": int(seed),
        **ev.as_dict(),
        "episodes": int(episodes),
        "seconds_per_epoch": float(res.seconds_per_epoch) if res.epochs else float("nan"),
        "epochs": int(res.epochs),
        "final_nll": float(learner.history[-1].nll) if learner.history else float("nan"),
        "first_nll": float(learner.history[0].nll) if learner.history else float("nan"),
        "n_pairs": int(demos.n_pairs()),
        "n_segments": len(demos),
        "expert_success": float(trajs.reached.mean()),
        "contexts": task.hierarchy.n_contexts,
        "leaf_states": {p.context.label: int(p.n_states) for p in problems},
        "parameters": int(sum(p.numel() for p in learner.model.parameters())),
        "build_seconds": build_seconds,
        "train_seconds": train_seconds,
        "eval_seconds": eval_seconds,
        **config,
        "domain_options": dict(domain_options or {}),
        "device": str(learner.model_device),
    }
    if out is not None:
        _write_outputs(Path(out), learner, demos, result)
    return _clean(result)


def _write_outputs(out: Path, learner: Any, demos: Any, result: Mapping[str, Any]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for r in learner.history:
        row = {
            "epoch": r.epoch,
            "loss": r.loss,
            "nll": r.nll,
            "penalty": r.penalty,
            "seconds": r.seconds,
            "converged": r.converged,
            "evd": "" if r.evd is None else r.evd,
        }
        row.update({k: v for k, v in r.extra.items()})
        rows.append(row)
    fields: list[str] = []
    for row in rows:
        fields.extend(k for k in row if k not in fields)
    with open(out / "history.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=fields or ["epoch"])
        w.writeheader()
        w.writerows(rows)
    (out / "history.json").write_text(json.dumps(_clean(rows), indent=1))
    (out / "result.json").write_text(json.dumps(_clean(dict(result)), indent=1))
    demos.save(out / "demonstrations.npz")


# ---- parser --------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    """Build the ``chirl`` argument parser (sub-commands ``train`` and, when available, ``bench``)."""
    from chirl.baselines import METHODS

    p = argparse.ArgumentParser(prog="chirl", description="Context-Hierarchy IRL (CHIRL) and its baselines.")
    p.add_argument("-v", "--verbose", action="store_true", help="log progress to stderr")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    t = sub.add_parser("train", help="train one learner on a domain and score it on the flat task")
    t.add_argument("domain", choices=sorted(DOMAIN_OPTIONS), help="the benchmark domain")
    t.add_argument("--trajectories", type=int, default=64, help="expert trajectories (default 64)")
    t.add_argument("--epochs", type=int, default=500, help="training epochs (default 500, the paper's)")
    t.add_argument("--method", choices=list(METHODS), default="chirl", help="learner (default chirl)")
    t.add_argument("--seed", type=int, default=0, help="seed of data, network and evaluation (default 0)")
    t.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    t.add_argument("--out", default=None, help="directory for history CSV/JSON, result and checkpoint")
    t.add_argument("--lr", type=float, default=None, help="Adam learning rate (default: the paper's)")
    t.add_argument("--l1", type=float, default=None, help="l1 weight (default: the paper's)")
    t.add_argument("--l2", type=float, default=None, help="l2 weight (default: the paper's)")
    t.add_argument("--episodes", type=int, default=200, help="episodes for the success rate (default 200)")
    t.add_argument(
        "--eval-every", type=int, default=0, help="record the EVD every K epochs (default: end only)"
    )
    t.add_argument("--size", type=int, default=None, help="grid side (taxi, goalnav: 5; jctnav: 32)")
    t.add_argument("--slip", type=float, default=None, help="move slip probability (domain default)")
    t.add_argument("--terminals", type=int, default=None, help="taxi: number of landmarks (default 4)")
    t.add_argument("--map-seed", type=int, default=None, help="jctnav: seed placing the junction (default 0)")
    t.add_argument("--device", default=None, help="torch device (default CUDA when available, else CPU)")
    t.add_argument("--no-progress", action="store_true", help="no progress bar")
    try:
        from chirl.bench import add_bench_arguments
    except ImportError:  # pragma: no cover - the bench package is optional
        pass
    else:
        b = sub.add_parser("bench", help="sweep learners over data sizes and repeats (chirl.bench)")
        add_bench_arguments(b)
        from chirl.plots import add_plot_arguments

        pl = sub.add_parser("plot", help="the paper's figures from sweep results (chirl.plots)")
        add_plot_arguments(pl)
    return p


def _report(r: Mapping[str, Any]) -> str:
    def f(x: Any, spec: str = ".4g") -> str:
        return "nan" if x is None else format(x, spec)

    lines = [
        f"chirl train {r['domain']} --method {r['method']} --trajectories {r['trajectories']} "
        f"--epochs {r['epochs']} --seed {r['seed']}",
        f"  demonstrations   {r['n_pairs']} pairs in {r['n_segments']} segments, {r['contexts']} contexts",
        f"  seconds/epoch    {f(r['seconds_per_epoch'])}",
        f"  NLL              {f(r['first_nll'])} -> {f(r['final_nll'])}",
        f"  EVD              {f(r['evd'])} (random policy {f(r['evd_random'])}; "
        f"fraction {f(r['evd_fraction'])})",
        f"  success rate     {f(r['success_rate'], '.3f')} over {r['episodes']} episodes",
    ]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``chirl`` console script; returns the exit status."""
    from chirl._errors import CHIRLError

    p = build_parser()
    a = p.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if a.verbose else logging.WARNING, format="%(levelname)s %(message)s"
    )
    if a.command in ("bench", "plot"):
        from chirl.bench import run_bench
        from chirl.plots import run_plot

        try:
            return int(run_bench(a) if a.command == "bench" else run_plot(a))
        except CHIRLError as exc:
            print(f"chirl {a.command}: error: {exc}", file=sys.stderr)
            return 2
    opts = {"size": a.size, "slip": a.slip, "terminals": a.terminals, "map_seed": a.map_seed}
    opts = {k: v for k, v in opts.items() if v is not None}
    try:
        result = train(
            a.domain,
            method=a.method,
            trajectories=a.trajectories,
            epochs=a.epochs,
            seed=a.seed,
            lr=a.lr,
            l1=a.l1,
            l2=a.l2,
            episodes=a.episodes,
            eval_every=a.eval_every,
            out=a.out,
            progress=not a.no_progress and not a.json and sys.stderr.isatty(),
            device=a.device,
            domain_options=opts,
        )
    except (CHIRLError, ValueError) as exc:
        print(f"chirl train: error: {exc}", file=sys.stderr)
        return 2
    if a.json:
        print(json.dumps(result))
    else:
        print(_report(result))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
