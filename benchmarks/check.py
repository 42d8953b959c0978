"""Compare today's benchmark timings with the recorded ones in docs/results/ and flag slowdowns.

Usage (from the repository root, with the main ``.venv``)::

    .venv/bin/python benchmarks/check.py                  # every benchmark's quick configuration
    .venv/bin/python benchmarks/check.py --only irl       # one benchmark (irl, solvers, hierarchy,
                                                          #   soft_newton, irl_epochs)
    .venv/bin/python benchmarks/check.py --imitation      # irl with imitation beside ours
    .venv/bin/python benchmarks/check.py --repeats 3      # the median of 3 runs of each
    make bench-check

Each benchmark runs its quick configuration (a few sizes, 1 thread where it has a choice) in a
subprocess and writes its JSON to a temporary file; the same extractor reads one timing per
(configuration, quantity) from that file and from the recorded ``docs/results/*.json``, and the
table lists every timing found in both: recorded, now, ratio ``now / recorded``. A timing of ours
whose ratio exceeds ``--threshold`` (1.5) is flagged ``SLOW`` and the exit status is 1. Two kinds of
timing never fail the check: those of other libraries (imitation, scipy), listed as ``ref`` so that
a machine that got slower as a whole shows as such, and those recorded under ``--min-ms`` (1 ms),
listed as ``noise``, where a 1.5x swing is scheduling rather than code.

The timings are wall or CPU medians, whichever each benchmark records; run on a quiet machine.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "docs" / "results"
BENCH = Path(__file__).resolve().parent

# label -> (seconds, is_reference): one timing of a benchmark's JSON
Timings = dict[str, tuple[float, bool]]


# ---- extractors: one per JSON layout, the same for the recorded and today's file -----------------
def irl_timings(data: Any) -> Timings:
    """benchmarks/irl.py rows: ours finite-horizon and discounted iteration, imitation's (ref)."""
    out: Timings = {}
    for r in data:
        at = f"n={r['n']} threads={r['threads']}"
        for key, ref in (("ours_fh_ms", False), ("ours_disc_ms", False), ("imitation_ms", True)):
            if key in r:
                out[f"{at} {key.removesuffix('_ms')}"] = (r[key] / 1e3, ref)
    return out


def solvers_timings(data: Any) -> Timings:
    """benchmarks/solvers.py: sweeps (ours, scipy as ref) and solves per size, and the Taxi row."""
    out: Timings = {}
    for size, d in data.get("sizes", {}).items():
        for part, keys in (("sweep", ("ours_1t", "ours_2t", "scipy")), ("solve", ("vi_jacobi_1t", "mpi_1t"))):
            for key in keys:
                if key in d.get(part, {}):
                    out[f"S={size} {part} {key}"] = (d[part][key], key == "scipy")
    for key in ("ours_1t", "solve_1t"):
        if key in data.get("taxi", {}):
            out[f"taxi {key}"] = (data["taxi"][key], False)
    return out


def hierarchy_timings(data: Any) -> Timings:
    """benchmarks/hierarchy.py rows: flat, first hierarchical and repeated hierarchical solve."""
    out: Timings = {}
    for r in data:
        at = f"N={r['N']} k={r['k']} slip={r['slip']}"
        for key in ("flat_s", "first_s", "hier_s"):
            if key in r:
                out[f"{at} {key.removesuffix('_s')}"] = (r[key], False)
    return out


def soft_newton_timings(data: Any) -> Timings:
    """benchmarks/soft_newton.py rows: occupancy and each method's cold and warm solve (CPU)."""
    out: Timings = {}
    for r in data["rows"]:
        if "occupancy_cpu_s" in r:
            out[f"{r['model']} occupancy"] = (r["occupancy_cpu_s"], False)
        for method, d in r.items():
            if isinstance(d, dict):
                for key in ("cold_cpu_s", "warm_cpu_s"):
                    if key in d:
                        out[f"{r['model']} {method} {key.removesuffix('_cpu_s')}"] = (d[key], False)
    return out


def irl_epochs_timings(data: Any) -> Timings:
    """benchmarks/irl_epochs.py rows: the median epoch of each strategy, labelled by the timed window.

    The window (untimed warm-up epochs, timed epochs) is part of the label: warm starts help
    more the longer a run goes, so medians over different windows are not comparable.
    """
    out: Timings = {}
    for r in data["rows"]:
        at = f"{r['case']} {r['method']} threads={r['threads']} epochs={r['warmup']}+{r['epochs_timed']}"
        for strategy, ms in r["median_ms"].items():
            out[f"{at} {strategy}"] = (ms / 1e3, False)
    return out


@dataclass(frozen=True)
class Benchmark:
    """One benchmark script, its quick configuration and its recorded results."""

    name: str
    recorded: Path
    argv: tuple[str, ...]  # script and arguments; ``out_flag PATH`` is appended
    out_flag: str
    extract: Callable[[Any], Timings]


BENCHMARKS = (
    Benchmark(
        "irl",
        RESULTS / "irl_benchmark.json",
        ("irl.py", "--sizes", "10,40", "--threads", "1", "--no-imitation"),
        "--json",
        irl_timings,
    ),
    Benchmark(
        "solvers",
        RESULTS / "solvers_benchmark.json",
        ("solvers.py", "--sizes", "1e3,1e5", "--quick", "--no-taxi", "--no-qe-solve"),
        "--json",
        solvers_timings,
    ),
    Benchmark(
        "hierarchy",
        RESULTS / "hierarchy_benchmark.json",
        ("hierarchy.py", "--sizes", "10,20", "--terminals", "4,8"),
        "--out",
        hierarchy_timings,
    ),
    Benchmark(
        "soft_newton",
        RESULTS / "soft_newton.json",
        ("soft_newton.py", "--quick"),
        "--out",
        soft_newton_timings,
    ),
    Benchmark(
        "irl_epochs",
        RESULTS / "irl_epochs.json",
        ("irl_epochs.py", "--cases", "taxi10", "--methods", "chirl", "--threads", "1", "--epochs", "20"),
        "--out",
        irl_epochs_timings,
    ),
)


# ---- the comparison -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Row:
    """One timing found in both files."""

    benchmark: str
    label: str
    recorded_s: float
    now_s: float
    status: str  # "ok", "SLOW", "ref" (another library's), "noise" (recorded under the floor)

    @property
    def ratio(self) -> float:
        """``now / recorded``."""
        return self.now_s / self.recorded_s if self.recorded_s > 0 else float("inf")


def compare(
    benchmark: str, recorded: Timings, now: Timings, *, threshold: float = 1.5, min_s: float = 1e-3
) -> list[Row]:
    """Rows for the labels in both ``recorded`` and ``now``, in ``now``'s order, each with its status."""
    rows = []
    for label, (t_now, ref) in now.items():
        if label not in recorded:
            continue
        t_rec = recorded[label][0]
        if ref:
            status = "ref"
        elif t_rec < min_s:
            status = "noise"
        else:
            status = "SLOW" if t_now > threshold * t_rec else "ok"
        rows.append(Row(benchmark, label, t_rec, t_now, status))
    return rows


def _ms(seconds: float) -> str:
    return f"{seconds * 1e3:.3g}"


def table(rows: list[Row]) -> str:
    """Return the markdown table: benchmark, timing, recorded ms, now ms, ratio, status."""
    lines = ["| benchmark | timing | recorded ms | now ms | ratio | status |", "|---|---|---:|---:|---:|---|"]
    lines += [
        f"| {r.benchmark} | {r.label} | {_ms(r.recorded_s)} | {_ms(r.now_s)} | {r.ratio:.2f}x | {r.status} |"
        for r in rows
    ]
    return "\n".join(lines)


def run_benchmark(b: Benchmark, out: Path, *, imitation: bool) -> Any:
    """Run ``b``'s quick configuration, writing its JSON to ``out``; return the parsed JSON."""
    argv = [a for a in b.argv if not (imitation and a == "--no-imitation")]
    cmd = [sys.executable, str(BENCH / argv[0]), *argv[1:], b.out_flag, str(out)]
    print(f"# {' '.join(cmd[1:])}", file=sys.stderr, flush=True)
    proc = subprocess.run(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"{b.name} failed ({proc.returncode}):\n{proc.stderr[-4000:]}")
    return json.loads(out.read_text())


def median_timings(runs: list[Timings]) -> Timings:
    """Per label, the median over the runs that have it (labels in order of first appearance)."""
    labels = dict.fromkeys(label for run in runs for label in run)
    out: Timings = {}
    for label in labels:
        found = [run[label] for run in runs if label in run]
        out[label] = (statistics.median(t for t, _ in found), found[0][1])
    return out


def check(
    benchmarks: list[Benchmark], *, threshold: float, min_s: float, imitation: bool, repeats: int = 1
) -> Iterator[Row]:
    """Run each benchmark ``repeats`` times and yield its rows of comparison with the recorded file."""
    with tempfile.TemporaryDirectory(prefix="bench-check-") as tmp:
        for b in benchmarks:
            out = Path(tmp) / f"{b.name}.json"
            now = median_timings(
                [b.extract(run_benchmark(b, out, imitation=imitation)) for _ in range(repeats)]
            )
            recorded = b.extract(json.loads(b.recorded.read_text()))
            rows = compare(b.name, recorded, now, threshold=threshold, min_s=min_s)
            if not rows:  # a check that compares nothing cannot fail: say so instead of passing
                raise RuntimeError(
                    f"{b.name}: no timing of the quick run ({', '.join(now) or 'none'}) is in "
                    f"{b.recorded.relative_to(ROOT)}; re-record it or change the quick configuration"
                )
            yield from rows


def main(argv: list[str] | None = None) -> int:
    names = [b.name for b in BENCHMARKS]
    ap = argparse.ArgumentParser(description="Compare today's benchmark timings with docs/results/.")
    ap.add_argument("--only", default=",".join(names), help=f"comma-separated, of {', '.join(names)}")
    ap.add_argument("--threshold", type=float, default=1.5, help="flag a ratio now / recorded above this")
    ap.add_argument("--min-ms", type=float, default=1.0, help="recorded timings under this are noise")
    ap.add_argument("--repeats", type=int, default=1, help="runs of each benchmark; the median is compared")
    ap.add_argument("--imitation", action="store_true", help="irl: run imitation beside ours (~1 minute)")
    args = ap.parse_args(argv)
    only = args.only.split(",")
    unknown = sorted(set(only) - set(names))
    if unknown:
        ap.error(f"unknown benchmark {', '.join(unknown)}; known: {', '.join(names)}")
    chosen = [b for b in BENCHMARKS if b.name in only]
    if args.repeats < 1:
        ap.error(f"--repeats must be at least 1; got {args.repeats}")
    rows = list(
        check(
            chosen,
            threshold=args.threshold,
            min_s=args.min_ms / 1e3,
            imitation=args.imitation,
            repeats=args.repeats,
        )
    )
    print(table(rows))
    slow = [r for r in rows if r.status == "SLOW"]
    print(f"\n{len(slow)} of {len(rows)} timings over {args.threshold}x the recorded ones")
    return 1 if slow else 0


if __name__ == "__main__":
    raise SystemExit(main())
