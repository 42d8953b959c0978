"""The sweep progress bar of ``hmdp solve --flat``: fed by the solver callback, stderr only."""

from __future__ import annotations

import io
import json
import subprocess
import sys

import numpy as np

from hmdp.cli import _SweepProgress
from hmdp.domains import taxi
from hmdp.solvers import value_iteration


def test_sweep_bar_shows_sweeps_and_bound(monkeypatch):
    buf = io.StringIO()
    monkeypatch.setattr(sys, "stderr", buf)
    mdp = taxi.make(size=5, terminals=4).mdp
    seen: list[tuple[int, float]] = []
    with _SweepProgress(
        "value iteration (500 states)", tol=1e-8, enabled=True, delay=0.0, log_every=0.0
    ) as bar:

        def cb(i: int, b: float) -> None:
            seen.append((i, b))
            bar.update(i, b)

        res = value_iteration(mdp, tol=1e-8, callback=cb)
    out = buf.getvalue()
    assert "value iteration (500 states)" in out and "sweeps" in out and "tol 1e-08" in out
    assert f"{res.iterations} sweeps" in out  # the bar reached the last sweep
    assert len(seen) == res.iterations and seen[-1][1] == res.error_bound
    # same result as without the callback (the fused small-model kernel)
    np.testing.assert_array_equal(value_iteration(mdp, tol=1e-8).values, res.values)
    buf.truncate(0)
    buf.seek(0)
    with _SweepProgress("quiet", tol=1e-8, enabled=False, delay=0.0) as bar:
        bar.update(1, 1.0)
    with _SweepProgress("short", tol=1e-8, enabled=True, delay=60.0) as bar:
        bar.update(1, 1.0)  # before the delay: nothing shown, tqdm not even created
        assert bar.bar is None
    assert buf.getvalue() == ""


def test_sweep_bar_never_on_stdout_with_json():
    code = (
        "import hmdp.cli as c\n"
        "orig = c._SweepProgress.__init__\n"
        "def init(self, what, *, tol, enabled, delay=1.0, log_every=10.0):\n"
        "    orig(self, what, tol=tol, enabled=enabled, delay=0.0, log_every=0.0)\n"
        "c._SweepProgress.__init__ = init\n"
        "raise SystemExit(c.main(['solve', 'taxi', '--flat', '--json']))\n"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["solver"] == "value_iteration"  # stdout is the JSON object alone
    assert "value iteration (500 states)" in p.stderr and "sweeps" in p.stderr
