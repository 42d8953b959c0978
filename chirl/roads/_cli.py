r"""``chirl roads``: the driving section's command lines (parse, call, print).

::

    chirl roads generate --out DIR --scenes N --seed S [--test-fraction F]
    chirl roads import SRC --out DIR
    chirl roads train DIR --method {chirl,hirl,deepirl,constant,random} [--epochs E] [--seed S]
                      [--lr LR] [--l1 L1] [--l2 L2] [--gamma G] [--batch-size B] [--scenes N]
                      [--samples K] [--threads T] [--json] [--out MODELDIR]
    chirl roads bench DIR --methods chirl,hirl,deepirl,constant --repeats 5 --epochs E --out SWEEP
                      [--jobs N] [--scheduler ADDRESS] [--scenes N] [--lr ...] [--json]
    chirl roads table SWEEP [--markdown]
    chirl roads figure SWEEP --data DIR --out PNG

``train --json`` prints one JSON object: ``nll_full``, ``mhd_full``, ``nll_junction``,
``mhd_junction`` (test split), ``seconds_per_epoch``, ``epochs``, ``peak_rss_mb`` and the run's
settings (strict JSON: a number that is not finite, such as a null row's seconds per epoch, is
``null``). ``bench`` runs on the ``chirl bench`` harness (resumable; joblib or Dask).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from typing import Any

__all__ = ["add_roads_arguments", "main", "run_roads"]

DEFAULT_EPOCHS = 20


def _threads(text: str) -> int:
    """``--threads``: an int >= 1 (leave the option out for all cores)."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an int >= 1; got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1 (leave --threads out for all cores); got {n}")
    return n


def _hyper(p: argparse.ArgumentParser) -> None:
    p.add_argument("--lr", type=float, default=None, help="Adam step size (default 1e-3, the paper's)")
    p.add_argument("--l1", type=float, default=None, help="L1 weight (default 1e-3, the paper's)")
    p.add_argument("--l2", type=float, default=None, help="L2 weight (default 0.8, the paper's)")
    p.add_argument("--gamma", type=float, default=None, help="discount of the grid MDP (default 0.95)")
    p.add_argument("--batch-size", type=int, default=None, help="images per step (default 16)")
    p.add_argument("--scenes", type=int, default=None, help="use only the scenes with index below N")
    p.add_argument(
        "--samples", type=int, default=None, help="policy samples per test scene for MHD (default 8)"
    )


def _hyper_values(a: argparse.Namespace) -> dict[str, Any]:
    names = ("lr", "l1", "l2", "gamma", "batch_size", "scenes", "samples")
    return {k: getattr(a, k) for k in names if getattr(a, k) is not None}


def add_roads_arguments(p: argparse.ArgumentParser) -> None:
    """Add the ``roads`` sub-commands to a (sub-command) parser."""
    sub = p.add_subparsers(dest="roads_command", required=True, metavar="ROADS_COMMAND")
    g = sub.add_parser("generate", help="record scenes and demonstrations from highway-env")
    g.add_argument("--out", required=True, help="data set directory")
    g.add_argument("--scenes", type=int, required=True, help="number of scenes")
    g.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    g.add_argument("--test-fraction", type=float, default=0.2, help="fraction of test scenes (default 0.2)")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")

    i = sub.add_parser("import", help="import recordings (CARLA) in the documented layout")
    i.add_argument("src", help="directory in the layout")
    i.add_argument("--out", required=True, help="data set directory written")

    t = sub.add_parser("train", help="train one method and score it on the test scenes")
    t.add_argument("data", help="data set directory")
    t.add_argument(
        "--method", default="chirl", help="chirl, hirl, deepirl, constant or random (default chirl)"
    )
    t.add_argument("--epochs", type=int, default=DEFAULT_EPOCHS, help=f"epochs (default {DEFAULT_EPOCHS})")
    t.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    _hyper(t)
    t.add_argument(
        "--threads", type=_threads, default=None, help="torch and numba threads, >= 1 (default: all)"
    )
    t.add_argument("--out", default=None, help="directory to save the trained model to")
    t.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    t.add_argument("--no-progress", action="store_true", help="no progress bar")

    b = sub.add_parser("bench", help="the Table 1 sweep on the chirl bench harness (resumable)")
    b.add_argument("data", help="data set directory")
    b.add_argument("--methods", default="chirl,hirl,deepirl,constant", help="comma-separated methods")
    b.add_argument("--repeats", type=int, default=5, help="repeats per method (default 5)")
    b.add_argument(
        "--epochs", type=int, default=DEFAULT_EPOCHS, help=f"epochs per cell (default {DEFAULT_EPOCHS})"
    )
    b.add_argument("--out", required=True, help="sweep directory")
    b.add_argument("--jobs", type=int, default=1, help="parallel worker processes (default 1; -1: all cores)")
    b.add_argument("--scheduler", default=None, help="run the cells on a Dask cluster at this address")
    _hyper(b)
    b.add_argument("--json", action="store_true", help="print the sweep report as one JSON object")
    b.add_argument("--no-progress", action="store_true", help="no progress bar")

    tb = sub.add_parser("table", help="print the Table 1 analogue of a sweep")
    tb.add_argument("sweep", help="sweep directory")
    tb.add_argument("--markdown", action="store_true", help="a markdown table")

    f = sub.add_parser("figure", help="draw the learned costs of a sweep's repeat-0 models")
    f.add_argument("sweep", help="sweep directory")
    f.add_argument("--data", required=True, help="data set directory")
    f.add_argument("--out", required=True, help="PNG file written")


def _fmt(x: Any, spec: str = ".4g") -> str:
    return "nan" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def _json_ready(x: Any) -> Any:
    """NaN (a null row's seconds per epoch, a split without junctions) as JSON null: strict JSON."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _json_ready(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_ready(v) for v in x]
    return x


def _train(a: argparse.Namespace) -> int:
    from chirl.bench._cells import _thread_limit
    from chirl.roads._learn import train

    with _thread_limit(a.threads):
        res = train(
            a.data,
            a.method,
            epochs=a.epochs,
            seed=a.seed,
            out=a.out,
            progress=not a.no_progress and not a.json and sys.stderr.isatty(),
            **_hyper_values(a),
        )
    d = res.to_dict()
    if a.json:
        print(json.dumps(_json_ready(d)))
        return 0
    print(f"chirl roads train {a.data} --method {res.method} --epochs {res.epochs} --seed {res.seed}")
    print(f"  scenes           {res.n_train} train, {res.n_test} test ({int(d['n_junction'])} at junctions)")
    print(f"  seconds/epoch    {_fmt(res.seconds_per_epoch)}; peak RSS {res.peak_rss_mb:.0f} MiB")
    print(f"  NLL  full        {_fmt(d['nll_full'])}   junction {_fmt(d['nll_junction'])}")
    print(f"  MHD  full (m)    {_fmt(d['mhd_full'])}   junction {_fmt(d['mhd_junction'])}")
    if res.model_path:
        print(f"  model            {res.model_path}")
    return 0


def _bench(a: argparse.Namespace) -> int:
    from chirl.bench._cli import print_report
    from chirl.roads._bench import plan_roads, run_roads_sweep

    methods = [m.strip() for m in a.methods.split(",") if m.strip()]
    cells = plan_roads(a.data, methods, a.repeats, a.epochs, options=_hyper_values(a))
    report = run_roads_sweep(
        cells, a.out, jobs=a.jobs, scheduler=a.scheduler, progress=not a.no_progress, command=sys.argv
    )
    return print_report(report, as_json=a.json)


def run_roads(a: argparse.Namespace) -> int:
    """Run a parsed ``chirl roads ...`` command; returns the exit status (2 on a chirl error)."""
    from chirl._errors import CHIRLError

    try:
        if a.roads_command == "generate":
            from chirl.roads._scenes import generate

            ds = generate(a.out, a.scenes, a.seed, test_fraction=a.test_fraction, progress=not a.no_progress)
            print(f"{ds.directory}: {ds.n_scenes} scenes", file=sys.stderr)
            return 0
        if a.roads_command == "import":
            from chirl.roads._dataset import import_recordings

            ds = import_recordings(a.src, a.out)
            print(f"{ds.directory}: {ds.n_scenes} scenes imported", file=sys.stderr)
            return 0
        if a.roads_command == "train":
            return _train(a)
        if a.roads_command == "bench":
            return _bench(a)
        if a.roads_command == "table":
            from chirl.roads._bench import load_results, roads_table

            print(roads_table(load_results(a.sweep), markdown=a.markdown), end="")
            return 0
        if a.roads_command == "figure":
            from chirl.roads._bench import cost_figure

            print(cost_figure(a.sweep, a.data, a.out))
            return 0
    except CHIRLError as exc:
        print(f"chirl roads {a.roads_command}: error: {exc}", file=sys.stderr)
        return 2
    from chirl._errors import RoadsError

    raise RoadsError(f"unknown roads command {a.roads_command!r}")  # argparse lets no other through


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m chirl.roads._cli ...``: the roads sub-commands on their own."""
    import logging

    p = argparse.ArgumentParser(prog="chirl roads", description="The driving section: cost maps from images.")
    p.add_argument("-v", "--verbose", action="store_true", help="log progress to stderr")
    add_roads_arguments(p)
    a = p.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if a.verbose else logging.WARNING, format="%(levelname)s %(message)s"
    )
    return run_roads(a)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
