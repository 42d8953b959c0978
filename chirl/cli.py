"""The ``chirl`` command line.

::

    chirl train {taxi,goalnav,jctnav} --trajectories N --epochs E
                [--method {chirl,chirl-noabs,hirl,deepirl,maxent,random,constant-flat,constant-hierarchical}]
                [--seed S] [--json] [--out DIR]
                [--lr LR] [--l1 L1] [--l2 L2] [--episodes 200] [--heldout H] [--eval-every K]
                [--contexts-per-epoch K] [--unlabelled [--labelled K] [--em-iterations N]]
                [--size N] [--slip P] [--terminals K] [--rules R] [--map-seed M] [--device DEV]
                [--no-progress]
    chirl bench DOMAIN --methods ... --trajectories ... --repeats R --out DIR   (see chirl.bench)
    chirl tune DOMAIN --method M --grid lr=1e-3,1e-2 [--grid l1=...] --out DIR   (see chirl.bench)
    chirl plot DIR [DIR ...] [--out IMGDIR]                                     (see chirl.plots)
    chirl roads {generate,import,train,bench,table,figure} ...                  (see chirl.roads)

``train`` builds the task (:mod:`chirl.tasks`), draws ``N`` expert trajectories with seed
``S``, turns them into context-labelled demonstrations on the leaf problems of the method
(:data:`chirl.training.METHODS`: the learners and the null rows ``random``, ``constant-flat``,
``constant-hierarchical``), trains for ``E >= 1`` epochs (as ``chirl bench`` and ``chirl tune``;
the null rows train none) with the paper's hyper-parameters for the domain (overridable; ``--lr``
must be > 0, ``--l1`` and ``--l2`` >= 0, for every method), plans the learned rewards into a
policy and measures it on the task (:meth:`chirl.tasks.IRLTask.evaluate`). It prints a short
report, or with ``--json`` one JSON object on stdout with at least ``evd``, ``evd_random``,
``success_rate``, ``seconds_per_epoch`` and ``epochs``. ``--out DIR`` writes ``history.csv``,
``history.json``, ``result.json``, the demonstrations (``demonstrations.npz``) and a checkpoint
(``checkpoint/``, :meth:`chirl.CHIRL.save`).

``--unlabelled`` hides the context labels from the learner and learns by EM
(:meth:`chirl.CHIRL.fit_unlabelled`; CHIRL only, the methods ``chirl-em`` and ``chirl-em-semi``,
docs/unlabelled.md): ``--labelled K`` uses the labels of the first ``K`` trajectories,
``--em-iterations N`` sets the M-steps over which ``--epochs`` are split. The JSON adds
``label_accuracy`` (per step, against the hidden labels) and ``em_loglik`` (per E-step).

:func:`chirl.training.train` is the same run as a function (used by ``chirl bench`` and the benchmarks).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Mapping, Sequence
from typing import Any

from chirl.training import DOMAIN_OPTIONS, METHODS, train

__all__ = ["build_parser", "main"]

logger = logging.getLogger("chirl.cli")


# ---- parser --------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    """Build the ``chirl`` argument parser (sub-commands ``train`` and, when available, ``bench``)."""
    p = argparse.ArgumentParser(prog="chirl", description="Context-Hierarchy IRL (CHIRL) and its baselines.")
    p.add_argument("-v", "--verbose", action="store_true", help="log progress to stderr")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    t = sub.add_parser("train", help="train one learner on a domain and score it on the flat task")
    t.add_argument("domain", choices=sorted(DOMAIN_OPTIONS), help="the benchmark domain")
    t.add_argument("--trajectories", type=int, default=64, help="expert trajectories (default 64)")
    t.add_argument(
        "--epochs",
        type=int,
        default=500,
        help="training epochs, >= 1 as for bench (default 500, the paper's)",
    )
    t.add_argument("--method", choices=list(METHODS), default="chirl", help="learner (default chirl)")
    t.add_argument("--seed", type=int, default=0, help="seed of data, network and evaluation (default 0)")
    t.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    t.add_argument("--out", default=None, help="directory for history CSV/JSON, result and checkpoint")
    t.add_argument("--lr", type=float, default=None, help="Adam learning rate (default: the paper's)")
    t.add_argument("--l1", type=float, default=None, help="l1 weight (default: the paper's)")
    t.add_argument("--l2", type=float, default=None, help="l2 weight (default: the paper's)")
    t.add_argument("--episodes", type=int, default=200, help="episodes for the success rate (default 200)")
    t.add_argument(
        "--heldout", type=int, default=0, help="held-out trajectories scored as heldout_nll (default 0: none)"
    )
    t.add_argument(
        "--contexts-per-epoch",
        type=int,
        default=None,
        help="contexts sampled per epoch (Algorithm 1 samples 1; default: every context every epoch)",
    )
    t.add_argument(
        "--eval-every", type=int, default=0, help="record the EVD every K epochs (default: end only)"
    )
    t.add_argument(
        "--unlabelled",
        action="store_true",
        help="learn without the context labels, by EM (CHIRL only; docs/unlabelled.md)",
    )
    t.add_argument(
        "--labelled",
        type=int,
        default=None,
        help="with --unlabelled: use the labels of the first K trajectories",
    )
    t.add_argument(
        "--em-iterations",
        type=int,
        default=None,
        help="with --unlabelled: EM iterations (M-steps) over which --epochs are split (default 10)",
    )
    t.add_argument("--size", type=int, default=None, help="grid side (taxi, goalnav: 5; jctnav: 32)")
    t.add_argument("--slip", type=float, default=None, help="move slip probability (domain default)")
    t.add_argument("--terminals", type=int, default=None, help="taxi: number of landmarks (default 4)")
    t.add_argument("--map-seed", type=int, default=None, help="jctnav: seed placing the junction (default 0)")
    t.add_argument(
        "--rules",
        choices=("dietterich", "gymnasium"),
        default=None,
        help="taxi: reward rules (default dietterich, the paper's)",
    )
    t.add_argument("--device", default=None, help="torch device (default CUDA when available, else CPU)")
    t.add_argument("--no-progress", action="store_true", help="no progress bar")
    try:
        from chirl.bench import add_bench_arguments
    except ImportError:  # pragma: no cover - the bench package is optional
        pass
    else:
        b = sub.add_parser("bench", help="sweep learners over data sizes and repeats (chirl.bench)")
        add_bench_arguments(b)
        from chirl.bench import add_tune_arguments

        tu = sub.add_parser(
            "tune", help="grid-search hyper-parameters on held-out demonstration NLL (chirl.bench)"
        )
        add_tune_arguments(tu)
        from chirl.plots import add_plot_arguments

        pl = sub.add_parser("plot", help="the paper's figures from sweep results (chirl.plots)")
        add_plot_arguments(pl)
    from chirl.roads._cli import add_roads_arguments

    ro = sub.add_parser("roads", help="the driving section: cost maps from top-down images (chirl.roads)")
    add_roads_arguments(ro)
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
    if "label_accuracy" in r:
        lines.append(
            f"  label accuracy   {f(r['label_accuracy'], '.4f')} ({r['labelled']} labelled trajectories, "
            f"{r['em_iterations']} EM iterations)"
        )
    return "\n".join(lines)


#: seconds of numba compilation after which a run says it was compiling (as ``hmdp solve``)
_COMPILE_NOTE_S = 2.0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``chirl`` console script; returns the exit status."""
    from chirl._errors import CHIRLError

    p = build_parser()
    a = p.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if a.verbose else logging.WARNING, format="%(levelname)s %(message)s"
    )
    if a.command == "roads":
        from chirl.roads._cli import run_roads

        return run_roads(a)
    if a.command in ("bench", "tune", "plot"):
        from chirl.bench import run_bench, run_tune
        from chirl.plots import run_plot

        run = {"bench": run_bench, "tune": run_tune, "plot": run_plot}[a.command]
        try:
            return int(run(a))
        except CHIRLError as exc:
            print(f"chirl {a.command}: error: {exc}", file=sys.stderr)
            return 2
    if a.epochs < 1:  # as chirl bench and chirl tune: a run that trains nothing is a null row
        print(
            f"chirl train: error: --epochs must be >= 1; got {a.epochs} (the methods that train "
            "nothing are the null rows: --method random, constant-flat, constant-hierarchical)",
            file=sys.stderr,
        )
        return 2
    opts = {
        "size": a.size,
        "slip": a.slip,
        "terminals": a.terminals,
        "map_seed": a.map_seed,
        "rules": a.rules,
    }
    opts = {k: v for k, v in opts.items() if v is not None}
    from hmdp._jit import COMPILE_NOTE, CompileClock

    clock = CompileClock()
    try:
        with clock:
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
                heldout=a.heldout,
                eval_every=a.eval_every,
                out=a.out,
                progress=not a.no_progress and not a.json and sys.stderr.isatty(),
                device=a.device,
                domain_options=opts,
                learner_options=(
                    {} if a.contexts_per_epoch is None else {"contexts_per_epoch": a.contexts_per_epoch}
                ),
                unlabelled=a.unlabelled,
                labelled=a.labelled,
                em_iterations=a.em_iterations,
            )
    except (CHIRLError, ValueError, TypeError) as exc:
        print(f"chirl train: error: {exc}", file=sys.stderr)
        return 2
    if clock.seconds() > _COMPILE_NOTE_S and not a.no_progress:
        # a first run (empty numba cache) spends most of its time here: say so, once
        print(f"chirl train: {clock.seconds():.1f} s of this run was {COMPILE_NOTE}", file=sys.stderr)
    if a.json:
        print(json.dumps(result))
    else:
        print(_report(result))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
