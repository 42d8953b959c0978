"""The ``chirl`` command line: ``chirl train`` JSON, output directory, errors, end-to-end EVD bounds."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import numpy as np
import pytest

from chirl import CHIRL, Demonstrations
from chirl.cli import main
from chirl.tasks import make_task
from chirl.training import NULL_METHODS, train

REQUIRED = {"evd", "evd_random", "success_rate", "seconds_per_epoch", "epochs"}


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_train_json_keys(capsys):
    code, out, _ = run(
        capsys, "train", "goalnav", "--trajectories", "6", "--epochs", "4", "--episodes", "20", "--json"
    )
    assert code == 0
    lines = out.strip().splitlines()
    assert len(lines) == 1  # one JSON object, nothing else on stdout
    r = json.loads(lines[0])
    assert REQUIRED <= set(r)
    assert r["epochs"] == 4 and r["method"] == "chirl" and r["trajectories"] == 6 and r["episodes"] == 20
    assert r["evd_random"] > 0 and 0.0 <= r["success_rate"] <= 1.0 and r["seconds_per_epoch"] > 0
    assert r["evd_fraction"] == pytest.approx(r["evd"] / r["evd_random"])
    assert (r["lr"], r["l1"], r["l2"]) == (1e-2, 1e-3, 0.8)  # the paper's GoalNav hyper-parameters
    # the same run again gives the same numbers (seeded data, network and episodes)
    _, out2, _ = run(
        capsys, "train", "goalnav", "--trajectories", "6", "--epochs", "4", "--episodes", "20", "--json"
    )
    r2 = json.loads(out2)
    for k in ("evd", "success_rate", "final_nll", "n_pairs"):
        assert r2[k] == r[k]


def test_train_text_report(capsys):
    code, out, _ = run(
        capsys,
        "train",
        "goalnav",
        "--trajectories",
        "4",
        "--epochs",
        "2",
        "--episodes",
        "5",
        "--method",
        "maxent",
        "--lr",
        "0.05",
    )
    assert code == 0
    assert "chirl train goalnav --method maxent" in out and "EVD" in out and "success rate" in out


def test_train_out_directory_and_resume(tmp_path, capsys):
    out = tmp_path / "run"
    code, text, _ = run(
        capsys,
        "train",
        "goalnav",
        "--trajectories",
        "6",
        "--epochs",
        "5",
        "--episodes",
        "10",
        "--method",
        "hirl",
        "--eval-every",
        "2",
        "--json",
        "--out",
        str(out),
    )
    assert code == 0
    r = json.loads(text)
    assert json.loads((out / "result.json").read_text())["evd"] == r["evd"]
    rows = list(csv.DictReader(open(out / "history.csv")))
    assert [int(x["epoch"]) for x in rows] == [1, 2, 3, 4, 5]
    assert rows[1]["evd"] != "" and rows[0]["evd"] == ""  # evaluated every 2 epochs
    hist = json.loads((out / "history.json").read_text())
    assert len(hist) == 5 and hist[-1]["nll"] == pytest.approx(float(rows[-1]["nll"]))
    demos = Demonstrations.load(out / "demonstrations.npz")
    assert demos.n_pairs() == r["n_pairs"]
    # the checkpoint resumes with the same learner class
    from chirl.baselines import HIRL

    task = make_task("goalnav")
    learner = HIRL.resume(out / "checkpoint", task.problems("abstract"), demos)
    assert learner.epoch == 5 and isinstance(learner, CHIRL)
    np.testing.assert_allclose([h.loss for h in learner.history], [float(x["loss"]) for x in rows])


def test_train_errors(capsys):
    code, _, err = run(capsys, "train", "taxi", "--map-seed", "3", "--epochs", "1")
    assert code == 2 and "task 'taxi' has no option map_seed" in err
    code, _, err = run(capsys, "train", "goalnav", "--trajectories", "0")
    assert code == 2 and "trajectories must be an int >= 1; got 0" in err
    with pytest.raises(SystemExit):
        main(["train", "goalnav", "--method", "gail"])
    with pytest.raises(SystemExit):
        main(["train", "chess"])
    with pytest.raises(ValueError, match="unknown method 'gail'"):
        train("goalnav", method="gail")
    code, _, err = run(capsys, "train", "goalnav", "--epochs", "1", "--device", "bogus")
    assert code == 2 and "'bogus' is not a torch device" in err
    code, _, err = run(capsys, "train", "goalnav", "--epochs", "1", "--device", "cuda:7")
    assert code == 2 and "cuda:7" in err
    code, _, err = run(capsys, "train", "goalnav", "--epochs", "1", "--out", "/proc/chirl-out")
    assert code == 2 and "not a writable directory" in err


@pytest.mark.parametrize("method", list(NULL_METHODS))
def test_null_rows_carry_the_usual_keys(capsys, method):
    code, out, _ = run(
        capsys, "train", "goalnav", "--method", method, "--trajectories", "4", "--episodes", "40", "--json"
    )
    assert code == 0
    r = json.loads(out)
    assert REQUIRED <= set(r) and r["method"] == method and r["epochs"] == 0
    # GoalNav is leak-free: a reward that learns nothing scores exactly the random policy
    assert r["evd"] == pytest.approx(r["evd_random"], rel=1e-9) and r["evd_fraction"] == pytest.approx(1.0)
    assert (r["constant"] is None) == (method == "random")


def test_console_script_prints_clean_json():
    cmd = [
        sys.executable,
        "-c",
        "import sys; from chirl.cli import main; sys.exit(main())",
        "train",
        "goalnav",
        "--trajectories",
        "4",
        "--epochs",
        "2",
        "--episodes",
        "5",
        "--json",
    ]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300, check=False)
    assert res.returncode == 0, res.stderr
    assert REQUIRED <= set(json.loads(res.stdout))


def test_jctnav_train_uses_its_hyperparameters():
    r = train("jctnav", trajectories=6, epochs=2, episodes=6, domain_options={"size": 17})
    assert (r["lr"], r["l1"]) == (5e-2, 2.0) and r["contexts"] == 6 and r["epochs"] == 2


# ---- end to end: recorded EVD bounds at small epoch counts ------------------------------------------
@pytest.mark.slow
def test_goalnav_end_to_end_evd_bound():
    r = train("goalnav", method="chirl", trajectories=32, epochs=40, seed=0, episodes=100)
    # recorded: evd_fraction 2e-11 (seed 0), 1.4e-4 (seed 1), 4e-4 (seed 2); success 1.0
    assert r["evd_fraction"] <= 0.05 and r["success_rate"] >= 0.99


@pytest.mark.slow
def test_taxi_end_to_end_evd_bound():
    r = train("taxi", method="chirl", trajectories=64, epochs=100, seed=0, episodes=100)
    # recorded: evd_fraction 0.27 up to epoch 50, 0.002 at 70, 0.0 from 90 on; success 1.0 (seeds 0, 1)
    assert r["evd_fraction"] <= 0.05 and r["success_rate"] >= 0.99
    assert r["contexts"] == 10 and r["leaf_states"]["Get/Nav(R)"] == 25


def test_train_one_context_per_epoch_and_heldout(tmp_path, capsys):
    """``--contexts-per-epoch 1`` is Algorithm 1's sampling; ``--heldout`` scores fresh trajectories."""
    out = tmp_path / "run"
    argv = ["train", "goalnav", "--trajectories", "8", "--epochs", "6", "--episodes", "0", "--json"]
    code, text, _ = run(capsys, *argv, "--contexts-per-epoch", "1", "--heldout", "4", "--out", str(out))
    assert code == 0
    r = json.loads(text)
    assert r["heldout_pairs"] > 0 and r["heldout_nll"] > 0
    task = make_task("goalnav")
    learner = CHIRL.resume(
        out / "checkpoint", task.problems("abstract"), Demonstrations.load(out / "demonstrations.npz")
    )
    assert learner.config["contexts_per_epoch"] == 1
    assert [len(h.contexts) for h in learner.history] == [1] * 6
    assert len({h.contexts for h in learner.history}) > 1  # sampled, not always the same context
    code, text, _ = run(capsys, *argv)
    assert code == 0 and json.loads(text)["heldout_nll"] is None  # none asked for


@pytest.mark.parametrize("compiled", [0.5, 3.0])
def test_train_says_when_it_compiled(capsys, monkeypatch, compiled):
    # a first run (empty numba cache) says how long it compiled; a warm run says nothing
    from hmdp._jit import COMPILE_NOTE, CompileClock

    monkeypatch.setattr(CompileClock, "seconds", lambda self: compiled)
    code, _, err = run(
        capsys, "train", "goalnav", "--trajectories", "2", "--epochs", "1", "--episodes", "5", "--json"
    )
    assert code == 0
    assert (COMPILE_NOTE in err) == (compiled > 2.0)
    if compiled > 2.0:
        assert "3.0 s of this run" in err
