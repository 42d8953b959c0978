"""chirl.bench: sweep plans, the resumable results file, and the joblib / Dask backends.

The harness mechanics (order, resume, no duplicates, partial lines, parallel backends) are tested
with :func:`fake_cell`, a fast deterministic cell function whose every output is a closed form of
the cell (the oracle); the real training code runs through the harness in the ``real`` tests,
checked against ``chirl train --json`` run on its own.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from chirl.bench import (
    COLUMNS,
    KEY_COLUMNS,
    BenchError,
    Cell,
    CellResult,
    ResultStore,
    derive_seed,
    execute_cell,
    parse_int_list,
    plan_cells,
    run_sweep,
)
from chirl.bench._cli import main as bench_main

ROOT = Path(__file__).resolve().parent.parent
FAKE = "tests.test_bench:fake_cell"


# ---- the fake cell function: closed forms of the cell ------------------------------------------
def expected(cell: Cell) -> dict[str, float]:
    """What fake_cell returns for a cell (the test oracle)."""
    base = (cell.seed % 1000) / 1000.0
    return {
        "evd": base / cell.trajectories,
        "evd_random": 2.0,
        "nll": 10.0 * base + cell.trajectories,
        "seconds_per_epoch": 1e-3 * (1 + (cell.size or 0)),
        "success_rate": 1.0 - base / cell.trajectories,
    }


def fake_cell(cell: Cell) -> dict[str, Any]:
    """Deterministic stand-in for training; logs each call when options name a log file."""
    opts = dict(cell.options)
    if opts.get("fail_method") == cell.method:
        raise RuntimeError(f"planned failure of {cell.method}")
    if "sleep" in opts:
        time.sleep(float(opts["sleep"]))
    if "log" in opts:
        with open(opts["log"], "a") as f:
            f.write(json.dumps(list(cell.key)) + "\n")
            f.flush()
            os.fsync(f.fileno())
    return {**expected(cell), "epochs": cell.epochs}


def _rows(d: Path) -> list[dict[str, str]]:
    with open(d / "results.csv", newline="") as f:
        return list(csv.DictReader(f))


def _key(row: dict[str, str]) -> tuple[str, ...]:
    return tuple(row[c] for c in KEY_COLUMNS)


def _check_values(rows: list[dict[str, str]], cells: list[Cell]) -> None:
    by_key = {c.key: c for c in cells}
    for row in rows:
        c = by_key[_key(row)]
        e = expected(c)
        assert int(row["seed"]) == c.seed
        assert int(row["epochs"]) == c.epochs
        for k in ("evd", "evd_random", "nll", "seconds_per_epoch", "success_rate"):
            assert float(row[k]) == e[k], k  # repr round-trips floats exactly
        assert float(row["evd_fraction"]) == e["evd"] / e["evd_random"]
        assert math.isnan(float(row["evd_normalized"]))
        assert row["numpy_version"] == np.__version__
        assert row["chirl_version"] and row["hmdp_version"]
        assert float(row["seconds"]) >= 0


def _plan(**kw: Any) -> list[Cell]:
    args: dict[str, Any] = dict(
        domain="toy", methods=["chirl", "maxent"], trajectories=[1, 4], repeats=2, epochs=3, sizes=(None,)
    )
    args.update(kw)
    return plan_cells(
        args.pop("domain"),
        args.pop("methods"),
        args.pop("trajectories"),
        args.pop("repeats"),
        args.pop("epochs"),
        **args,
    )


# ---- plans and seeds -----------------------------------------------------------------------------
@pytest.mark.slow
def test_derive_seed_is_blake2b_of_repeat_method_size() -> None:
    ref = int.from_bytes(hashlib.blake2b(b"3|hirl|16", digest_size=8).digest()[:4], "little") & 0x7FFFFFFF
    assert derive_seed(3, "hirl", 16) == ref
    seeds = {derive_seed(r, m, n) for r in range(10) for m in ("chirl", "hirl", "maxent") for n in (1, 2, 4)}
    assert len(seeds) == 90  # all distinct
    # the same in a fresh interpreter (no hash randomisation)
    out = subprocess.run(
        [sys.executable, "-c", "from chirl.bench import derive_seed; print(derive_seed(3, 'hirl', 16))"],
        capture_output=True,
        text=True,
        check=True,
        env={**os.environ, "PYTHONHASHSEED": "123"},
    )
    assert int(out.stdout) == ref


def test_plan_order_and_seeds() -> None:
    cells = _plan(sizes=(5, 10))
    assert len(cells) == 2 * 2 * 2 * 2
    order = [(c.size, c.repeat, c.trajectories, c.method) for c in cells]
    assert order == sorted(order, key=lambda t: (t[0], t[1], t[2], ["chirl", "maxent"].index(t[3])))
    assert all(c.seed == derive_seed(c.repeat, c.method, c.trajectories) for c in cells)
    assert len({c.key for c in cells}) == len(cells)


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"methods": []}, "at least one method"),
        ({"methods": ["chirl", "chirl"]}, "methods repeat"),
        ({"methods": ["a,b"]}, "without commas"),
        ({"trajectories": [0, 2]}, "trajectories must be integers >= 1"),
        ({"repeats": 0}, "repeats must be >= 1"),
        ({"epochs": 0}, "epochs must be >= 1"),
        ({"sizes": (0,)}, "sizes must be"),
        ({"options": {"f": object()}}, "JSON-serialisable"),
    ],
)
def test_plan_rejects_bad_input(kw: dict[str, Any], match: str) -> None:
    with pytest.raises(BenchError, match=match):
        _plan(**kw)


def test_parse_int_list() -> None:
    assert parse_int_list("1,2,4,...,128") == [1, 2, 4, 8, 16, 32, 64, 128]
    assert parse_int_list("5,10,15,...,30") == [5, 10, 15, 20, 25, 30]  # arithmetic: 15 != 5 * 2 * 2
    assert parse_int_list("5,10,...,20") == [5, 10, 20]  # two terms with a whole ratio: geometric
    assert parse_int_list("3,5,...,9") == [3, 5, 7, 9]
    assert parse_int_list("5, 10, 20") == [5, 10, 20]
    assert parse_int_list("1,3,...,81") == [1, 3, 9, 27, 81]
    with pytest.raises(BenchError, match="does not reach 100"):
        parse_int_list("1,2,...,100")
    with pytest.raises(BenchError, match="two terms before"):
        parse_int_list("1,...,8")
    with pytest.raises(BenchError, match="'x' is not an integer"):
        parse_int_list("1,x")


def test_cell_result_from_mapping() -> None:
    r = CellResult.from_mapping(
        {"evd": 1.5, "evd_random": 3.0, "seconds_per_epoch": 0.1, "epochs": 4, "k": 2}
    )
    assert (r.evd, r.evd_fraction, r.epochs, r.extra) == (1.5, 0.5, 4, {"k": 2.0})
    assert math.isnan(r.nll)
    with pytest.raises(BenchError, match="lacks seconds_per_epoch"):
        CellResult.from_mapping({"evd": 1.0, "epochs": 1})


def test_execute_cell_catches_errors_and_checks_epochs() -> None:
    (c,) = _plan(methods=["chirl"], trajectories=[1], repeats=1)
    bad = Cell(**{**c.__dict__, "options": (("fail_method", "chirl"),)})
    out = execute_cell(bad, fake_cell)
    assert out.result is None and out.error is not None and "planned failure of chirl" in out.error
    out = execute_cell(c, lambda cell: {**fake_cell(cell), "epochs": cell.epochs + 1})
    assert out.result is None and "asked for 3 epochs" in str(out.error)


# ---- the results file ----------------------------------------------------------------------------
def test_sequential_sweep_rows_in_plan_order_then_resume_skips_all(tmp_path: Path) -> None:
    cells = _plan()
    rep = run_sweep(cells, tmp_path, fake_cell, progress=False)
    assert (rep.planned, rep.skipped, rep.completed, rep.failed, rep.remaining) == (8, 0, 8, (), 0)
    rows = _rows(tmp_path)
    assert list(rows[0]) == list(COLUMNS)
    assert [_key(r) for r in rows] == [c.key for c in cells]
    _check_values(rows, cells)
    before = (tmp_path / "results.csv").read_bytes()
    rep2 = run_sweep(cells, tmp_path, fake_cell, progress=False)
    assert (rep2.skipped, rep2.completed) == (8, 0)
    assert (tmp_path / "results.csv").read_bytes() == before
    # a larger plan runs only the new cells
    more = _plan(repeats=3)
    rep3 = run_sweep(more, tmp_path, FAKE, progress=False)
    assert (rep3.skipped, rep3.completed) == (8, 4)
    rows = _rows(tmp_path)
    assert sorted(_key(r) for r in rows) == sorted(c.key for c in more)
    runs = [json.loads(x) for x in (tmp_path / "runs.jsonl").read_text().splitlines()]
    assert [r["completed"] for r in runs] == [8, 0, 4]
    assert runs[0]["machine"]["cpus"] == os.cpu_count()


def test_partial_last_line_is_dropped_and_its_cell_rerun(tmp_path: Path) -> None:
    cells = _plan()
    run_sweep(cells[:5], tmp_path, fake_cell, progress=False)
    path = tmp_path / "results.csv"
    full = path.read_bytes()
    lines = full.splitlines(keepends=True)
    # a kill in the middle of writing the 5th row: a prefix without its newline
    path.write_bytes(b"".join(lines[:-1]) + lines[-1][:37])
    store = ResultStore(tmp_path)
    assert len(store.rows()) == 4  # the partial line is not a row
    rep = run_sweep(cells, tmp_path, fake_cell, progress=False)
    assert (rep.skipped, rep.completed) == (4, 4)
    rows = _rows(tmp_path)
    assert [_key(r) for r in rows] == [c.key for c in cells]  # nothing lost, nothing twice
    assert path.read_bytes().startswith(b"".join(lines[:-1]))
    _check_values(rows, cells)


def test_header_only_partial_and_empty_files(tmp_path: Path) -> None:
    cells = _plan(repeats=1)
    (tmp_path / "results.csv").write_text("method,dom")  # killed while writing the header
    run_sweep(cells, tmp_path, fake_cell, progress=False)
    assert [_key(r) for r in _rows(tmp_path)] == [c.key for c in cells]


def test_corrupt_results_are_refused(tmp_path: Path) -> None:
    cells = _plan(repeats=1)
    run_sweep(cells, tmp_path, fake_cell, progress=False)
    path = tmp_path / "results.csv"
    lines = path.read_text().splitlines(keepends=True)
    path.write_text("".join([lines[0], lines[1], "a,b,c\n", *lines[2:]]))
    with pytest.raises(BenchError, match="line 3: 3 fields, expected 23"):
        run_sweep(cells, tmp_path, fake_cell, progress=False)
    path.write_text("x,y\n1,2\n")
    with pytest.raises(BenchError, match=r"header .* is not this harness's columns"):
        ResultStore(tmp_path).done()


def _corrupt_line_3(tmp_path: Path, edit: Any) -> Path:
    """A finished sweep's results file with its second row (line 3) replaced by ``edit(fields)``."""
    cells = _plan(repeats=1)
    run_sweep(cells, tmp_path, fake_cell, progress=False)
    path = tmp_path / "results.csv"
    lines = path.read_bytes().splitlines(keepends=True)
    fields = next(csv.reader([lines[2].decode()]))
    line = edit(dict(zip(COLUMNS, fields, strict=True)))
    path.write_bytes(b"".join([*lines[:2], line, *lines[3:]]))
    return path


def _row_line(row: dict[str, str]) -> bytes:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow(row.values())
    return buf.getvalue().encode()


@pytest.mark.parametrize(
    ("column", "value", "match"),
    [
        ("trajectories", "x", r"column 'trajectories' must be a non-negative integer; got 'x'"),
        ("seed", "-3", r"column 'seed' must be a non-negative integer; got '-3'"),
        ("epochs", "2.5", r"column 'epochs' must be a non-negative integer; got '2.5'"),
        ("size", "ten", r"column 'size' must be a non-negative integer or empty; got 'ten'"),
        ("evd", "x", r"column 'evd' must be a number \(or nan\); got 'x'"),
        ("success_rate", "", None),  # empty floats read as NaN (chirl.plots): accepted
        ("options", "[1, 2]", r"column 'options' must be a JSON object; got '\[1, 2\]'"),
        ("options", "{oops", r"column 'options' must be a JSON object"),
        ("method", "", r"column 'method' is empty"),
    ],
)
def test_results_fields_of_the_wrong_type_are_refused(
    tmp_path: Path, column: str, value: str, match: str | None
) -> None:
    path = _corrupt_line_3(tmp_path, lambda row: _row_line({**row, column: value}))
    if match is None:
        assert ResultStore(tmp_path).rows()[1][column] == value
        return
    with pytest.raises(BenchError, match=rf"results\.csv, line 3: {match}"):
        ResultStore(tmp_path).rows()
    with pytest.raises(BenchError, match=rf"results\.csv, line 3: {match}"):
        ResultStore.parse(path.read_bytes(), source=str(path))
    with pytest.raises(BenchError, match=r"line 3"):  # a resume refuses it before running anything
        run_sweep(_plan(repeats=2), tmp_path, fake_cell, progress=False)


def test_results_row_of_x_fields_and_undecodable_bytes_are_refused(tmp_path: Path) -> None:
    path = _corrupt_line_3(tmp_path, lambda row: (",".join(["x"] * len(COLUMNS)) + "\n").encode())
    with pytest.raises(
        BenchError, match=r"results\.csv, line 3: column 'trajectories' must be a non-negative"
    ):
        ResultStore(tmp_path).done()
    path = _corrupt_line_3(tmp_path / "b", lambda row: _row_line(row).replace(b"toy", b"t\xffy", 1))
    with pytest.raises(BenchError, match=r"results\.csv, line 3: not UTF-8 text \(byte b'\\xff' at offset"):
        ResultStore(path.parent).rows()
    path = _corrupt_line_3(tmp_path / "c", lambda row: b'chirl,"toy\n')  # an unterminated quote
    with pytest.raises(BenchError, match=r"results\.csv, line \d+: unreadable CSV"):
        ResultStore(path.parent).rows()


def test_failed_cells_get_no_row_and_are_retried(tmp_path: Path) -> None:
    cells = _plan(options={"fail_method": "maxent"})
    rep = run_sweep(cells, tmp_path, fake_cell, progress=False)
    assert rep.completed == 4 and len(rep.failed) == 4
    assert all("planned failure of maxent" in err for _, err in rep.failed)
    assert {r["method"] for r in _rows(tmp_path)} == {"chirl"}
    log = (tmp_path / "errors.log").read_text()
    assert log.count("RuntimeError: planned failure of maxent") == 4
    # the retry (the bug fixed: a cell function that now works) fills in exactly the failed cells
    rep2 = run_sweep(cells, tmp_path, lambda c: {**expected(c), "epochs": c.epochs}, progress=False)
    assert (rep2.skipped, rep2.completed, rep2.failed) == (4, 4, ())
    assert sorted(_key(r) for r in _rows(tmp_path)) == sorted(c.key for c in cells)


def test_two_sweeps_on_one_directory_are_refused(tmp_path: Path) -> None:
    cells = _plan(repeats=1)
    store = ResultStore(tmp_path)
    with store.locked(), pytest.raises(BenchError, match="another sweep is writing"):
        run_sweep(cells, tmp_path, fake_cell, progress=False)


def test_duplicate_cells_in_a_plan_are_refused(tmp_path: Path) -> None:
    cells = _plan(repeats=1)
    with pytest.raises(BenchError, match="same cell twice"):
        run_sweep([*cells, cells[0]], tmp_path, fake_cell, progress=False)


# ---- parallel backends: the same rows as the sequential sweep --------------------------------------
def _comparable(rows: list[dict[str, str]]) -> list[tuple[str, ...]]:
    skip = {"seconds", "host", "timestamp"}
    return sorted(tuple(v for k, v in r.items() if k not in skip) for r in rows)


@pytest.mark.slow
def test_joblib_processes_give_the_sequential_rows(tmp_path: Path) -> None:
    cells = _plan(sizes=(5, 10))
    run_sweep(cells, tmp_path / "seq", fake_cell, progress=False)
    rep = run_sweep(cells, tmp_path / "par", FAKE, jobs=2, progress=False)
    assert (rep.completed, rep.failed) == (16, ())
    par = _rows(tmp_path / "par")
    assert _comparable(par) == _comparable(_rows(tmp_path / "seq"))
    assert len({r["host"] for r in par}) >= 1
    assert all(r["host"].split(":")[1] != str(os.getpid()) for r in par)  # ran in worker processes


def test_dask_local_cluster_on_loopback(tmp_path: Path) -> None:
    distributed = pytest.importorskip("distributed")
    cells = _plan()
    run_sweep(cells, tmp_path / "seq", fake_cell, progress=False)
    with (
        distributed.LocalCluster(
            n_workers=1,
            threads_per_worker=2,
            processes=False,
            protocol="tcp",
            host="127.0.0.1",
            dashboard_address=None,
        ) as cluster,
    ):
        addr = cluster.scheduler_address
        assert addr.startswith("tcp://127.0.0.1:")
        rep = run_sweep(cells, tmp_path / "dask", FAKE, scheduler=addr, progress=False)
        assert (rep.completed, rep.failed) == (8, ())
        # resume on the cluster: a larger plan runs only the new cells there
        rep2 = run_sweep(_plan(repeats=3), tmp_path / "dask", FAKE, scheduler=addr, progress=False)
        assert (rep2.skipped, rep2.completed) == (8, 4)
    rows = _rows(tmp_path / "dask")
    assert _comparable(rows[:8]) == _comparable(_rows(tmp_path / "seq"))
    assert sorted(_key(r) for r in rows) == sorted(c.key for c in _plan(repeats=3))
    runs = [json.loads(x) for x in (tmp_path / "dask" / "runs.jsonl").read_text().splitlines()]
    assert [r["backend"] for r in runs] == ["dask", "dask"]


def test_unreachable_scheduler(tmp_path: Path) -> None:
    pytest.importorskip("distributed")
    with pytest.raises(BenchError, match="cannot reach the Dask scheduler"):
        run_sweep(
            _plan(repeats=1),
            tmp_path,
            FAKE,
            scheduler="tcp://127.0.0.1:9",
            progress=False,
            scheduler_timeout=1,
        )


# ---- kill -9 mid-sweep, then resume ---------------------------------------------------------------
def _bench_cmd(out: Path, log: Path, *extra: str, sleep: str = "0.05") -> list[str]:
    return [
        sys.executable,
        "-m",
        "chirl.bench",
        "toy",
        "--methods",
        "chirl,hirl,maxent",
        "--trajectories",
        "1,2,4,...,16",
        "--repeats",
        "2",
        "--epochs",
        "2",
        "--out",
        str(out),
        "--cell",
        FAKE,
        "--option",
        f"sleep={sleep}",
        "--option",
        f"log={json.dumps(str(log))}",
        "--no-progress",
        *extra,
    ]


@pytest.mark.slow
@pytest.mark.parametrize("jobs", ["1", "2"])
def test_sigkill_mid_sweep_then_resume(tmp_path: Path, jobs: str) -> None:
    out, log = tmp_path / "sweep", tmp_path / "calls.log"
    planned = 3 * 5 * 2
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        _bench_cmd(out, log, "--jobs", jobs),
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,  # its own process group: the kill reaches joblib's workers too
    )
    csv_path = out / "results.csv"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if csv_path.exists() and csv_path.read_bytes().count(b"\n") >= 1 + 6:
            break
        if proc.poll() is not None:
            pytest.fail(f"sweep ended before the kill: {proc.stderr.read().decode() if proc.stderr else ''}")
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    rows_before = ResultStore(out).rows()
    assert 6 <= len(rows_before) < planned
    calls_before = log.read_text().splitlines()
    log.unlink()
    res = subprocess.run(_bench_cmd(out, log, "--json"), cwd=ROOT, env=env, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout)
    assert summary["skipped"] == len(rows_before)
    assert summary["completed"] == planned - len(rows_before)
    rows = _rows(out)
    keys = [_key(r) for r in rows]
    assert len(keys) == len(set(keys)) == planned  # no row lost or duplicated
    assert rows[: len(rows_before)] == rows_before  # the rows written before the kill are untouched
    # no completed cell ran twice: the second run called exactly the cells without a row
    done_before = {_key(r) for r in rows_before}
    second = [tuple(json.loads(x)) for x in log.read_text().splitlines()]
    assert len(second) == len(set(second)) == planned - len(rows_before)
    assert not set(second) & done_before
    assert set(second) | done_before == set(keys)
    # every cell that completed before the kill had been called once then
    first = [tuple(json.loads(x)) for x in calls_before]
    assert done_before <= set(first) and len(first) == len(set(first))
    cells = plan_cells(
        "toy",
        ["chirl", "hirl", "maxent"],
        [1, 2, 4, 8, 16],
        2,
        2,
        options={
            "sleep": 0.05,
            "log": str(log),
        },
    )
    _check_values(rows, cells)


def _alive(p: Any) -> bool:
    import psutil

    try:
        return bool(p.is_running() and p.status() != psutil.STATUS_ZOMBIE)
    except psutil.NoSuchProcess:
        return False


@pytest.mark.slow
def test_sigkill_of_the_sweep_process_leaves_no_worker_alive(tmp_path: Path) -> None:
    psutil = pytest.importorskip("psutil")
    out, log = tmp_path / "sweep", tmp_path / "calls.log"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        _bench_cmd(out, log, "--jobs", "2", sleep="0.3"),
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,  # a group of its own, so the cleanup below can reach leftovers
    )
    try:
        parent = psutil.Process(proc.pid)
        children: list[Any] = []
        csv_path = out / "results.csv"
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if csv_path.exists() and csv_path.read_bytes().count(b"\n") >= 1 + 2:  # workers ran cells
                children = parent.children(recursive=True)
                if len(children) >= 2:
                    break
            if proc.poll() is not None:
                pytest.fail(
                    f"sweep ended before the kill: {proc.stderr.read().decode() if proc.stderr else ''}"
                )
            time.sleep(0.02)
        assert len(children) >= 2, "no worker processes seen"
        os.kill(proc.pid, signal.SIGKILL)  # the sweep alone, not its process group
        proc.wait()
        gone_by = time.monotonic() + 10
        alive = children
        while alive and time.monotonic() < gone_by:
            alive = [p for p in alive if _alive(p)]
            time.sleep(0.1)
        assert not alive, f"still alive 10 s after the sweep was killed: {[(p.pid, p.name()) for p in alive]}"
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass


def test_cli_quick_defaults(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = bench_main(
        ["toy", "--methods", "chirl", "--quick", "--out", str(tmp_path), "--cell", FAKE, "--json"]
    )
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["completed"] == 3 * 3  # 3 data sizes x 3 repeats
    rows = _rows(tmp_path)
    assert sorted({int(r["trajectories"]) for r in rows}) == [2, 8, 32]
    assert {r["epochs"] for r in rows} == {"30"}
    rc = bench_main(["toy", "--methods", "chirl", "--out", str(tmp_path), "--cell", "nope:x"])
    assert rc == 2
    assert "cannot import cell function 'nope:x'" in capsys.readouterr().err


# ---- the real training code through the harness -------------------------------------------------------
def _train_direct(cell: Cell) -> dict[str, Any]:
    from chirl.training import train

    opts = dict(cell.options)
    return train(
        cell.domain,
        method=cell.method,
        trajectories=cell.trajectories,
        epochs=cell.epochs,
        seed=cell.seed,
        episodes=int(opts.get("episodes", 200)),
    )


@pytest.mark.slow
def test_real_cell_equals_chirl_train(tmp_path: Path) -> None:
    cells = plan_cells("goalnav", ["chirl"], [2], 1, 3, options={"episodes": 10})
    rep = run_sweep(cells, tmp_path, progress=False)  # the default cell function: chirl.bench.train_cell
    assert (rep.completed, rep.failed) == (1, ())
    (row,) = _rows(tmp_path)
    ref = _train_direct(cells[0])
    for col, key in (("evd", "evd"), ("evd_random", "evd_random"), ("evd_fraction", "evd_fraction")):
        assert float(row[col]) == pytest.approx(ref[key], rel=1e-9, abs=1e-12), col
    assert float(row["success_rate"]) == ref["success_rate"]
    assert float(row["nll"]) == pytest.approx(ref["final_nll"], rel=1e-9)
    assert int(row["epochs"]) == 3 and float(row["seconds_per_epoch"]) > 0
    assert row["torch_version"] == __import__("torch").__version__
    assert 0 <= float(row["evd"]) <= float(row["evd_random"])


def test_real_cell_errors_are_reported_before_the_sweep(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from chirl.cli import main

    assert main(["bench", "goalnav", "--methods", "chirl,nope", "--out", str(tmp_path), "--quick"]) == 2
    assert "unknown method 'nope'" in capsys.readouterr().err
    assert main(["bench", "goalnav", "--methods", "chirl", "--out", str(tmp_path), "--option", "zz=1"]) == 2
    assert "unknown option(s) zz" in capsys.readouterr().err
    assert not (tmp_path / "results.csv").exists()  # nothing ran


@pytest.mark.slow
def test_quick_sweep_of_the_real_code_then_plot(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from chirl.cli import main

    out = tmp_path / "goalnav"
    argv = [
        "bench",
        "goalnav",
        "--quick",
        "--methods",
        "chirl,maxent,random",
        "--option",
        "episodes=10",
        "--out",
        str(out),
    ]
    assert main([*argv, "--json", "--no-progress"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert (summary["completed"], summary["failed"]) == (3 * 3 * 3, [])
    rows = _rows(out)
    assert sorted({int(r["trajectories"]) for r in rows}) == [2, 8, 32]
    assert {int(r["repeat"]) for r in rows} == {0, 1, 2}
    assert {r["epochs"] for r in rows if r["method"] != "random"} == {"30"}
    assert {r["epochs"] for r in rows if r["method"] == "random"} == {"0"}  # a null row trains nothing
    for r in rows:
        assert int(r["seed"]) == derive_seed(int(r["repeat"]), r["method"], int(r["trajectories"]))
        assert float(r["evd"]) >= 0  # MaxEnt may do worse than random: it cannot tell destinations apart
        if r["method"] == "chirl":
            assert float(r["evd"]) <= float(r["evd_random"])
    # one cell recomputed on its own gives its row's numbers
    last = rows[-1]
    cell = plan_cells(
        "goalnav", [last["method"]], [int(last["trajectories"])], 1, 30, options={"episodes": 10}
    )[0]
    cell = Cell(**{**cell.__dict__, "repeat": int(last["repeat"]), "seed": int(last["seed"])})
    assert float(last["evd"]) == pytest.approx(_train_direct(cell)["evd"], rel=1e-9, abs=1e-12)
    # rerun: nothing left to do
    assert main([*argv, "--json", "--no-progress"]) == 0
    assert json.loads(capsys.readouterr().out)["completed"] == 0
    assert main(["plot", str(out), "--out", str(tmp_path / "fig")]) == 0
    assert (tmp_path / "fig" / "figure4.png").stat().st_size > 10_000


def test_real_cell_warms_up_once_per_method_and_task(monkeypatch: pytest.MonkeyPatch) -> None:
    # the first cell of a (domain, options, method) in a process trains one untimed epoch first, so
    # that no cell's seconds per epoch include kernel loading; later cells go straight to work
    import chirl.training
    from chirl.bench import _train

    calls: list[tuple[str, int, int]] = []

    def fake_train(domain: str, **kw: Any) -> dict[str, Any]:
        calls.append((kw["method"], kw["trajectories"], kw["epochs"]))
        return {"evd": 0.0, "seconds_per_epoch": 0.01, "epochs": kw["epochs"], "final_nll": 1.0}

    monkeypatch.setattr(chirl.training, "train", fake_train)
    monkeypatch.setattr(_train, "_WARMED", set())
    cells = plan_cells("goalnav", ["chirl", "hirl"], [4], 2, 3, options={"lr": 0.02})
    for c in cells:
        _train.train_cell(c)
    warm = [c for c in calls if c[1:] == (1, 1)]
    assert sorted(warm) == [("chirl", 1, 1), ("hirl", 1, 1)]
    assert [c for c in calls if c[1:] != (1, 1)] == [(c.method, 4, 3) for c in cells]
    assert calls.index(("hirl", 1, 1)) == calls.index(("hirl", 4, 3)) - 1


def test_em_cells_take_the_chirl_cells_seed() -> None:
    """EM and labelled CHIRL learn from the same trajectories: the seed of chirl's cell."""
    cells = plan_cells("taxi", ["chirl", "chirl-em", "chirl-em-semi", "hirl"], [4, 16], 2, 3)
    seed = {(c.method, c.repeat, c.trajectories): c.seed for c in cells}
    for r in (0, 1):
        for n in (4, 16):
            want = derive_seed(r, "chirl", n)
            assert seed[("chirl", r, n)] == seed[("chirl-em", r, n)] == seed[("chirl-em-semi", r, n)] == want
            assert seed[("hirl", r, n)] == derive_seed(r, "hirl", n) != want
