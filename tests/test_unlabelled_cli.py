"""``chirl train --unlabelled`` and the EM methods of ``chirl bench`` (chirl-em, chirl-em-semi)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from chirl import ConfigError
from chirl.tasks import GoalNavTask, TaskCache
from chirl.training import EM_METHODS, METHODS, train

TASKS = TaskCache()


def run(method="chirl-em", *, n=4, epochs=6, **kw):
    return train("goalnav", method=method, trajectories=n, epochs=epochs, episodes=0, tasks=TASKS, **kw)


def test_em_methods_are_methods():
    assert set(EM_METHODS) <= set(METHODS)
    assert METHODS[:5] == ("chirl", "chirl-noabs", "hirl", "deepirl", "maxent")  # unchanged order


def test_unlabelled_run_reports_em_keys_and_epochs():
    out = run(em_iterations=3)
    assert out["method"] == "chirl-em" and out["labelled"] == 0
    assert out["epochs"] == 6 and out["em_epochs"] == [2, 2, 2] and out["em_iterations"] == 3
    assert len(out["em_loglik"]) == len(out["em_objective"]) == len(out["em_label_accuracy"]) == 4
    assert out["em_loglik_first"] == out["em_loglik"][0] and out["em_loglik_last"] == out["em_loglik"][-1]
    assert out["em_objective"][0] is None  # the uniform start is no point of the reward network
    J = np.array(out["em_objective"][1:])
    assert np.all(np.diff(J) >= -1e-6 * np.abs(J).max())  # generalised EM: J does not decrease
    assert out["label_accuracy"] == out["em_label_accuracy"][-1]
    assert out["label_accuracy_unlabelled"] == out["label_accuracy"]  # no trajectory was labelled
    assert out["label_accuracy"] <= out["label_accuracy_renamed"] <= 1.0
    for key in ("evd", "evd_random", "evd_fraction", "seconds_per_epoch", "final_nll"):
        assert math.isfinite(out[key])
    # the same trajectories as the labelled learner's
    lab = run("chirl")
    assert lab["expert_success"] == out["expert_success"] and lab["evd_random"] == out["evd_random"]
    assert "label_accuracy" not in lab


def test_uniform_start_accuracy_is_the_tie_break():
    """At zero rewards every GoalNav context explains a trajectory equally: the guess is the first."""
    out = run(epochs=0)
    assert out["epochs"] == 0 and out["em_epochs"] == [] and len(out["em_loglik"]) == 1
    tr = GoalNavTask().expert_trajectories(4, 0)
    first = GoalNavTask().hierarchy.contexts[0].label
    hits = sum(lab == first for labs in tr.labels for lab in labs)
    assert out["label_accuracy"] == pytest.approx(hits / tr.n_pairs, abs=1e-12)
    assert out["em_loglik"][0] == pytest.approx(-tr.n_pairs * math.log(4), rel=1e-9)  # 4 moves, uniform


def test_semi_supervised_labels_are_kept():
    out = run("chirl-em-semi", labelled=4, epochs=5, em_iterations=2)
    assert out["method"] == "chirl-em-semi" and out["labelled"] == 4
    assert out["epochs"] == 5 and out["em_epochs"] == [2, 2, 1]  # the supervised start's M-step first
    assert out["label_accuracy"] == 1.0  # every trajectory labelled: the E-step is clamped
    assert out["label_accuracy_unlabelled"] is None  # nothing left to infer
    default = run("chirl-em-semi", n=6, epochs=2, em_iterations=1)
    assert default["labelled"] == 4  # one per GoalNav context


def test_few_epochs_cap_the_iterations():
    out = run(epochs=2, em_iterations=10)
    assert out["epochs"] == 2 and out["em_epochs"] == [1, 1] and out["em_iterations"] == 2


def test_unlabelled_flag_maps_chirl_to_the_em_methods():
    assert run("chirl", unlabelled=True, epochs=1)["method"] == "chirl-em"
    assert run("chirl", unlabelled=True, labelled=2, epochs=1)["method"] == "chirl-em-semi"


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"method": "hirl", "unlabelled": True}, "CHIRL only.*'hirl'"),
        ({"method": "chirl", "labelled": 2}, "labelled is an option of EM"),
        ({"method": "maxent", "em_iterations": 2, "labelled": 1}, "labelled and em_iterations are options"),
        ({"method": "chirl-em", "labelled": 2}, "chirl-em uses no labels"),
        ({"method": "chirl-em-semi", "labelled": 0}, "needs labelled >= 1"),
        ({"method": "chirl-em-semi", "labelled": 9}, "labelled=9 but only 4"),
        ({"method": "chirl-em", "em_iterations": 0}, "em_iterations must be an int >= 1"),
        ({"method": "chirl-em", "unlabelled": "yes"}, "unlabelled must be True or False"),
    ],
)
def test_bad_em_options_are_config_errors(kw, match):
    with pytest.raises(ConfigError, match=match):
        run(**kw)


def test_cli_unlabelled_json(capsys):
    from chirl.cli import main

    argv = ["train", "goalnav", "--trajectories", "4", "--epochs", "4", "--episodes", "0", "--json"]
    assert main([*argv, "--unlabelled", "--labelled", "4", "--em-iterations", "1"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["method"] == "chirl-em-semi" and out["label_accuracy"] == 1.0
    assert out["em_epochs"] == [2, 2] and len(out["em_loglik"]) == 2
    assert main([*argv, "--unlabelled", "--method", "deepirl"]) == 2
    assert "CHIRL only" in capsys.readouterr().err
    assert main([*argv, "--em-iterations", "3"]) == 2
    assert "em_iterations is an option of EM" in capsys.readouterr().err


def test_bench_passes_em_options_to_em_cells_only():
    from chirl.bench import Cell
    from chirl.bench._train import _split, train_cell

    opts = {"labelled": 2, "em_iterations": 2, "episodes": 0}

    def cell(method):
        return Cell(
            domain="goalnav",
            method=method,
            trajectories=4,
            repeat=0,
            seed=0,
            epochs=3,
            size=None,
            options=opts,
        )

    assert _split(cell("chirl"))[1] == {"episodes": 0}
    assert _split(cell("chirl-em"))[1] == {"episodes": 0, "em_iterations": 2}
    assert _split(cell("chirl-em-semi"))[1] == {"episodes": 0, "labelled": 2, "em_iterations": 2}
    res = train_cell(cell("chirl-em-semi"))
    assert res.epochs == 3  # the bench checks it against the cell's
    assert res.extra["labelled"] == 2 and 0.0 <= res.extra["label_accuracy"] <= 1.0


@pytest.mark.slow
def test_taxi_em_recovers_the_call_stacks():
    """Taxi's termination predicates fix the stacks: EM labels every step right from no label."""
    out = train(
        "taxi", method="chirl-em", trajectories=8, epochs=20, em_iterations=2, episodes=20, tasks=TASKS
    )
    assert out["label_accuracy"] == 1.0 and out["em_label_accuracy"] == [1.0, 1.0, 1.0]
    assert out["em_loglik"][-1] > out["em_loglik"][0]
