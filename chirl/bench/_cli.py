r"""``chirl bench`` (a sweep) and its argument parsing; registered as a sub-command of ``chirl``.

::

    chirl bench DOMAIN --methods chirl,hirl,deepirl,maxent --trajectories 1,2,4,...,128 \\
        --repeats 10 --out DIR [--epochs E] [--sizes 5,10,20] [--jobs N] [--scheduler ADDRESS] [--quick]

Integer lists accept an ellipsis: ``1,2,4,...,128`` is the geometric series with the ratio of its
first two terms, ``5,10,...,30`` the arithmetic one when the ratio is not a whole number.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from chirl.bench._cells import BenchError, plan_cells
from chirl.bench._sweep import SweepReport, run_sweep

__all__ = ["QUICK", "QuickSettings", "add_bench_arguments", "option_argument", "parse_int_list", "run_bench"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class QuickSettings:
    """What ``--quick`` sets where the option is not given explicitly."""

    trajectories: tuple[int, ...]  # few data sizes
    repeats: int  # repeats per (method, data size)
    epochs: int  # few epochs


QUICK = QuickSettings(trajectories=(2, 8, 32), repeats=3, epochs=30)
"""``--quick``: 3 data sizes, 3 repeats, 30 epochs."""

FULL_TRAJECTORIES = (1, 2, 4, 8, 16, 32, 64, 128)
FULL_REPEATS = 10
FULL_EPOCHS = 500  # the paper's


def parse_int_list(text: str) -> list[int]:
    """Parse ``"1,2,4"`` or ``"1,2,4,...,128"`` (geometric or arithmetic continuation).

    Parameters
    ----------
    text : str

    Returns
    -------
    list of int
    """
    parts = [p.strip() for p in text.split(",") if p.strip()]
    if not parts:
        raise BenchError(f"expected a comma-separated list of integers; got {text!r}")
    if "..." in parts:
        i = parts.index("...")
        if parts.count("...") != 1 or i < 2 or i != len(parts) - 2:
            raise BenchError(
                f"an ellipsis needs two terms before it and the last term after it; got {text!r}"
            )
        head = [_int(p, text) for p in parts[:i]]
        last = _int(parts[-1], text)
        a, b = head[0], head[1]
        if (
            a > 0
            and b % a == 0
            and b // a > 1
            and all(head[k + 1] == head[k] * (b // a) for k in range(len(head) - 1))
        ):
            ratio = b // a
            out = list(head)
            while out[-1] * ratio <= last:
                out.append(out[-1] * ratio)
        elif b > a and all(head[k + 1] - head[k] == b - a for k in range(len(head) - 1)):
            out = list(head)
            while out[-1] + (b - a) <= last:
                out.append(out[-1] + (b - a))
        else:
            raise BenchError(
                f"{text!r}: the terms before '...' are neither geometric nor increasing arithmetic"
            )
        if out[-1] != last:
            raise BenchError(f"{text!r}: the series from {head} does not reach {last} (last term {out[-1]})")
        return out
    return [_int(p, text) for p in parts]


def _int(p: str, text: str) -> int:
    try:
        return int(p)
    except ValueError:
        raise BenchError(f"{text!r}: {p!r} is not an integer") from None


def _int_list(text: str) -> list[int]:
    try:
        return parse_int_list(text)
    except BenchError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _option(text: str) -> tuple[str, Any]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE; got {text!r}")
    k, v = text.split("=", 1)
    try:
        val: Any = json.loads(v)
    except json.JSONDecodeError:
        val = v
    return k.strip(), val


def option_argument(p: argparse.ArgumentParser) -> None:
    """Add the repeatable ``--option KEY=VALUE`` (a JSON value, else a string) to a parser."""
    p.add_argument(
        "--option",
        type=_option,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="extra option passed to every cell (JSON value), e.g. --option slip=0.1; repeatable",
    )


def add_bench_arguments(p: argparse.ArgumentParser) -> None:
    """Add ``chirl bench``'s arguments to a (sub-command) parser."""
    p.add_argument("domain", help="domain name: taxi, goalnav, jctnav")
    p.add_argument(
        "--methods",
        default="chirl,hirl,deepirl,maxent",
        help="comma-separated methods (default chirl,hirl,deepirl,maxent; also chirl-noabs)",
    )
    p.add_argument(
        "--trajectories",
        type=_int_list,
        default=None,
        help="data sizes, e.g. 1,2,4,...,128 (default that; --quick: 2,8,32)",
    )
    p.add_argument("--repeats", type=int, default=None, help="repeats per cell (default 10; --quick: 3)")
    p.add_argument("--epochs", type=int, default=None, help="epochs per cell (default 500; --quick: 30)")
    p.add_argument(
        "--sizes", type=_int_list, default=None, help="grid sides of a scalable domain, e.g. 5,10,20"
    )
    p.add_argument("--out", required=True, help="sweep directory (results.csv is appended and resumed)")
    p.add_argument(
        "--jobs", type=int, default=1, help="parallel joblib worker processes (default 1; -1: all cores)"
    )
    p.add_argument(
        "--scheduler", default=None, help="run the cells on a Dask cluster at this address (tcp://host:8786)"
    )
    p.add_argument("--quick", action="store_true", help="few data sizes, 3 repeats, few epochs")
    option_argument(p)
    p.add_argument(
        "--tuned",
        action="append",
        default=[],
        metavar="DIR",
        help="train each method with the values chirl tune chose for it (a tune --out directory "
        "or its chosen.json; every method but the null rows must be there); repeatable",
    )
    p.add_argument(
        "--cell",
        default=None,
        metavar="MODULE:FUNCTION",
        help="cell function to run instead of the built-in training (default chirl.bench:train_cell)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the sweep report as one JSON object on stdout")


def run_bench(a: argparse.Namespace) -> int:
    """Run ``chirl bench`` from parsed arguments; returns the exit status (1 when a cell failed)."""
    trajectories = a.trajectories or list(QUICK.trajectories if a.quick else FULL_TRAJECTORIES)
    repeats = a.repeats if a.repeats is not None else (QUICK.repeats if a.quick else FULL_REPEATS)
    epochs = a.epochs if a.epochs is not None else (QUICK.epochs if a.quick else FULL_EPOCHS)
    methods = [m.strip() for m in a.methods.split(",") if m.strip()]
    sizes: Sequence[int | None] = a.sizes or [None]
    from chirl.bench._tune import load_tuned  # here: _tune imports this module

    tuned: dict[str, dict[str, float]] = {}
    for src in a.tuned:
        tuned.update(load_tuned(src, a.domain))
    if a.tuned:
        _check_tuned(methods, tuned, a.tuned, a.domain)
    cells = plan_cells(
        a.domain,
        methods,
        trajectories,
        repeats,
        epochs,
        sizes=sizes,
        options=dict(a.option),
        method_options={m: v for m, v in tuned.items() if m in methods},
    )
    if a.cell is None:
        from chirl.bench._train import check_cell

        for c in {(c.method, c.domain, c.size): c for c in cells}.values():
            check_cell(c)  # an unknown method or domain fails before the sweep starts
    report = run_sweep(
        cells,
        a.out,
        a.cell,
        jobs=a.jobs,
        scheduler=a.scheduler,
        progress=not a.no_progress,
        command=sys.argv,
    )
    return print_report(report, as_json=a.json)


def _check_tuned(
    methods: Sequence[str], tuned: dict[str, dict[str, float]], sources: Sequence[str], domain: str
) -> None:
    """Refuse ``--tuned`` when a method that learns has no chosen values there (it would train on defaults).

    The null rows (``random``, ``constant-*``) take no hyper-parameters and need none.
    """
    from chirl.training import NULL_METHODS

    missing = [m for m in methods if m not in NULL_METHODS and m not in tuned]
    if missing:
        files = ", ".join(repr(s) for s in sources)
        have = ", ".join(sorted(tuned)) or "no method"
        raise BenchError(
            f"--tuned {files} has no chosen values for {', '.join(missing)} (it holds {have}): tune "
            f"{'them' if len(missing) > 1 else 'it'} first (chirl tune {domain} --method {','.join(missing)} "
            "...), "
            "or bench without --tuned"
        )


def print_report(report: SweepReport, *, as_json: bool) -> int:
    """Print a sweep's report (one JSON object on stdout, or a line on stderr); 1 if a cell failed, else 0."""
    summary = {
        "results": str(report.results),
        "planned": report.planned,
        "skipped": report.skipped,
        "completed": report.completed,
        "failed": [list(f) for f in report.failed],
        "seconds": round(report.seconds, 3),
    }
    if as_json:
        print(json.dumps(summary))
    else:
        print(
            f"{report.results}: {report.completed} cells run, {report.skipped} already done, "
            f"{len(report.failed)} failed, {report.seconds:.1f} s",
            file=sys.stderr,
        )
        for label, err in report.failed:
            print(f"  failed: {label}: {err}", file=sys.stderr)
    return 1 if report.failed else 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m chirl.bench DOMAIN ...``: the bench sub-command on its own."""
    p = argparse.ArgumentParser(prog="chirl bench", description="Sweep learners over data sizes and repeats.")
    add_bench_arguments(p)
    p.add_argument("-v", "--verbose", action="store_true", help="log progress to stderr")
    a = p.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if a.verbose else logging.WARNING, format="%(levelname)s %(message)s"
    )
    try:
        return run_bench(a)
    except BenchError as exc:
        print(f"chirl bench: error: {exc}", file=sys.stderr)
        return 2
