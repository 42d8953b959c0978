"""chirl tune: grid plans, selection on held-out NLL only, its files, and ``chirl bench --tuned``.

The selection is tested with :func:`tune_cell`, a deterministic cell function whose held-out NLL and
EVD are closed forms of the point (the oracle; the EVD is made to disagree with the NLL so that a
selection on the true reward would choose another point). The held-out NLL of the real learner is
checked against a dense soft value iteration.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from chirl import CHIRL
from chirl._maxent import state_reward_model
from chirl.bench import BenchError, Cell, load_tuned, parse_grid, plan_cells, summarize_tune, tune
from chirl.bench._cli import main as bench_main
from chirl.cli import main as chirl_main
from chirl.training import train
from tests._chirl_helpers import goalnav_demos, goalnav_hierarchy, goalnav_problems
from tests.reference import soft_values

TUNE_CELL = "tests.test_tune:tune_cell"


def oracle_nll(lr: float, l1: float, repeat: int) -> float:
    """Held-out NLL of a point in tune_cell: least at lr = 0.01, l1 = 0.1."""
    return (math.log10(lr) + 2.0) ** 2 + abs(l1 - 0.1) + 0.01 * repeat


def tune_cell(cell: Cell) -> dict[str, Any]:
    """Deterministic stand-in for training: closed-form held-out NLL, an EVD that prefers lr = 1."""
    o = dict(cell.options)
    if o.get("fail_lr") == o["lr"]:
        raise RuntimeError("planned failure")
    nll = oracle_nll(o["lr"], o.get("l1", 0.1), cell.repeat)
    if o.get("nan_lr") == o["lr"] and cell.repeat == 1:
        nll = math.nan
    return {"evd": abs(o["lr"] - 1.0), "seconds_per_epoch": 1e-3, "epochs": cell.epochs, "heldout_nll": nll}


GRID = {"lr": [1e-3, 1e-2, 1e-1, 1.0], "l1": [1e-3, 0.1, 2.0]}


def test_parse_grid() -> None:
    assert parse_grid(["lr=1e-3,1e-2", "l1=0.1"]) == {"lr": [1e-3, 1e-2], "l1": [0.1]}
    for bad, match in [
        (["lr"], "KEY=V1"),
        (["gamma=0.9"], "not tunable"),
        (["lr=1", "lr=2"], "given twice"),
        (["lr=1,x"], "not a number"),
        (["lr=-1"], ">= 0"),
        (["lr=nan"], "finite"),
        (["lr=1,1"], "repeats"),
        ([], "at least one"),
    ]:
        with pytest.raises(BenchError, match=match):
            parse_grid(bad)


def test_search_chooses_the_least_heldout_nll_not_the_evd(tmp_path: Path) -> None:
    res = tune(
        "goalnav", ["chirl", "hirl"], GRID, tmp_path, repeats=2, epochs=3, cell_fn=TUNE_CELL, progress=False
    )
    assert res.chosen == {"chirl": {"lr": 1e-2, "l1": 0.1}, "hirl": {"lr": 1e-2, "l1": 0.1}}
    pts = {(p.method, p.params["lr"], p.params["l1"]): p for p in res.points}
    assert len(pts) == 2 * 12
    p = pts[("chirl", 1.0, 2.0)]
    want = [oracle_nll(1.0, 2.0, r) for r in (0, 1)]
    assert p.heldout_nll == pytest.approx(np.mean(want))
    assert p.heldout_nll_sd == pytest.approx(np.std(want, ddof=1))
    assert p.evd == 0.0 and p.repeats == 2 and p.eligible  # the best EVD, not chosen
    with open(tmp_path / "grid.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 24 and sum(int(r["chosen"]) for r in rows) == 2
    chosen_rows = [r for r in rows if r["chosen"] == "1"]
    assert {float(r["lr"]) for r in chosen_rows} == {0.01}
    assert load_tuned(tmp_path, "goalnav") == res.chosen
    doc = json.loads((tmp_path / "chosen.json").read_text())
    assert doc["criterion"] == "heldout_nll" and doc["settings"]["repeats"] == 2
    # resumed: nothing runs again, the same choice
    again = tune(
        "goalnav", ["chirl", "hirl"], GRID, tmp_path, repeats=2, epochs=3, cell_fn=TUNE_CELL, progress=False
    )
    assert again.chosen == res.chosen


def test_points_with_a_nan_or_a_failed_repeat_are_not_eligible(tmp_path: Path) -> None:
    grid = {"lr": [1e-2, 1e-1]}
    res = tune(
        "goalnav",
        ["chirl"],
        grid,
        tmp_path / "nan",
        repeats=2,
        epochs=1,
        options={"nan_lr": 1e-2},
        cell_fn=TUNE_CELL,
        progress=False,
    )
    assert res.chosen == {"chirl": {"lr": 0.1}}
    bad = next(p for p in res.points if p.params["lr"] == 1e-2)
    assert not bad.eligible and bad.repeats == 1 and math.isnan(bad.heldout_nll)
    with pytest.raises(BenchError, match=r"1 cell.*failed"):
        tune(
            "goalnav",
            ["chirl"],
            grid,
            tmp_path / "fail",
            repeats=1,
            epochs=1,
            options={"fail_lr": 0.1},
            cell_fn=TUNE_CELL,
            progress=False,
        )
    assert load_tuned(tmp_path / "fail") == {"chirl": {"lr": 0.01}}  # written before the error


def test_bad_searches_are_refused(tmp_path: Path) -> None:
    with pytest.raises(BenchError, match="learn nothing"):
        tune("goalnav", ["random"], {"lr": [1.0]}, tmp_path, progress=False)
    with pytest.raises(BenchError, match="set by the search"):
        tune("goalnav", ["chirl"], {"lr": [1.0]}, tmp_path, options={"lr": 2}, cell_fn=TUNE_CELL)
    with pytest.raises(BenchError, match="held-out"):
        tune("goalnav", ["chirl"], {"lr": [1.0]}, tmp_path, heldout=0, cell_fn=TUNE_CELL)
    with pytest.raises(BenchError, match="unknown method"):
        tune("goalnav", ["chirl", "nope"], {"lr": [1.0]}, tmp_path, progress=False)
    with pytest.raises(BenchError, match=r"no chosen\.json"):
        load_tuned(tmp_path / "missing")
    (tmp_path / "chosen.json").write_text("{}")
    with pytest.raises(BenchError, match="not a chirl tune result"):
        load_tuned(tmp_path)


def test_summary_ignores_other_rows() -> None:
    assert summarize_tune([], "goalnav", ["chirl"], {"lr": [1.0]}, repeats=1).chosen == {}


def test_bench_tuned_sets_each_methods_values(tmp_path: Path) -> None:
    tune("goalnav", ["chirl"], {"lr": [1e-2, 1.0]}, tmp_path / "t", repeats=1, epochs=1, cell_fn=TUNE_CELL)
    with pytest.raises(BenchError, match="tuned on 'goalnav', not 'taxi'"):
        load_tuned(tmp_path / "t", "taxi")
    out = tmp_path / "sweep"

    def bench(methods: str) -> int:
        argv = ["goalnav", "--methods", methods, "--trajectories", "2", "--repeats", "1", "--epochs", "1"]
        cell = TUNE_CELL.replace("tune_cell", "bench_cell")
        return bench_main(
            [*argv, "--out", str(out), "--tuned", str(tmp_path / "t"), "--cell", cell, "--no-progress"]
        )

    # a learner the search did not tune is refused, not trained on defaults beside tuned ones
    assert bench("chirl,maxent") == 2
    assert not (out / "results.csv").exists()
    assert bench("chirl,random") == 0  # rows that learn nothing take no hyper-parameters
    with open(out / "results.csv", newline="") as f:
        opts = {r["method"]: json.loads(r["options"]) for r in csv.DictReader(f)}
    assert opts == {"chirl": {"lr": 0.01}, "random": {}}
    with pytest.raises(BenchError, match="not among the methods"):
        plan_cells("goalnav", ["chirl"], [1], 1, 1, method_options={"hirl": {"lr": 1.0}})


def bench_cell(cell: Cell) -> dict[str, Any]:
    """A cell of any method, with or without a learning rate."""
    return {"evd": 0.0, "seconds_per_epoch": 0.0, "epochs": cell.epochs}


def test_chirl_tune_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The real training code: finite held-out NLL per point, and the JSON of the chosen values."""
    argv = ["tune", "goalnav", "--method", "chirl", "--grid", "lr=0.01,0.1", "--trajectories", "2"]
    argv += [
        "--heldout",
        "4",
        "--repeats",
        "1",
        "--epochs",
        "3",
        "--out",
        str(tmp_path),
        "--no-progress",
        "--json",
    ]
    assert chirl_main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["chosen"]["chirl"]["lr"] in (0.01, 0.1)
    with open(tmp_path / "grid.csv", newline="") as f:
        nll = [float(r["heldout_nll"]) for r in csv.DictReader(f)]
    assert len(nll) == 2 and all(0 < x < 10 for x in nll)  # finite, per pair (4 moves: log 4 is uniform)
    assert (
        chirl_main(["tune", "goalnav", "--method", "chirl", "--grid", "gamma=1", "--out", str(tmp_path)]) == 2
    )


def test_heldout_nll_is_the_dense_soft_policy_nll() -> None:
    h = goalnav_hierarchy()
    probs = goalnav_problems(h)
    learner = CHIRL(probs, goalnav_demos(h, probs, 2, seed=0), seed=0, lr=0.05)
    learner.fit(5, progress=False)
    held = goalnav_demos(h, probs, 3, seed=1)
    got = learner.nll(held)
    rewards = learner.rewards()
    assert set(got) == set(held.contexts)
    for p in probs:
        m = state_reward_model(p.model, rewards[p.context])
        _, _, pi = soft_values(m, m.rewards, m.terminal_values)
        want = -sum(
            np.log(pi[s, a])
            for seg in held.segments
            if seg.context == p.context
            for s, a in zip(seg.states[: len(seg.actions)], seg.actions, strict=True)
        )
        assert got[p.context] == pytest.approx(want, rel=1e-6)
    assert learner.nll(learner.demonstrations) == pytest.approx(learner.nll())  # scale "sum"


def test_train_heldout_keeps_the_training_data() -> None:
    a = train("goalnav", trajectories=2, epochs=2, episodes=0)
    b = train("goalnav", trajectories=2, epochs=2, episodes=0, heldout=4)
    assert a["final_nll"] == b["final_nll"] and a["evd"] == b["evd"]
    assert a["heldout_nll"] is None  # NaN, as JSON null
    assert b["heldout_pairs"] > 0 and 0 < b["heldout_nll"] < 10
