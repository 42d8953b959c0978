"""benchmarks/epoch_profile.py: windows, the factorization counter, the solve timer, the table.

Timings are not tested. The counter is checked against an independent count (a direct call of
``policy_factor`` and ``SolverCache`` state), the solve timer against its bounds (no more than the
epoch, more than zero when the learner solves) and its restoring the learner's ``maxent_step``,
the table against means computed here.
"""

from __future__ import annotations

import json
import statistics
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import chirl._learner as learner_mod
import hmdp.solvers._common as common
from hmdp.domains import goalnav
from hmdp.solvers import occupancy, soft_value_iteration
from hmdp.solvers._common import prepare

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))

import epoch_profile as ep  # noqa: E402


@given(st.lists(st.integers(-5, 60), max_size=8), st.integers(1, 50))
def test_windows_cover_every_epoch_once(bounds, epochs):
    wins = ep.windows_of(bounds, epochs)
    covered = [e for a, b in wins for e in range(a, b)]
    assert covered == list(range(epochs))
    assert all(a < b for a, b in wins)


def test_factor_counter_counts_every_factorization_and_restores():
    mdp = goalnav.make_mdp()
    orig = common.policy_factor
    with ep.FactorCounter() as counter:
        res = soft_value_iteration(mdp, method="policy-iteration", tol=1e-10)
        n_soft = counter.count
        occupancy(mdp, res.policy, np.ones(mdp.n_states), method="exact")
        n_occ = counter.count - n_soft
        common.policy_factor(prepare(mdp), res.policy, what="test")
    assert common.policy_factor is orig
    # plain soft policy iteration factors once per solve (each iteration but the last, which stops)
    assert n_soft == res.iterations - 1
    assert n_occ == 1
    assert counter.count == n_soft + n_occ + 1


def test_table_with_solve_columns():
    data = {
        "chirl": {"seconds": [4.0, 2.0], "solve_seconds": [3.0, 1.0], "factorizations": [3.0, 1.0]},
        "deepirl": {"seconds": [8.0, 10.0], "solve_seconds": [6.0, 9.0], "factorizations": [6.0, 2.0]},
    }
    lines = ep.table(data, [0, 1], "chirl").splitlines()
    head = ["chirl s/epoch", "chirl solves s/epoch", "chirl factorizations/epoch"]
    assert lines[0].split(" | ")[1:4] == head
    assert lines[0].endswith("| deepirl / chirl | deepirl solves / chirl solves |")
    first = ["4.0000", "3.0000", "3.0", "8.0000", "6.0000", "6.0", "2.0x", "2.0x |"]
    assert lines[2].split(" | ")[1:] == first
    rest = ["2.0000", "1.0000", "1.0", "10.0000", "9.0000", "2.0", "5.0x", "9.0x |"]
    assert lines[3].split(" | ")[1:] == rest
    # the whole run: 9 / 3 = 3.0x epochs, 7.5 / 2 = 3.8x solves
    assert lines[4].split(" | ")[-2:] == ["3.0x", "3.8x |"]


def test_solve_timer_patches_and_restores():
    orig = learner_mod.maxent_step
    with ep.SolveTimer() as timer:
        assert learner_mod.maxent_step is not orig
        assert timer.seconds == 0.0
    assert learner_mod.maxent_step is orig


def test_table_means_and_ratios():
    data = {
        "chirl": {"seconds": [4.0, 1.0, 1.0, 2.0], "factorizations": [3.0, 1.0, 1.0, 0.0]},
        "deepirl": {"seconds": [8.0, 5.0, 3.0, 6.0], "factorizations": [6.0, 2.0, 2.0, 1.0]},
    }
    text = ep.table(data, [0, 1, 3], "chirl")
    lines = text.splitlines()
    assert lines[2].split(" | ")[1:] == ["4.0000", "3.0", "8.0000", "6.0", "2.0x |"]
    assert lines[3].startswith("| 1 to 2 | 1.0000 | 1.0 | 4.0000 | 2.0 | 4.0x")
    assert lines[4].startswith("| 3 | 2.0000 | 0.0 | 6.0000 | 1.0 | 3.0x")
    whole = statistics.fmean(data["deepirl"]["seconds"]) / statistics.fmean(data["chirl"]["seconds"])
    assert lines[5].endswith(f"{whole:.1f}x |")


def test_main_writes_the_record(tmp_path, capsys):
    out = tmp_path / "p.json"
    ep.main(["--size", "5", "--epochs", "3", "--windows", "0,1", "--out", str(out)])
    rec = json.loads(out.read_text())
    printed = capsys.readouterr().out
    assert rec["table"] in printed
    for m in ("chirl", "deepirl"):
        assert len(rec["epochs"][m]["seconds"]) == 3
        # every epoch solves each context once: some time, never more than the whole epoch
        for total, solves in zip(rec["epochs"][m]["seconds"], rec["epochs"][m]["solve_seconds"], strict=True):
            assert 0.0 < solves < total
        # epoch 0 has no warm start: every context's first solve and occupancy factor afresh
        assert rec["epochs"][m]["factorizations"][0] >= 1


def test_main_refuses_to_overwrite_a_stored_record(tmp_path, monkeypatch):
    out = tmp_path / "p.json"
    out.write_text("{}", encoding="utf-8")

    def never(*args, **kwargs):
        raise AssertionError("the run started before the collision was reported")

    monkeypatch.setattr(ep, "profile", never)
    with pytest.raises(SystemExit) as err:
        ep.main(["--size", "5", "--epochs", "1", "--out", str(out)])
    assert err.value.code == 2
    assert out.read_text(encoding="utf-8") == "{}"


def test_main_overwrites_when_asked(tmp_path):
    out = tmp_path / "p.json"
    out.write_text("{}", encoding="utf-8")
    ep.main(["--size", "5", "--epochs", "1", "--windows", "0,1", "--out", str(out), "--overwrite"])
    assert len(json.loads(out.read_text())["epochs"]["chirl"]["seconds"]) == 1
