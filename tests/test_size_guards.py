"""Size guards: spaces, from_step, the domains and the CLI refuse what would not fit, fast.

Every test fixes the available memory (``hmdp._space._read_available``) so that none
depends on the machine, and clears ``HMDP_MEMORY_LIMIT``.
"""

from __future__ import annotations

import dataclasses
import sys
import time
import tracemalloc
from collections.abc import Iterator

import pytest

import hmdp._space as space_mod
from hmdp import FactoredSpace, MemoryLimitError, ModelError, TabularMDP, cli
from hmdp.cli import main
from hmdp.domains import goalnav, jctnav, taxi

GiB = 2**30


@pytest.fixture(autouse=True)
def sixteen_gib(monkeypatch: pytest.MonkeyPatch) -> None:
    """16 GiB available (budget 12.8 GiB), whatever the machine has."""
    monkeypatch.delenv(space_mod.MEMORY_LIMIT_ENV, raising=False)
    monkeypatch.setattr(space_mod, "_read_available", lambda: (16 * GiB, "MemAvailable"))


class _Fast:
    """Assert the block ran in under ``limit`` seconds."""

    def __init__(self, limit: float = 1.0) -> None:
        self.limit = limit

    def __enter__(self) -> _Fast:
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc: object) -> None:
        took = time.perf_counter() - self.t0
        assert took < self.limit, f"took {took:.2f} s"


# ---- the reproduced cases --------------------------------------------------------------------
@pytest.mark.parametrize(
    ("size", "states", "estimate"),
    [(3000, "180,000,000 states", "GiB"), (100_000, "200,000,000,000 states", "TiB")],
)
def test_cli_taxi_too_big_refuses_with_exit_2(
    capsys: pytest.CaptureFixture[str], size: int, states: str, estimate: str
) -> None:
    with _Fast():
        code = main(["solve", "taxi", "--size", str(size), "--no-progress"])
    assert code == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert "Traceback" not in err
    assert err.startswith(f"hmdp: error: hmdp solve taxi --size {size} ({states} x 6 actions) needs about ")
    assert estimate in err and "budget is 12.80 GiB" in err and "HMDP_MEMORY_LIMIT" in err


def test_cli_goalnav_too_big_refuses(capsys: pytest.CaptureFixture[str]) -> None:
    with _Fast():
        assert main(["solve", "goalnav", "--size", "300", "--no-progress", "--json"]) == 2
    out, err = capsys.readouterr()
    assert out == "" and "hmdp solve goalnav --size 300 (360,000 states x 4 actions)" in err


def test_cli_graph_too_big_refuses(capsys: pytest.CaptureFixture[str]) -> None:
    with _Fast():
        assert main(["graph", "taxi", "--size", "5000"]) == 2
    assert "taxi.make(size=5000, terminals=4)" in capsys.readouterr().err


def test_cli_bare_memory_error_is_a_message(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    def boom(a: object) -> None:
        raise MemoryError("Unable to allocate 1.46 TiB for an array")

    monkeypatch.setitem(cli.DOMAINS, "taxi", dataclasses.replace(cli.DOMAINS["taxi"], build=boom))
    assert main(["solve", "taxi", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err == "hmdp: error: out of memory: Unable to allocate 1.46 TiB for an array\n"


def test_taxi_make_refuses_before_allocating() -> None:
    tracemalloc.start()
    try:
        with (
            _Fast(),
            pytest.raises(
                MemoryLimitError,
                match=r"taxi\.make\(size=3000, terminals=4\) "
                r"\(180,000,000 states x 6 actions\) needs about 244\.\d\d GiB",
            ),
        ):
            taxi.make(size=3000)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 2**20  # nothing sized by the model was allocated


def test_taxi_make_mdp_and_fickle_refuse() -> None:
    with _Fast(), pytest.raises(MemoryLimitError, match=r"taxi\.make_mdp\(size=100000, terminals=4\)"):
        taxi.make_mdp(size=100_000)
    with _Fast(), pytest.raises(MemoryLimitError, match=r"fickle=True\) \(1,440,000,000 states"):
        taxi.make(size=6000, fickle=True)


def test_memory_limit_error_is_every_kind_of_error_callers_catch() -> None:
    from hmdp import HMDPError

    with pytest.raises(MemoryLimitError) as info:
        taxi.make(size=3000)
    assert isinstance(info.value, HMDPError)
    assert isinstance(info.value, ModelError) and isinstance(info.value, ValueError)
    assert isinstance(info.value, MemoryError)


def test_goalnav_and_jctnav_refuse() -> None:
    with (
        _Fast(),
        pytest.raises(
            MemoryLimitError,
            match=r"goalnav\.make\(size=200, terminals=4\) .*"
            r"40,000 one-hot feature columns\) needs about 4\d\.\d\d GiB",
        ),
    ):
        goalnav.make(size=200)
    with _Fast(), pytest.raises(MemoryLimitError, match=r"goalnav\.make_mdp\(size=5000"):
        goalnav.make_mdp(size=5000)
    with _Fast(), pytest.raises(MemoryLimitError, match=r"goalnav\.view\('R', size=400\)"):
        goalnav.view("R", size=400)
    with _Fast(), pytest.raises(MemoryLimitError, match=r"goalnav\.views\(size=300"):
        goalnav.views(size=300)
    with _Fast(), pytest.raises(MemoryLimitError, match=r"jctnav\.make\(size=20000\) \(400,000,000 states"):
        jctnav.make(size=20_000)


def test_variable_of_1e8_values_refuses(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(space_mod, "_read_available", lambda: (8 * GiB, "MemAvailable"))
    with (
        _Fast(),
        pytest.raises(
            MemoryLimitError,
            match=r"Variable\('x', 100000000\) \(100,000,000 values, about 130 bytes each .*\) "
            r"needs about 12\.\d\d GiB of memory; the budget is 6\.40 GiB",
        ),
    ):
        FactoredSpace([("x", 10**8)])


def test_spaces_of_1e8_states_stay_cheap() -> None:
    big = FactoredSpace([("a", 10**4), ("b", 10**4)])  # 1e8 states, two small value tables
    assert big.size == 10**8 and big.index(big.state(12_345_678)) == 12_345_678
    assert big.decode([5, 10**8 - 1]).tolist() == [[0, 5], [9999, 9999]]


def test_decode_guard_itself(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(space_mod, "_read_available", lambda: (GiB, "MemAvailable"))
    big = FactoredSpace([("a", 10**4), ("b", 10**4)])
    with (
        _Fast(),
        pytest.raises(
            MemoryLimitError, match=r"FactoredSpace\.decode \(100,000,000 states x 2 variables.*3\.73 GiB"
        ),
    ):
        big.decode()
    with pytest.raises(MemoryLimitError):
        big.columns()


def test_space_index_overflow_refused() -> None:
    from hmdp import SpaceError

    with pytest.raises(SpaceError, match=r"has 295,147,905,179,352,825,856 states; indices must fit int64"):
        FactoredSpace([(f"v{i}", 16) for i in range(17)])


def _never_iterate(self: FactoredSpace) -> Iterator[object]:
    raise AssertionError("from_step started its loop over the states")


def test_check_step_model_refuses_1e10_states() -> None:
    sp = FactoredSpace([("a", 10**5), ("b", 10**5)])
    with (
        _Fast(),
        pytest.raises(
            MemoryLimitError,
            match=r"TabularMDP\.from_step \(10,000,000,000 states x 4 actions, a Python step call per pair\) "
            r"needs about \d+\.\d\d TiB",
        ),
    ):
        space_mod.check_step_model(sp, 4)
    space_mod.check_step_model(FactoredSpace([("a", 100)]), 4)  # small: fine


def test_from_step_refuses_1e10_states_before_looping(monkeypatch: pytest.MonkeyPatch) -> None:
    sp = FactoredSpace([("a", 10**5), ("b", 10**5)])
    monkeypatch.setattr(FactoredSpace, "__iter__", _never_iterate)
    with _Fast(), pytest.raises(MemoryLimitError, match=r"TabularMDP\.from_step \(10,000,000,000 states"):
        TabularMDP.from_step(sp, ["go"], lambda s, a: [(1.0, s, 0.0)], 0.9, terminal=lambda s: False)


# ---- the budget --------------------------------------------------------------------------------
def test_budget_override_by_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    assert space_mod.memory_budget() == (int(16 * GiB * 0.8), "80% of the 16.00 GiB available (MemAvailable)")
    monkeypatch.setenv("HMDP_MEMORY_LIMIT", "512G")
    assert space_mod.memory_budget()[0] == 512 * GiB
    space_mod.check_allocation(taxi.memory_estimate(3000), what="x")  # 244 GiB: allowed now
    monkeypatch.setenv("HMDP_MEMORY_LIMIT", "1.5T")
    assert space_mod.memory_budget()[0] == int(1.5 * 2**40)
    monkeypatch.setenv("HMDP_MEMORY_LIMIT", "off")
    assert space_mod.memory_budget()[0] is None
    space_mod.check_allocation(10**18, what="x")
    monkeypatch.setenv("HMDP_MEMORY_LIMIT", "2GiB")
    with pytest.raises(MemoryLimitError, match=r"budget is 2\.00 GiB, HMDP_MEMORY_LIMIT=2GiB"):
        space_mod.check_allocation(3 * GiB, what="x")
    monkeypatch.setenv("HMDP_MEMORY_LIMIT", "lots")
    with pytest.raises(ModelError, match=r"HMDP_MEMORY_LIMIT must be a byte count .*got 'lots'"):
        space_mod.check_allocation(3 * GiB, what="x")


def test_budget_keyword() -> None:
    assert space_mod.memory_budget(1000) == (1000, "memory_limit")
    assert space_mod.memory_budget("off")[0] is None
    assert space_mod.memory_budget(None)[0] is None
    with pytest.raises(ModelError, match="memory_limit must be a positive byte count"):
        space_mod.memory_budget(-5)
    with pytest.raises(MemoryLimitError, match=r"needs about 1\.00 GiB of memory; the budget is 64\.00 MiB"):
        space_mod.check_allocation(GiB, what="x", memory_limit="64M")
    space_mod.check_allocation(GiB, what="x", memory_limit="2G")
    space_mod.check_allocation(10 * 2**20, what="x", memory_limit=1)  # below the 64 MiB floor


def test_available_memory_fallbacks(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.undo()  # the real reader
    monkeypatch.delenv(space_mod.MEMORY_LIMIT_ENV, raising=False)
    if sys.platform.startswith("linux"):
        assert space_mod._read_available()[1] == "MemAvailable"
    assert space_mod.available_memory() > 0
    monkeypatch.setattr(space_mod, "_MEMINFO", "/nonexistent/meminfo")
    pytest.importorskip("psutil")
    assert space_mod._read_available()[1] == "psutil"
    monkeypatch.setitem(sys.modules, "psutil", None)  # import psutil now fails
    assert space_mod._read_available() == (
        space_mod.DEFAULT_AVAILABLE_MEMORY,
        "default (no /proc/meminfo, no psutil)",
    )


def test_format_bytes() -> None:
    assert space_mod.format_bytes(512) == "512 B"
    assert space_mod.format_bytes(1.5 * GiB) == "1.50 GiB"
    assert space_mod.format_bytes(1.46 * 2**40) == "1.46 TiB"


# ---- normal sizes still build; estimates bound the real peak -----------------------------------
@pytest.mark.parametrize(
    ("build", "estimate"),
    [
        (lambda: taxi.make(10, 4, 0.0), lambda: taxi.memory_estimate(10, 4, 0.0)),
        (lambda: taxi.make(10, 6, 0.2, True), lambda: taxi.memory_estimate(10, 6, 0.2, True)),
        (lambda: taxi.make_mdp(12, 4, 0.2), lambda: taxi.memory_estimate(12, 4, 0.2, model_only=True)),
        (lambda: goalnav.make(size=12), lambda: goalnav.memory_estimate(12, 4, 0.2)),
        (lambda: goalnav.view("G", size=12), lambda: goalnav.memory_estimate(12, 4, 0.2, view=True)),
        (lambda: jctnav.make(size=40), lambda: jctnav.memory_estimate(40, 0.1)),
    ],
)
def test_normal_sizes_build_within_their_estimate(build: object, estimate: object) -> None:
    build()  # type: ignore[operator]  # warm imports and numba outside the measurement
    tracemalloc.start()
    try:
        d = build()  # type: ignore[operator]
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert d is not None
    assert peak <= estimate(), (peak, estimate())  # type: ignore[operator]


def test_cli_normal_size_solves(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["solve", "taxi", "--size", "6", "--json", "--no-progress", "--samples", "0"]) == 0
    assert '"states": 720' in capsys.readouterr().out


# ---- progress ------------------------------------------------------------------------------------
def test_progress_only_for_long_loops() -> None:
    items = range(10)
    assert space_mod.progress(items, total=10, what="x") is items
    bar = space_mod.progress(range(10), total=10, what="from_step", work=10**6)
    assert list(bar) == list(range(10))
    assert type(bar).__module__.startswith("tqdm")


def test_cli_process_prints_no_traceback() -> None:
    import os
    import subprocess

    env = {k: v for k, v in os.environ.items() if k != space_mod.MEMORY_LIMIT_ENV}
    t0 = time.perf_counter()
    p = subprocess.run(
        [sys.executable, "-m", "hmdp.cli", "solve", "taxi", "--size", "100000"],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    assert p.returncode == 2, p.stderr
    assert p.stdout == "" and "Traceback" not in p.stderr
    assert p.stderr.startswith("hmdp: error: hmdp solve taxi --size 100000 (200,000,000,000 states")
    assert "TiB of memory" in p.stderr
    assert time.perf_counter() - t0 < 30  # interpreter start and imports included
