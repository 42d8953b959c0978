"""A first run's numba compilation: one specialization per kernel, and the clock the CLI reports it with."""

from __future__ import annotations

import io
import json
import subprocess
import sys

import numpy as np
import pytest
from numba import njit

import hmdp.cli as cli
from hmdp._jit import COMPILE_NOTE, CompileClock

# Standard solves (flat and hierarchical Taxi, deterministic and slippery, with learned rewards as
# CHIRL passes them, and a second solve of the same graph), then every hmdp kernel's signatures.
_SOLVES = """
import importlib, json, pkgutil
import numpy as np, numba
import hmdp
from hmdp.domains import taxi
from hmdp.solvers import HierarchyCache, solve_hierarchy, value_iteration
for slip in (0.0, 0.2):
    dom = taxi.make(size=5, terminals=4, slip=slip)
    value_iteration(dom.mdp)
    cache = HierarchyCache()
    solve_hierarchy(dom.graph, cache=cache)
    solve_hierarchy(dom.graph, cache=cache)
    solve_hierarchy(dom.graph, rewards={"Nav(R)": np.linspace(-1.0, 0.0, 25)}, cache=cache)
sigs = {}
for m in pkgutil.walk_packages(hmdp.__path__, "hmdp."):
    if m.name.endswith("__main__"):
        continue
    mod = importlib.import_module(m.name)
    for k, v in vars(mod).items():
        if isinstance(v, numba.core.registry.CPUDispatcher) and v.py_func.__module__ == mod.__name__:
            sigs[mod.__name__ + "." + k] = [str(s) for s in v.signatures]
print(json.dumps(sigs))
"""


@pytest.fixture(scope="module")
def kernel_signatures() -> dict[str, list[str]]:
    # a fresh interpreter: kernels that other tests call directly with other types do not count
    p = subprocess.run([sys.executable, "-c", _SOLVES], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout.splitlines()[-1])


def test_every_kernel_compiles_once_for_standard_solves(kernel_signatures):
    # each extra specialization (a read-only array beside a writable one, int32 beside int64, a
    # literal argument) is another compile on a first run
    used = {k: v for k, v in kernel_signatures.items() if v}
    assert len(used) >= 20  # the hierarchy's kernels did run
    several = {k: v for k, v in used.items() if len(v) > 1}
    assert not several, several


def test_sort_head_matches_numpy_sort():
    from hmdp.solvers._hkernels import _sort_head

    rng = np.random.default_rng(0)
    for m in (0, 1, 2, 5, 16, 17, 18, 33, 200):
        for high in (4, 10**12):  # many ties, and none
            a = rng.integers(-high, high, size=m + 5)
            expect = np.concatenate([np.sort(a[:m]), a[m:]])
            _sort_head(a, m)
            np.testing.assert_array_equal(a, expect)  # the head sorted, the tail untouched


def test_compile_clock_counts_compiles_while_installed():
    with CompileClock() as clock:
        assert clock.seconds() == 0.0
        f = njit(lambda x: x + 1)  # a new function: compiled here, never cached
        assert f(1) == 2
        during = clock.seconds()
    assert during > 0.0
    g = njit(lambda x: x * 2)
    assert g(2) == 4
    assert clock.seconds() == during  # uninstalled: later compiles are not counted


def test_progress_line_says_when_a_phase_compiles(monkeypatch):
    buf = io.StringIO()
    monkeypatch.setattr(sys, "stderr", buf)
    monkeypatch.setattr(cli, "_COMPILE_NOTE_S", 0.0)  # any compile counts as a long one
    with cli._Progress("solving", enabled=True, delay=0.0, log_every=0.05):
        assert njit(lambda x: x - 1)(1) == 0
    lines = buf.getvalue().splitlines()
    assert lines and all(line.startswith("hmdp: solving: ") for line in lines)
    assert COMPILE_NOTE in lines[-1] and "s of it" in lines[-1]
    buf.truncate(0)
    buf.seek(0)
    monkeypatch.setattr(cli, "_COMPILE_NOTE_S", 2.0)
    with cli._Progress("quick", enabled=True, delay=0.0, log_every=0.05):
        pass  # nothing compiled: no note
    assert COMPILE_NOTE not in buf.getvalue()
