"""benchmarks/check.py: extraction and comparison of recorded and fresh timings (no timing runs)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))

import check  # noqa: E402


def irl_rows(fh_ms: float, disc_ms: float, imitation_ms: float) -> list[dict[str, object]]:
    """Two rows in benchmarks/irl.py's layout: n = 40 with the given times, n = 5 (under the floor)."""
    return [
        {"n": 40, "threads": 1, "ours_fh_ms": fh_ms, "ours_disc_ms": disc_ms, "imitation_ms": imitation_ms},
        {"n": 5, "threads": 1, "ours_fh_ms": 0.3, "ours_disc_ms": 0.7},
    ]


def test_slowdown_over_threshold_is_flagged(tmp_path: Path) -> None:
    path = tmp_path / "irl_benchmark.json"
    path.write_text(json.dumps(irl_rows(15.5, 64.7, 1162.0)))
    recorded = check.irl_timings(json.loads(path.read_text()))
    now = check.irl_timings([*irl_rows(31.0, 70.0, 1300.0), {"n": 80, "threads": 1, "ours_fh_ms": 99.0}])
    rows = {r.label: r for r in check.compare("irl", recorded, now, threshold=1.5, min_s=1e-3)}
    assert "n=80 threads=1 ours_fh" not in rows  # only timings found in both files
    assert rows["n=40 threads=1 ours_fh"].status == "SLOW"
    assert rows["n=40 threads=1 ours_fh"].ratio == pytest.approx(2.0)
    assert rows["n=40 threads=1 ours_disc"].status == "ok"
    assert rows["n=40 threads=1 imitation"].status == "ref"  # another library's time never fails
    assert rows["n=5 threads=1 ours_fh"].status == "noise"  # recorded under 1 ms
    assert "| irl | n=40 threads=1 ours_fh | 15.5 | 31 | 2.00x | SLOW |" in check.table(list(rows.values()))


def test_ratio_at_threshold_passes_and_reference_slowdown_does_not_fail() -> None:
    recorded = check.irl_timings(irl_rows(10.0, 50.0, 1000.0))
    rows = check.compare("irl", recorded, check.irl_timings(irl_rows(15.0, 50.0, 5000.0)), threshold=1.5)
    assert all(r.status != "SLOW" for r in rows)


def test_extractors_read_every_recorded_file() -> None:
    for b in check.BENCHMARKS:
        timings = b.extract(json.loads(b.recorded.read_text()))
        assert timings, b.name
        assert all(t >= 0 for t, _ in timings.values()), b.name


def test_solvers_extractor_marks_scipy_as_reference() -> None:
    data = {"sizes": {"1000": {"sweep": {"ours_1t": 0.002, "scipy": 0.003}, "solve": {"mpi_1t": 0.01}}}}
    assert check.solvers_timings(data) == {
        "S=1000 sweep ours_1t": (0.002, False),
        "S=1000 sweep scipy": (0.003, True),
        "S=1000 solve mpi_1t": (0.01, False),
    }


def test_unknown_benchmark_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        check.main(["--only", "nope"])
    assert "unknown benchmark nope" in capsys.readouterr().err


def test_median_over_runs_keeps_labels_and_reference_flag() -> None:
    runs = [{"a": (1.0, False), "r": (5.0, True)}, {"a": (3.0, False)}, {"a": (2.0, False), "r": (7.0, True)}]
    assert check.median_timings(runs) == {"a": (2.0, False), "r": (6.0, True)}


def epochs_data(warmup: int, timed: int, vi_ms: float) -> dict[str, object]:
    """benchmarks/irl_epochs.py's layout, one row."""
    row = {"case": "taxi10", "method": "chirl", "threads": 1, "warmup": warmup, "epochs_timed": timed}
    return {"rows": [{**row, "median_ms": {"vi": vi_ms, "auto": 10.0}}]}


def test_irl_epochs_medians_over_different_windows_are_not_compared() -> None:
    recorded = check.irl_epochs_timings(epochs_data(2, 20, 15.0))
    assert check.compare("irl_epochs", recorded, check.irl_epochs_timings(epochs_data(2, 10, 40.0))) == []
    rows = check.compare("irl_epochs", recorded, check.irl_epochs_timings(epochs_data(2, 20, 40.0)))
    assert [(r.label, r.status) for r in rows] == [
        ("taxi10 chirl threads=1 epochs=2+20 vi", "SLOW"),
        ("taxi10 chirl threads=1 epochs=2+20 auto", "ok"),
    ]


def test_a_quick_run_with_nothing_recorded_to_compare_is_an_error(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    recorded = tmp_path / "irl_epochs.json"
    recorded.write_text(json.dumps(epochs_data(2, 20, 15.0)))
    b = check.Benchmark("irl_epochs", recorded, ("irl_epochs.py",), "--out", check.irl_epochs_timings)
    monkeypatch.setattr(check, "ROOT", tmp_path)
    monkeypatch.setattr(check, "run_benchmark", lambda *a, **k: epochs_data(2, 10, 15.0))
    with pytest.raises(RuntimeError, match="irl_epochs: no timing of the quick run"):
        list(check.check([b], threshold=1.5, min_s=1e-3, imitation=False))


def test_every_quick_configuration_matches_its_recorded_file() -> None:
    # the labels a quick run would produce exist in the record (irl_epochs: the same window)
    b = next(b for b in check.BENCHMARKS if b.name == "irl_epochs")
    epochs = int(b.argv[b.argv.index("--epochs") + 1])
    recorded = json.loads(b.recorded.read_text())
    assert any(r["epochs_timed"] == epochs and r["case"] == "taxi10" for r in recorded["rows"])
