"""chirl.plots: the paper's figures drawn from ``results.csv`` alone.

Oracle: the mean and sample standard deviation of each group, computed here with numpy from the
CSV read by the standard library, against the lines and bands in the figures.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from chirl.bench import Cell, plan_cells, run_sweep
from chirl.plots import (
    PlotError,
    figure_ablation,
    figure_comparison,
    figure_scaling,
    load_results,
    plot_results,
    series,
    summary_tables,
)

SPE = {"chirl": 0.01, "hirl": 0.02, "deepirl": 0.05, "maxent": 0.04, "chirl-noabs": 0.03}


def synthetic_cell(cell: Cell) -> dict[str, Any]:
    rng = np.random.default_rng(cell.seed)
    size = cell.size or 5
    grow = 3.0 if cell.method in ("deepirl", "chirl-noabs") else 1.0
    return {
        "evd": {"chirl": 1.0, "hirl": 2.0}.get(cell.method, 4.0) / cell.trajectories + 0.1 * rng.random(),
        "evd_random": 10.0,
        "seconds_per_epoch": SPE[cell.method] * (size / 5) ** grow * (1 + 0.1 * rng.random()),
        "epochs": cell.epochs,
    }


@pytest.fixture(scope="module")
def sweeps(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("sweeps")
    out = {}
    for d, methods in (("goalnav", ["chirl", "hirl", "deepirl", "maxent"]), ("taxi", list(SPE))):
        out[d] = root / d
        run_sweep(plan_cells(d, methods, [1, 2, 4, 8], 3, 5), out[d], synthetic_cell, progress=False)
    out["scaling"] = root / "scaling"
    cells = plan_cells("taxi", ["chirl", "deepirl", "chirl-noabs"], [16], 3, 5, sizes=[5, 10, 20])
    run_sweep(cells, out["scaling"], synthetic_cell, progress=False)
    return out


def _csv_groups(path: Path, metric: str, x: str, **where: str) -> dict[str, dict[int, list[float]]]:
    groups: dict[str, dict[int, list[float]]] = {}
    with open(path / "results.csv", newline="") as f:
        for row in csv.DictReader(f):
            if all(row[k] == v for k, v in where.items()):
                groups.setdefault(row["method"], {}).setdefault(int(row[x] or 5), []).append(
                    float(row[metric])
                )
    return groups


def _check_axes(ax: Any, groups: dict[str, dict[int, list[float]]], labels: dict[str, str]) -> None:
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    bands = ax.collections
    assert len(bands) == len(lines) == len(groups)
    for band, (m, by_x) in zip(bands, groups.items(), strict=True):
        ln = lines[labels[m]]
        xs = sorted(by_x)
        mean = np.array([np.mean(by_x[k]) for k in xs])
        std = np.array([np.std(by_x[k], ddof=1) for k in xs])
        np.testing.assert_array_equal(ln.get_xdata(), xs)
        np.testing.assert_allclose(ln.get_ydata(), mean, rtol=1e-12)
        # the band's polygon: (x, mean + std) along the top edge
        verts = band.get_paths()[0].vertices
        top = {round(float(vx), 9): float(vy) for vx, vy in verts if vy >= np.interp(vx, xs, mean) - 1e-15}
        for k, hi in zip(xs, mean + std, strict=True):
            assert top[round(float(k), 9)] == pytest.approx(hi, rel=1e-12)


LABELS = {
    "chirl": "CHIRL",
    "hirl": "HIRL",
    "deepirl": "DeepMaxEntIRL",
    "maxent": "MaxEnt",
    "chirl-noabs": "CHIRL-NoAbs",
}


def test_series_is_mean_and_sample_std(sweeps: dict[str, Path]) -> None:
    rows = load_results([sweeps["goalnav"]])
    got = series(rows, "evd")
    ref = _csv_groups(sweeps["goalnav"], "evd", "trajectories")
    assert list(got) == list(ref)
    for m, s in got.items():
        np.testing.assert_array_equal(s.x, [1, 2, 4, 8])
        np.testing.assert_allclose(s.mean, [np.mean(ref[m][k]) for k in (1, 2, 4, 8)], rtol=1e-12)
        np.testing.assert_allclose(s.std, [np.std(ref[m][k], ddof=1) for k in (1, 2, 4, 8)], rtol=1e-12)
        assert s.count.tolist() == [3, 3, 3, 3]


def test_figure4_panels_match_the_csv(sweeps: dict[str, Path]) -> None:
    rows = load_results([sweeps["goalnav"], sweeps["taxi"]])
    fig = figure_comparison(rows)
    axes = fig.axes
    assert len(axes) == 4  # GoalNav row, Taxi row; EVD and time each
    assert axes[0].get_title() == "GoalNav: EVD" and axes[3].get_title() == "Taxi: training time (s / epoch)"
    four = ["chirl", "hirl", "deepirl", "maxent"]
    for ax, d, metric in zip(
        axes, ["goalnav", "goalnav", "taxi", "taxi"], ["evd", "seconds_per_epoch"] * 2, strict=True
    ):
        groups = {m: g for m, g in _csv_groups(sweeps[d], metric, "trajectories").items() if m in four}
        _check_axes(ax, groups, LABELS)
        assert ax.get_xscale() == "log"
    assert axes[1].get_yscale() == "log"


def test_figure5a_and_5b(sweeps: dict[str, Path]) -> None:
    fig = figure_ablation(load_results([sweeps["taxi"]]))
    groups = _csv_groups(sweeps["taxi"], "evd", "trajectories")
    _check_axes(fig.axes[0], {m: groups[m] for m in ("chirl", "hirl", "chirl-noabs")}, LABELS)
    fig = figure_scaling(load_results([sweeps["taxi"], sweeps["scaling"]]))  # 16 trajectories: all sizes
    ax_t = fig.axes[0]
    groups = _csv_groups(sweeps["scaling"], "seconds_per_epoch", "size")
    _check_axes(ax_t, groups, LABELS)
    # the ratio labels at 20x20: each method's mean time over CHIRL's
    texts = {t.get_text() for t in ax_t.texts}
    for m in ("deepirl", "chirl-noabs"):
        r = np.mean(groups[m][20]) / np.mean(groups["chirl"][20])
        assert (f"{r:.0f}x" if r >= 10 else f"{r:.1f}x") in texts
    with pytest.raises(PlotError, match="two or more grid sides"):
        figure_scaling(load_results([sweeps["taxi"]]))


def test_plot_results_writes_png_and_svg(sweeps: dict[str, Path], tmp_path: Path) -> None:
    written = plot_results([sweeps["goalnav"], sweeps["taxi"], sweeps["scaling"]], tmp_path)
    names = sorted(p.name for p in written)
    assert names == sorted(
        [*(f"figure{n}.{e}" for n in ("4", "5a", "5b") for e in ("png", "svg")), "tables.md"]
    )
    for p in written:
        if p.suffix == ".md":
            continue
        head = p.read_bytes()[:8]
        assert head.startswith(b"\x89PNG") if p.suffix == ".png" else b"<?xml" in head or b"<svg" in head
    # deterministic files: drawing again gives the same SVG
    svg = (tmp_path / "figure5a.svg").read_bytes()
    plot_results([sweeps["goalnav"], sweeps["taxi"], sweeps["scaling"]], tmp_path, formats=("svg",))
    assert (tmp_path / "figure5a.svg").read_bytes() == svg


def test_chirl_plot_command(
    sweeps: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from chirl.cli import main

    assert main(["plot", str(sweeps["goalnav"]), "--out", str(tmp_path), "--formats", "png"]) == 0
    assert capsys.readouterr().out.split() == [str(tmp_path / "figure4.png"), str(tmp_path / "tables.md")]
    assert main(["plot", str(tmp_path / "nowhere")]) == 2
    assert "no results file" in capsys.readouterr().err
    # --figures: only those asked for, though the rows support more
    only = tmp_path / "only"
    argv = ["plot", str(sweeps["taxi"]), str(sweeps["scaling"]), "--out", str(only), "--formats", "png"]
    assert main([*argv, "--figures", "figure5b"]) == 0
    assert capsys.readouterr().out.split() == [str(only / "figure5b.png"), str(only / "tables.md")]
    assert main([*argv, "--figures", "figure6"]) == 2
    assert "unknown figure(s) figure6" in capsys.readouterr().err


def test_load_results_types_and_dedup(sweeps: dict[str, Path]) -> None:
    rows = load_results([sweeps["goalnav"], sweeps["goalnav"] / "results.csv"])
    assert len(rows) == 4 * 4 * 3  # the same file twice: each cell once
    r = rows[0]
    assert isinstance(r["trajectories"], int) and isinstance(r["evd"], float) and r["size"] == 5
    assert math.isnan(r["nll"])


def test_summary_tables_are_the_csv_means(sweeps: dict[str, Path]) -> None:
    text = summary_tables(load_results([sweeps["goalnav"]]), ("evd", "seconds_per_epoch"))
    ref = _csv_groups(sweeps["goalnav"], "evd", "trajectories")
    blocks = text.split("### ")[1:]
    heads = [b.splitlines()[0] for b in blocks]
    assert len(heads) == 2
    assert heads[0].startswith("GoalNav 5x5: EVD (") and heads[1].startswith(
        "GoalNav 5x5: seconds per epoch ("
    )
    lines = [ln for ln in blocks[0].splitlines() if ln.startswith("| ")]
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    assert header[0] == "trajectories" and len(header) == 1 + len(ref)
    for ln in lines[1:]:
        cells = [c.strip() for c in ln.strip("|").split("|")]
        x = int(cells[0])
        for m, cell in zip(ref, cells[1:], strict=True):
            vals = ref[m][x]
            assert cell == f"{np.mean(vals):.3g} ± {np.std(vals, ddof=1):.2g} ({len(vals)})"
