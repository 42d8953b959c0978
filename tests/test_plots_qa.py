"""chirl.plots, QA items: options kept apart, every listed format writable, roads sweeps refused.

Oracle: the mean and sample standard deviation of each (method, options) group, computed here with
numpy from the CSV read by the standard library; files compared byte for byte.
"""

from __future__ import annotations

import csv
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from chirl.bench import Cell, plan_cells, run_sweep
from chirl.cli import main
from chirl.plots import PlotError, figure_comparison, load_results, plot_results, series, summary_tables


def synthetic_cell(cell: Cell) -> dict[str, Any]:
    rng = np.random.default_rng(cell.seed)
    shift = 5.0 if dict(cell.options).get("lr") == 0.05 else 0.0  # the "tuned" rows: other numbers
    return {
        "evd": 1.0 / cell.trajectories + shift + rng.random(),
        "evd_random": 10.0,
        "seconds_per_epoch": 0.01 * (1 + rng.random()),
        "epochs": cell.epochs,
    }


@pytest.fixture(scope="module")
def sweeps(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """An untuned and a tuned Taxi sweep (CHIRL's options differ, the null rows' agree) and a grid."""
    root = tmp_path_factory.mktemp("qa-sweeps")
    out = {"plain": root / "plain", "tuned": root / "tuned", "grid": root / "grid"}
    run_sweep(
        plan_cells("taxi", ["chirl", "random"], [1, 4], 3, 5), out["plain"], synthetic_cell, progress=False
    )
    tuned = plan_cells("taxi", ["chirl", "random"], [1, 4], 3, 5, method_options={"chirl": {"lr": 0.05}})
    run_sweep(tuned, out["tuned"], synthetic_cell, progress=False)
    grid = [
        c
        for lr in (0.01, 0.05)
        for c in plan_cells("taxi", ["chirl"], [1, 4], 2, 5, options={"lr": lr, "l1": 0.1})
    ]
    run_sweep(grid, out["grid"], synthetic_cell, progress=False)
    return out


def _groups(*dirs: Path, method: str = "chirl") -> dict[tuple[str, int], list[float]]:
    """EVD per (options, trajectories) of ``method``, straight from the CSVs."""
    out: dict[tuple[str, int], list[float]] = {}
    for d in dirs:
        with open(d / "results.csv", newline="") as f:
            for row in csv.DictReader(f):
                if row["method"] == method:
                    out.setdefault((row["options"], int(row["trajectories"])), []).append(float(row["evd"]))
    return out


# ---- item 2: rows with different options are different series -------------------------------------
def test_series_keeps_options_apart(sweeps: dict[str, Path]) -> None:
    rows = load_results([sweeps["plain"], sweeps["tuned"]])
    got = series(rows, "evd")
    assert list(got) == ["chirl (lr=default)", "chirl (lr=0.05)", "random"]
    want = _groups(sweeps["plain"], sweeps["tuned"])
    for key, opts in (("chirl (lr=default)", "{}"), ("chirl (lr=0.05)", '{"lr":0.05}')):
        s = got[key]
        assert (s.method, s.options) == ("chirl", opts)
        np.testing.assert_array_equal(s.x, [1, 4])
        np.testing.assert_array_equal(s.count, [3, 3])  # the repeats, not the two sweeps pooled
        np.testing.assert_allclose(s.mean, [np.mean(want[(opts, t)]) for t in (1, 4)], rtol=1e-12)
        np.testing.assert_allclose(s.std, [np.std(want[(opts, t)], ddof=1) for t in (1, 4)], rtol=1e-12)
    # the null rows have the same cell keys and options in both sweeps: one experiment, kept once
    np.testing.assert_array_equal(got["random"].count, [3, 3])


def test_grid_settings_are_named_by_the_options_that_differ(sweeps: dict[str, Path]) -> None:
    rows = load_results([sweeps["grid"]])
    got = series(rows, "evd")
    assert list(got) == ["chirl (lr=0.01)", "chirl (lr=0.05)"]  # l1 is the same in both: not named
    assert [s.variant for s in got.values()] == [0, 1]
    np.testing.assert_array_equal(got["chirl (lr=0.05)"].count, [2, 2])
    fig = figure_comparison(rows, methods=None)
    lines = {ln.get_label(): ln for ln in fig.axes[0].get_lines()}
    assert set(lines) == {"CHIRL (lr=0.01)", "CHIRL (lr=0.05)"}
    a, b = lines["CHIRL (lr=0.01)"], lines["CHIRL (lr=0.05)"]
    assert a.get_color() == b.get_color()  # one method, one colour; told apart by line and marker
    assert (a.get_linestyle(), a.get_marker()) != (b.get_linestyle(), b.get_marker())


def test_tables_have_a_column_per_setting(sweeps: dict[str, Path], tmp_path: Path) -> None:
    plot_results([sweeps["plain"], sweeps["tuned"]], tmp_path, formats=["png"], figures=["figure4"])
    text = (tmp_path / "tables.md").read_text(encoding="utf-8")
    header = text.splitlines()[2]
    assert header == "| trajectories | CHIRL (lr=default) | CHIRL (lr=0.05) | random (null) |"
    want = _groups(sweeps["plain"], sweeps["tuned"])
    row1 = next(ln for ln in text.splitlines() if ln.startswith("| 1 |"))
    cells = [c.strip() for c in row1.strip("|").split("|")][1:]
    for cell, opts in zip(cells[:2], ("{}", '{"lr":0.05}'), strict=True):
        v = want[(opts, 1)]
        assert cell == f"{np.mean(v):.3g} ± {np.std(v, ddof=1):.2g} (3)"


def test_one_setting_per_method_keeps_plain_names(sweeps: dict[str, Path]) -> None:
    rows = load_results([sweeps["tuned"]])
    assert list(series(rows, "evd")) == ["chirl", "random"]
    table = summary_tables(load_results([sweeps["plain"], sweeps["tuned"]]), ["evd"])
    assert "(lr=" in table and "| random (null) |" in table  # the nulls' options agree: no suffix


# ---- item 3: every format the check accepts is written; nothing is written before a refusal ------
@pytest.mark.parametrize("fmt", ["jpg", "jpeg", "tif", "tiff", "gif", "raw", "rgba"])
def test_pillow_and_raw_formats_are_written(sweeps: dict[str, Path], tmp_path: Path, fmt: str) -> None:
    written = plot_results([sweeps["plain"]], tmp_path, formats=[fmt], figures=["figure4"])
    assert [p.name for p in written] == [f"figure4.{fmt}", "tables.md"]
    assert (tmp_path / f"figure4.{fmt}").stat().st_size > 0


def test_png_with_jpg_is_the_png_alone(sweeps: dict[str, Path], tmp_path: Path) -> None:
    assert main(["plot", str(sweeps["plain"]), "--out", str(tmp_path / "a"), "--formats", "png,jpg"]) == 0
    assert main(["plot", str(sweeps["plain"]), "--out", str(tmp_path / "b"), "--formats", "png"]) == 0
    assert (tmp_path / "a" / "figure4.jpg").exists()
    png_a = (tmp_path / "a" / "figure4.png").read_bytes()
    assert png_a == (tmp_path / "b" / "figure4.png").read_bytes()
    assert b"Software" not in png_a  # the PNG keeps its metadata (no matplotlib version stamp)


def test_an_unwritable_format_is_refused_before_any_file(
    sweeps: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    mpl = pytest.importorskip("matplotlib")
    if shutil.which(mpl.rcParams["pgf.texsystem"]):
        pytest.skip("a TeX system is installed: pgf can be written here")
    out = tmp_path / "out"
    with pytest.raises(PlotError, match="'pgf'"):
        plot_results([sweeps["plain"]], out, formats=["png", "pgf"])
    assert not out.exists()
    assert main(["plot", str(sweeps["plain"]), "--out", str(out), "--formats", "png,pgf"]) == 2
    assert "cannot write figure format 'pgf'" in capsys.readouterr().err
    assert not out.exists()


# ---- item 9: a chirl roads sweep is refused, pointing to the roads commands -----------------------
def test_roads_sweep_is_refused(
    sweeps: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    roads = tmp_path / "roads-sweep"
    roads.mkdir()
    with open(sweeps["plain"] / "results.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    with open(roads / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        for r in rows:
            w.writerow({**r, "domain": "roads"})
    with pytest.raises(PlotError, match=r"roads-sweep.*'roads'.*chirl roads table.*chirl roads figure"):
        load_results([roads])
    out = tmp_path / "out"
    assert main(["plot", str(sweeps["plain"]), str(roads), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert str(roads) in err and f"chirl roads table {roads}" in err and "docs/driving.md" in err
    assert not out.exists()
