"""QA report fixes: checkpoints across learners, seeds, options, demonstrations the model cannot produce.

Each test reproduces one finding of the QA report (resuming with the wrong learner class, plot
formats, unchecked seeds, errors that were not chirl's, demonstrations the model cannot produce,
``from_arrays`` on task-graph leaves, and the minor warts of its item 11) and pins the message.
The warehouse domain is the tutorial's (docs/chirl.md sections 1-3 and 5).
"""

from __future__ import annotations

import json
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import scipy.sparse as sp

from chirl import (
    CHIRL,
    CheckpointError,
    CHIRLError,
    CHIRLTypeError,
    ConfigError,
    ContextHierarchy,
    DemonstrationError,
    Demonstrations,
    LeafProblem,
    flat_problems,
    taskgraph_problems,
)
from chirl.baselines import HIRL, IndependentReward, LinearReward, MaxEntIRL
from chirl.bench import Cell, plan_cells, run_sweep
from chirl.bench._cli import main as bench_main
from chirl.cli import main as chirl_main
from chirl.tasks import GoalNavTask, JctNavTask, TaskCache, TaxiTask
from chirl.training import train
from hmdp import SMDP, FactoredSpace, TabularMDP
from hmdp.execution import execute
from hmdp.solvers import solve_hierarchy
from hmdp.taskgraph import ParameterizedSubtask, Subtask, TaskGraph
from tests._chirl_helpers import goalnav_demos, goalnav_hierarchy, goalnav_problems, taxi_hierarchy

TASKS = TaskCache()
G = 0.9

# ---- the tutorial's warehouse (docs/chirl.md) -------------------------------------------------------
CELL = {"A": (0, 0), "B": (0, 3), "dock": (3, 1)}
MOVES = {"north": (-1, 0), "south": (1, 0), "east": (0, 1), "west": (0, -1)}


def _warehouse() -> SimpleWarehouse:
    space = FactoredSpace([("row", 4), ("col", 4), ("item", ["A", "B", "robot", "dock"])])

    def step(s: Any, a: str) -> list[tuple[float, Any, float]]:
        if a in MOVES:
            dr, dc = MOVES[a]
            r, c = min(max(s.row + dr, 0), 3), min(max(s.col + dc, 0), 3)
            return [(1.0, s.replace(row=r, col=c), -1.0)]
        here = (s.row, s.col)
        if a == "grab" and s.item in ("A", "B") and here == CELL[s.item]:
            return [(1.0, s.replace(item="robot"), -1.0)]
        if a == "drop" and s.item == "robot" and here == CELL["dock"]:
            return [(1.0, s.replace(item="dock"), 10.0)]
        return [(1.0, s, -5.0)]

    start = np.array([s.item in ("A", "B") for s in space.states()], dtype=float)
    mdp = TabularMDP.from_step(
        space,
        [*MOVES, "grab", "drop"],
        step,
        0.95,
        terminal=lambda s: s.item == "dock",
        initial=start / start.sum(),
    )
    go = ParameterizedSubtask(
        "Go",
        parameter=("target", list(CELL)),
        children=list(MOVES),
        terminates=lambda s, t: (s.row, s.col) == CELL[t],
        abstraction=["row", "col"],
    )
    fetch = Subtask(
        "Fetch",
        children=["grab", go],
        terminates=lambda s: s.item not in ("A", "B"),
        abstraction=["row", "col", "item"],
    )
    deliver = Subtask(
        "Deliver", children=["drop", go], terminates=lambda s: s.item != "robot", abstraction=["row", "col"]
    )
    graph = TaskGraph(mdp, Subtask("Root", children=[fetch, deliver], terminates=lambda s: False))
    expert = solve_hierarchy(graph)
    hierarchy = ContextHierarchy.from_taskgraph(graph)

    def features(subtask: Any, states: np.ndarray) -> np.ndarray:
        codes = space.decode(states)
        cols = []
        for j, name in enumerate(space.names):
            size = space.variable(name).size
            block = np.zeros((len(states), size + 1))
            if name in subtask.abstraction:
                block[np.arange(len(states)), codes[:, j]] = 1.0
            else:
                block[:, size] = 1.0
            cols.append(block)
        return np.concatenate(cols, axis=1)

    problems = taskgraph_problems(graph, features, hierarchy=hierarchy, solution=expert)
    episodes = [execute(graph, expert.policy, rng=i) for i in range(6)]
    return SimpleWarehouse(graph, hierarchy, problems, episodes)


class SimpleWarehouse:
    """The warehouse's task graph, hierarchy, leaf problems and six expert episodes."""

    def __init__(self, graph: Any, hierarchy: ContextHierarchy, problems: list[Any], episodes: list[Any]):
        self.graph, self.hierarchy, self.problems, self.episodes = graph, hierarchy, problems, episodes

    def stacks(self, i: int) -> tuple[list[Any], list[str], list[tuple[str, ...]]]:
        ep = self.episodes[i]
        return list(ep.states), list(ep.actions), [tuple(k) for k in ep.stacks]


@pytest.fixture(scope="module")
def wh() -> SimpleWarehouse:
    return _warehouse()


@pytest.fixture(scope="module")
def wh_demos(wh: SimpleWarehouse) -> Demonstrations:
    return Demonstrations.from_episodes(wh.hierarchy, wh.episodes, wh.problems)


@pytest.fixture(scope="module")
def nav() -> tuple[ContextHierarchy, list[Any]]:
    """The tutorial's section 5: three targets on a deterministic 4x4 grid, flat leaf problems."""
    cells = FactoredSpace([("row", 4), ("col", 4)])

    def move(s: Any, a: str) -> list[tuple[float, Any, float]]:
        dr, dc = MOVES[a]
        return [(1.0, (min(max(s.row + dr, 0), 3), min(max(s.col + dc, 0), 3)), 0.0)]

    mdp = TabularMDP.from_step(cells, list(MOVES), move, 0.95)
    targets = ContextHierarchy({"target": ["A", "B", "dock"]})
    goal = {f"target({t})": np.array([(s.row, s.col) == CELL[t] for s in cells.states()]) for t in CELL}
    return targets, flat_problems(targets, mdp, np.eye(16), terminal=goal)


@pytest.fixture(scope="module")
def goalnav() -> tuple[list[Any], Demonstrations]:
    h = goalnav_hierarchy()
    probs = goalnav_problems(h)
    return probs, goalnav_demos(h, probs, n_per_context=2, seed=0)


def run_cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = chirl_main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


# ---- 1. resuming with the wrong learner class ---------------------------------------------------------
def test_resume_refuses_another_learners_checkpoint(
    wh: SimpleWarehouse, wh_demos: Demonstrations, tmp_path: Path
):
    CHIRL(wh.problems, wh_demos, seed=0, eval_every=0).fit(1, progress=False, checkpoint=tmp_path / "chirl")
    HIRL(wh.problems, wh_demos, seed=0, eval_every=0).fit(1, progress=False, checkpoint=tmp_path / "hirl")
    meta = json.loads((tmp_path / "hirl" / "meta.json").read_text())
    assert meta["learner"] == "chirl.baselines.HIRL"
    assert meta["model"] == "chirl.baselines.IndependentReward"
    cases = [
        (
            HIRL,
            "chirl",
            r"written by chirl\._learner\.CHIRL, not chirl\.baselines\.HIRL: resume it with CHIRL",
        ),
        (
            MaxEntIRL,
            "hirl",
            r"written by chirl\.baselines\.HIRL, not chirl\.baselines\.MaxEntIRL: resume it with HIRL",
        ),
        (
            CHIRL,
            "hirl",
            r"written by chirl\.baselines\.HIRL, not chirl\._learner\.CHIRL: resume it with HIRL\.resume",
        ),
    ]
    for cls, d, match in cases:
        with pytest.raises(CheckpointError, match=match):
            cls.resume(tmp_path / d, wh.problems, wh_demos)
    assert HIRL.resume(tmp_path / "hirl", wh.problems, wh_demos).epoch == 1


def _strip(ckpt: Path, *keys: str) -> None:
    """Make ``ckpt`` look written by an earlier chirl: ``meta.json`` without ``keys``."""
    meta = json.loads((ckpt / "meta.json").read_text())
    for k in keys:
        del meta[k]
    (ckpt / "meta.json").write_text(json.dumps(meta))


def test_old_checkpoint_of_another_learner_is_a_checkpoint_error(goalnav: Any, tmp_path: Path):
    """Without the recorded class, load_state_dict's RuntimeError becomes a CheckpointError with a hint."""
    probs, demos = goalnav
    CHIRL(probs, demos, seed=0, eval_every=0).fit(1, progress=False, checkpoint=tmp_path / "c")
    _strip(tmp_path / "c", "learner", "model")
    with pytest.raises(
        CheckpointError,
        match=r"reward model state does not fit the IndependentReward of HIRL: .*resume it with",
    ) as info:
        HIRL.resume(tmp_path / "c", probs, demos)
    assert isinstance(info.value.__cause__, RuntimeError)
    assert CHIRL.resume(tmp_path / "c", probs, demos).epoch == 1  # the right class still resumes it


def test_resume_refuses_another_reward_model_class(goalnav: Any, tmp_path: Path):
    probs, demos = goalnav
    h, d = demos.hierarchy, probs[0].features.shape[1]
    CHIRL(probs, demos, LinearReward(h, d, seed=0), eval_every=0).fit(1, progress=False, checkpoint=tmp_path)
    with pytest.raises(
        ConfigError, match=r"custom reward model: pass reward_model= \(a freshly built .*LinearReward"
    ):
        CHIRL.resume(tmp_path, probs, demos)
    with pytest.raises(
        CheckpointError, match=r"holds the state of a chirl\.baselines\.LinearReward reward model"
    ):
        CHIRL.resume(tmp_path, probs, demos, IndependentReward(h, d, seed=0))
    assert CHIRL.resume(tmp_path, probs, demos, LinearReward(h, d, seed=1)).epoch == 1


# ---- 2. chirl plot --formats --------------------------------------------------------------------------
def _plot_cell(cell: Cell) -> dict[str, Any]:
    return {
        "evd": 1.0 / cell.trajectories,
        "evd_random": 10.0,
        "seconds_per_epoch": 0.01,
        "epochs": cell.epochs,
    }


@pytest.fixture(scope="module")
def sweep(tmp_path_factory: pytest.TempPathFactory) -> Path:
    pytest.importorskip("matplotlib")
    out = tmp_path_factory.mktemp("sweep") / "goalnav"
    run_sweep(plan_cells("goalnav", ["chirl", "hirl"], [1, 2], 2, 3), out, _plot_cell, progress=False)
    return out


def test_plot_formats_are_checked_before_anything_is_written(sweep: Path, tmp_path: Path, capsys: Any):
    from chirl.plots import PlotError, plot_results

    for fmts, match in (
        (["png", "bmpx"], r"unknown figure format\(s\) 'bmpx'; matplotlib writes: .*png"),
        ([], "give at least one figure format"),
        ([" "], "empty figure format"),
    ):
        with pytest.raises(PlotError, match=match):
            plot_results([sweep], tmp_path / "figs", formats=fmts)
    assert not (tmp_path / "figs").exists()  # not even tables.md
    for spec, match in (("bmpx", "unknown figure format"), ("", "give at least one figure format")):
        code, _, err = run_cli(capsys, "plot", str(sweep), "--out", str(tmp_path / "cli"), "--formats", spec)
        assert code == 2 and f"chirl plot: error: {match}" in err and "Traceback" not in err
    assert not (tmp_path / "cli").exists()
    written = plot_results([sweep], tmp_path / "ok", formats=["PNG", "png"])
    assert sorted(p.name for p in written) == ["figure4.png", "tables.md"]


# ---- 3. seeds ---------------------------------------------------------------------------------------
def test_check_seed():
    from chirl._learner import SEED_MAX, check_seed

    assert check_seed(0) == 0 and check_seed(SEED_MAX) == 2**64 - 1
    assert check_seed(np.uint64(2**64 - 1)) == 2**64 - 1 and check_seed(np.int32(7)) == 7
    for bad in (-1, 2**64, 2**70):
        with pytest.raises(ConfigError, match=r"seed must be an int in \[0, 2\*\*64 - 1\]"):
            check_seed(bad)
    for bad in (1.5, "a", "0", True, None, np.float64(1.0)):
        with pytest.raises(CHIRLTypeError, match=r"seed must be an int in \[0, 2\*\*64 - 1\]; got"):
            check_seed(bad)


def test_learners_and_train_check_the_seed(goalnav: Any, capsys: Any):
    probs, demos = goalnav
    for cls in (CHIRL, HIRL, MaxEntIRL):
        with pytest.raises(ConfigError, match=r"seed must be an int in \[0, 2\*\*64 - 1\].*got -1"):
            cls(probs, demos, seed=-1)
        with pytest.raises(ConfigError, match="seed must be an int"):
            cls(probs, demos, seed=2**70)
        with pytest.raises(CHIRLTypeError, match=r"seed must be an int.*got 1\.5 \(float\)"):
            cls(probs, demos, seed=1.5)
        with pytest.raises(CHIRLTypeError, match=r"got 'a' \(str\)"):
            cls(probs, demos, seed="a")
    assert CHIRL(probs, demos, seed=2**64 - 1, eval_every=0).config["seed"] == 2**64 - 1
    for seed, cls in ((-1, ConfigError), (2**70, ConfigError), (1.5, CHIRLTypeError), ("0", CHIRLTypeError)):
        with pytest.raises(cls, match="seed must be an int"):
            train("goalnav", trajectories=1, epochs=1, seed=seed, episodes=0, tasks=TASKS)
    with pytest.raises(ConfigError, match="seed must be an int"):  # a null row too
        train("goalnav", method="random", trajectories=1, seed=-1, episodes=0, tasks=TASKS)
    code, _, err = run_cli(capsys, "train", "goalnav", "--trajectories", "1", "--epochs", "1", "--seed", "-1")
    assert code == 2 and "chirl train: error: seed must be an int in [0, 2**64 - 1]" in err


# ---- 4. errors that were not chirl's ------------------------------------------------------------------
def test_model_and_solver_options_are_checked_at_construction(goalnav: Any):
    probs, demos = goalnav
    cases: list[tuple[type, dict[str, Any], str]] = [
        (
            CHIRL,
            {"model_options": {"banana": 1}},
            r"model_options: 'banana' is not an argument of ModularReward; arguments: .*width",
        ),
        (HIRL, {"model_options": {"banana": 1}}, r"'banana' is not an argument of IndependentReward"),
        (MaxEntIRL, {"model_options": {"hidden": (4,)}}, r"'hidden' is not an argument of LinearReward"),
        (CHIRL, {"model_options": {"seed": 3}}, r"model_options: 'seed' cannot be given here"),
        (HIRL, {"model_options": {"device": "cpu"}}, r"model_options: 'device' cannot be given here"),
        (CHIRL, {"model_options": {"activation": "nope"}}, r"unknown activation 'nope'"),
        (
            CHIRL,
            {"model_options": {"width": "wide"}},
            r"cannot build the reward model ModularReward from model_options",
        ),
        (
            CHIRL,
            {"solver_options": {"foo": 1}},
            r"solver_options: 'foo' is not an argument of soft_value_iteration",
        ),
        (
            CHIRL,
            {"solver_options": {"tol": -1}},
            r"solver_options: 'tol' must be a finite number >= 0; got -1",
        ),
        (CHIRL, {"solver_options": {"max_iter": 0}}, r"'max_iter' must be an int >= 1; got 0"),
        (CHIRL, {"solver_options": {"method": "newton"}}, r"'method' must be one of 'value-iteration'"),
        (CHIRL, {"solver_options": {"temperature": 0.0}}, r"'temperature' must be a finite number > 0"),
        (CHIRL, {"solver_options": {"n_threads": 0}}, r"'n_threads' must be None or an int in \[1, "),
        (CHIRL, {"solver_options": {"values0": None}}, r"'values0' cannot be given here: warm starts"),
        (
            HIRL,
            {"solver_options": {"horizon": 3}},
            r"'horizon' cannot be given here: the MaxEnt step is infinite",
        ),
    ]
    for cls, kw, match in cases:
        with pytest.raises(ConfigError, match=match):
            cls(probs, demos, eval_every=0, **kw)
    with pytest.raises(CHIRLTypeError, match="solver_options must be a mapping"):
        CHIRL(probs, demos, solver_options=[("tol", 1e-6)])  # type: ignore[arg-type]  # the error under test
    ok = CHIRL(probs, demos, eval_every=0, solver_options={"tol": 1e-6, "max_iter": 500, "n_threads": 1})
    assert ok.step().converged


def test_flat_problems_checks_its_tables(nav: Any):
    targets, probs = nav
    mdp_problem = probs[0]
    mdp = TabularMDP.from_arrays(np.ones((4, 16, 16)) / 16, np.zeros((16, 4)), 0.9)
    feats = mdp_problem.features
    with pytest.raises(ConfigError, match=r"terminal\['target\(A\)'\] must have shape \(16,\).*got \(15,\)"):
        flat_problems(targets, mdp, feats, terminal={"target(A)": np.zeros(15, bool)})
    with pytest.raises(ConfigError, match=r"terminal\['target\(B\)'\] must be True/False .*got 2 at state 3"):
        flat_problems(targets, mdp, feats, terminal={"target(B)": np.array([0, 0, 0, 2] + [0] * 12)})
    with pytest.raises(CHIRLTypeError, match=r"terminal\['target\(A\)'\] must be a bool array; got dtype"):
        flat_problems(targets, mdp, feats, terminal={"target(A)": np.zeros(16)})
    with pytest.raises(ConfigError, match=r"true_rewards\['target\(A\)'\] is nan at state 0"):
        flat_problems(targets, mdp, feats, true_rewards={"target(A)": np.full(16, np.nan)})
    with pytest.raises(ConfigError, match=r"initial\['target\(dock\)'\] must have shape \(16,\)"):
        flat_problems(targets, mdp, feats, initial={"target(dock)": np.ones(4)})
    assert len(flat_problems(targets, mdp, feats, terminal={"target(A)": np.eye(16, dtype=int)[0]})) == 3


def test_from_segments_weights_that_are_not_numbers(nav: Any):
    targets, probs = nav
    for w in (["x"], [["a"]], [object()]):
        with pytest.raises(
            DemonstrationError, match=r"trajectory 0, step 0: weights of the segment .* must be numbers"
        ):
            Demonstrations.from_segments(
                targets, [("target(A)", [5, 6], ["east"])], problems=probs, weights=w
            )


def test_fit_refuses_a_checkpoint_path_that_is_a_file(goalnav: Any, tmp_path: Path):
    probs, demos = goalnav
    learner = CHIRL(probs, demos, eval_every=0)
    f = tmp_path / "ckpt"
    f.write_text("not a directory")
    with pytest.raises(
        CheckpointError, match=r"is an existing file, not a directory: .*CHIRL\.resume\(directory"
    ):
        learner.fit(2, progress=False, checkpoint=f)
    assert learner.epoch == 0  # refused before any epoch
    with pytest.raises(CheckpointError, match="is an existing file"):
        learner.save(f)
    with pytest.raises(CheckpointError, match="cannot create the directory"):
        learner.save(f / "below")


# ---- 5. demonstrations the model cannot produce -------------------------------------------------------
def test_a_teleport_is_refused_by_validate_and_by_the_learner(nav: Any):
    targets, probs = nav
    match = (
        r"trajectory 0, step 1: action 'east' at leaf state 5 cannot lead to leaf state 15 in context "
        r"'target\(B\)' \(probability 0 under its leaf model, which reaches leaf states 6 from there\)"
    )
    with pytest.raises(DemonstrationError, match=match):  # construction runs the check
        Demonstrations.from_arrays(targets, [([4, 5, 15], ["east", "east"], ["target(B)"] * 2)], probs)
    d = Demonstrations.from_segments(targets, [("target(B)", [4, 5, 15], [2, 2])])  # unchecked: no leaves
    with pytest.raises(DemonstrationError, match=match):
        d.validate(probs)
    with pytest.raises(DemonstrationError, match=match):
        CHIRL(probs, d)
    fine = Demonstrations.from_arrays(targets, [([4, 5, 6], ["east", "east"], ["target(B)"] * 2)], probs)
    fine.validate(probs)
    learner = CHIRL(probs, fine, eval_every=0)
    with pytest.raises(DemonstrationError, match="cannot lead to leaf state 15"):
        learner.nll(d)  # held-out demonstrations are checked too


def test_weighted_segments_are_expected_counts_and_skip_the_dynamics_check(nav: Any):
    targets, probs = nav
    d = Demonstrations.from_segments(targets, [("target(B)", [0, 15], [2])], problems=probs, weights=[[0.5]])
    d.validate(probs)  # an E-step's macro pairs repeat their start state: their next state is no data
    with pytest.raises(DemonstrationError, match="cannot lead to leaf state 15"):
        Demonstrations.from_segments(targets, [("target(B)", [0, 15], [2])], problems=probs)
    plain = Demonstrations.from_segments(targets, [("target(B)", [0, 15], [2])])
    with pytest.raises(DemonstrationError, match="cannot lead to leaf state 15"):
        plain.validate(probs)


def test_a_call_that_returns_where_its_subtask_has_not_terminated(wh: SimpleWarehouse):
    """The QA repro: a Go(B) call that walks to shelf A and 'returns' there; and a call cut short."""
    states, actions, stacks = wh.stacks(0)
    go_a = ("Root", "Fetch", "Go(A)")
    assert go_a in stacks
    relabelled = [("Root", "Fetch", "Go(B)") if k == go_a else k for k in stacks]
    with pytest.raises(
        DemonstrationError,
        match=r"trajectory 0, step \d+: the call of subtask 'Go\(B\)' \(context 'Fetch/Go\(B\)', called "
        r"at step \d+\) returns to its caller at state State\(row=0, col=0, item='A'\) \(leaf state 0\), "
        r"where it has not terminated",
    ):
        Demonstrations.from_stacks(wh.hierarchy, [(states, actions, relabelled)], wh.problems)
    # the last Go(A) move relabelled as a Go(B) call: Go(A) returns one cell early
    last = max(t for t, k in enumerate(stacks) if k == go_a)
    cut = [("Root", "Fetch", "Go(B)") if t == last else k for t, k in enumerate(stacks)]
    with pytest.raises(
        DemonstrationError, match=r"the call of subtask 'Go\(A\)'.* where it has not terminated"
    ):
        Demonstrations.from_stacks(wh.hierarchy, [(states, actions, cut)], wh.problems)
    # an episode truncated inside a call ends there: that is no return
    t = last - 1
    d = Demonstrations.from_stacks(wh.hierarchy, [(states[: t + 1], actions[:t], stacks[:t])], wh.problems)
    d.validate(wh.problems)
    assert d.n_pairs() > 0


def _return_problems(h: ContextHierarchy, get_active_at_2: bool) -> list[LeafProblem]:
    """Get/Nav(R) walks north on 0..3 (3 its target); flat 2 ends Get (or not); Put puts down at 2."""
    W = np.zeros((4 * 2, 4))
    for x in range(3):
        W[x * 2 + 0, x + 1] = G  # north
        W[x * 2 + 1, max(x - 1, 0)] = G  # south
    nav = SMDP.from_arrays(sp.csr_matrix(W), np.zeros((4, 2)), terminal=np.array([0, 0, 0, 1], bool))
    Wg = np.zeros((2 * 2, 2))
    Wg[0 * 2 + 1, 1] = 0.7  # Nav(R) from "far" ends Get
    Wg[0 * 2 + 0, 0] = G
    get = SMDP.from_arrays(sp.csr_matrix(Wg), np.zeros((2, 2)), terminal=np.array([False, True]))
    Wp = np.zeros((2, 2))
    Wp[0, 1] = G
    put = SMDP.from_arrays(sp.csr_matrix(Wp), np.zeros((2, 1)), terminal=np.array([False, True]))
    get_map = np.array([0, 0, 0 if get_active_at_2 else 1, 1])
    return [
        LeafProblem(h.context("Get/Nav(R)"), nav, np.eye(4), ("north", "south"), state_map=np.arange(4)),
        LeafProblem(h.context("Get"), get, np.eye(2), ("pickup", "Nav(R)"), state_map=get_map),
        LeafProblem(h.context("Put"), put, np.eye(2), ("putdown",), state_map=np.array([-1, -1, 0, 1])),
    ]


def test_a_child_ended_by_its_callers_termination_is_a_return():
    """MAXQ pops every frame below a terminated one: the child need not be terminal where it returns."""
    h = taxi_hierarchy()
    nav, put = ("Root", "Get", "Nav(R)"), ("Root", "Put")
    traj = ([0, 1, 2, 3], ["north", "north", "putdown"], [nav, nav, put])
    # Nav(R) stops at 2 (not its target 3) because Get terminates there: accepted
    d = Demonstrations.from_stacks(h, [traj], _return_problems(h, get_active_at_2=False))
    assert [s.context.label for s in d] == ["Get", "Get/Nav(R)", "Put"]
    d.validate(_return_problems(h, get_active_at_2=False))
    # the same steps where Get goes on at 2: Nav(R) returned before reaching its target
    with pytest.raises(
        DemonstrationError,
        match=r"trajectory 0, step 2: the call of context 'Get/Nav\(R\)' .*returns to its caller at state 2 "
        r"\(leaf state 2\), where it has not terminated",
    ):
        Demonstrations.from_stacks(
            h,
            [([0, 1, 2, 3], ["north", "north", "pickup"], [nav, nav, ("Root", "Get")])],
            _return_problems(h, get_active_at_2=True),
        )


def test_every_demonstration_the_repo_generates_is_possible(wh: SimpleWarehouse, wh_demos: Demonstrations):
    wh_demos.validate(wh.problems)
    # max_steps=8 truncates every Taxi episode inside a Nav call: a parent's last macro pair has no return
    for task in (TaxiTask(), TaxiTask(max_steps=8), GoalNavTask(), JctNavTask(size=17)):
        trajs = task.expert_trajectories(6, 0)
        for kind in ("abstract", "full", "flat"):
            task.demonstrations(trajs, kind).validate(task.problems(kind))
    # and a corrupted one is not: the first step of Taxi's first Nav call sent where its move cannot go
    task = TaxiTask()
    probs = {p.context: p for p in task.problems("abstract")}
    d = task.demonstrations(task.expert_trajectories(1, 0), "abstract")
    seg = next(s for s in d if s.context.label.startswith("Get/Nav") and len(s) >= 2)
    m = probs[seg.context].model
    row = m.weight_matrix()[int(seg.states[0]) * m.n_actions + int(seg.actions[0])].toarray().ravel()
    seg.states.setflags(write=True)
    seg.states[1] = int(np.flatnonzero((row == 0) & ~m.terminal)[0])
    with pytest.raises(
        DemonstrationError, match=r"trajectory 0, step 0: action '\w+' at leaf state \d+ cannot lead"
    ):
        d.validate(list(probs.values()))


def test_the_dynamics_check_is_vectorised(nav: Any):
    """100,000 steps of flat demonstrations are validated in well under a second on one core."""
    targets, probs = nav
    rng = np.random.default_rng(0)
    names = list(MOVES)
    trajs = []
    for _ in range(1000):
        x, steps, acts = 0, [0], []
        for _ in range(100):  # wander without reaching dock (3, 1): east/west on row 0 only
            a = int(rng.integers(2)) + 2  # east or west
            x = min(max(x + (1 if a == 2 else -1), 0), 3)
            steps.append(x)
            acts.append(names[a])
        trajs.append((steps, acts, ["target(dock)"] * 100))
    d = Demonstrations.from_arrays(targets, trajs, probs)
    assert d.n_pairs() == 100_000
    t0 = time.perf_counter()
    d.validate(probs)
    assert time.perf_counter() - t0 < 2.0
    with pytest.raises(
        DemonstrationError, match=r"trajectory 1000, step 0: action 'east' at leaf state 0 cannot"
    ):
        Demonstrations.from_arrays(targets, [*trajs, ([0, 2], ["east"], ["target(dock)"])], probs)
    t0 = time.perf_counter()
    Demonstrations.from_arrays(targets, trajs, probs)  # construction runs the same check
    assert time.perf_counter() - t0 < 2.0


# ---- 6. from_arrays on task-graph leaves --------------------------------------------------------------
def test_from_arrays_refuses_task_graph_leaves(wh: SimpleWarehouse):
    ep = wh.episodes[0]
    trajs = [(list(ep.states), list(ep.actions), ["/".join(k[1:]) for k in ep.stacks])]
    match = (
        r"trajectory 0, step 0: context 'Fetch/Go\(\w+\)' is a task-graph leaf \(subtask 'Go\(\w+\)', "
        r"call path Root/Fetch/Go\(\w+\)\): per-step context labels do not record the decisions of the "
        r"subtasks above it.*Demonstrations\.from_stacks"
    )
    with pytest.raises(DemonstrationError, match=match):
        Demonstrations.from_arrays(wh.hierarchy, trajs, wh.problems)
    from chirl._demos import ImitationTrajectory

    obs = np.array([s.index for s in ep.states])
    acts = [str(a) for a in ep.actions]
    with pytest.raises(DemonstrationError, match="is a task-graph leaf"):
        Demonstrations.from_imitation(
            wh.hierarchy,
            [ImitationTrajectory(obs, np.array(acts), None, True)],
            wh.problems,
            labels=[trajs[0][2]],
        )
    full = Demonstrations.from_stacks(wh.hierarchy, [wh.stacks(0)], wh.problems)
    assert full.n_pairs("Fetch") > 0  # the parent's decisions, which per-step labels lose


# ---- 7. minor ---------------------------------------------------------------------------------------
def test_resume_refuses_other_demonstrations(goalnav: Any, tmp_path: Path):
    probs, demos = goalnav
    learner = CHIRL(probs, demos, seed=0, eval_every=0)
    learner.fit(2, progress=False, checkpoint=tmp_path / "c")
    other = demos.subset([0, 1])
    with pytest.raises(
        CheckpointError, match=r"was trained on other demonstrations \(digest [0-9a-f]{16}\.\.\., these"
    ):
        CHIRL.resume(tmp_path / "c", probs, other)
    demos.save(tmp_path / "d.npz")
    assert CHIRL.resume(tmp_path / "c", probs, Demonstrations.load(tmp_path / "d.npz")).epoch == 2
    assert demos.digest() == Demonstrations.load(tmp_path / "d.npz").digest() != other.digest()
    _strip(tmp_path / "c", "demonstrations")
    with pytest.warns(UserWarning, match="records no digest of its demonstrations"):
        assert CHIRL.resume(tmp_path / "c", probs, other).epoch == 2  # an old checkpoint: unchecked


def test_save_and_load_take_the_same_name(goalnav: Any, tmp_path: Path):
    _, demos = goalnav
    demos.save(tmp_path / "demos")  # numpy appends .npz, as hmdp.io's savers
    assert (tmp_path / "demos.npz").exists()
    for name in (tmp_path / "demos", str(tmp_path / "demos"), tmp_path / "demos.npz"):
        assert Demonstrations.load(name).digest() == demos.digest()
    with pytest.raises(FileNotFoundError):
        Demonstrations.load(tmp_path / "missing")


def test_subset_refuses_bad_indices(goalnav: Any):
    _, demos = goalnav
    n = demos.n_trajectories
    with pytest.raises(
        DemonstrationError, match=rf"subset: trajectory 99 \(position 1\) is out of range \[0, {n}\)"
    ):
        demos.subset([0, 99])
    with pytest.raises(DemonstrationError, match=r"trajectory -1 \(position 0\) is out of range"):
        demos.subset([-1])
    with pytest.raises(DemonstrationError, match=r"subset: trajectory 1 is given twice \(positions 0, 1\)"):
        demos.subset([1, 1])
    with pytest.raises(CHIRLTypeError, match=r"subset: trajectory indices must be ints; got '0'"):
        demos.subset(["0"])  # type: ignore[list-item]  # the error under test
    sub = demos.subset([np.int64(2), 0])
    assert sub.n_trajectories == 2 and {s.trajectory for s in sub} == {0, 1}


def test_train_checks_the_rates_of_every_method(capsys: Any):
    for method in ("random", "constant-flat", "chirl"):
        with pytest.raises(ConfigError, match=r"lr must be a finite number > 0; got -5"):
            train("goalnav", method=method, trajectories=1, epochs=1, lr=-5, episodes=0, tasks=TASKS)
    with pytest.raises(ConfigError, match=r"lr must be a finite number > 0; got 0"):
        train("goalnav", method="random", trajectories=1, lr=0, episodes=0, tasks=TASKS)
    with pytest.raises(ConfigError, match=r"l2 must be a finite number >= 0; got nan"):
        train("goalnav", method="random", trajectories=1, l2=float("nan"), episodes=0, tasks=TASKS)
    with pytest.raises(CHIRLTypeError, match=r"l1 must be a number; got '1'"):
        train("goalnav", method="random", trajectories=1, l1="1", episodes=0, tasks=TASKS)  # type: ignore[arg-type]
    code, _, err = run_cli(
        capsys, "train", "goalnav", "--method", "random", "--lr", "-5", "--trajectories", "1"
    )
    assert code == 2 and "chirl train: error: lr must be a finite number > 0; got -5.0" in err


def test_train_and_bench_both_need_an_epoch(capsys: Any, tmp_path: Path):
    code, _, err = run_cli(capsys, "train", "goalnav", "--trajectories", "1", "--epochs", "0")
    assert code == 2 and "chirl train: error: --epochs must be >= 1; got 0" in err
    code, _, err = run_cli(
        capsys, "bench", "goalnav", "--methods", "chirl", "--epochs", "0", "--out", str(tmp_path)
    )
    assert code == 2 and "chirl bench: error: epochs must be >= 1; got 0" in err


def _bench_cell(cell: Cell) -> dict[str, Any]:
    return {"evd": 0.0, "seconds_per_epoch": 0.0, "epochs": cell.epochs}


def test_bench_tuned_refuses_methods_it_has_no_values_for(tmp_path: Path, capsys: Any):
    from chirl.bench._tune import _FORMAT

    chosen = tmp_path / "tune" / "chosen.json"
    chosen.parent.mkdir()
    chosen.write_text(json.dumps({"format": _FORMAT, "domain": "goalnav", "chosen": {"chirl": {"lr": 0.02}}}))
    argv = ["goalnav", "--trajectories", "1", "--repeats", "1", "--epochs", "1", "--no-progress"]
    argv += ["--tuned", str(tmp_path / "tune"), "--cell", "tests.test_chirl_qa_learner:_bench_cell"]
    rc = bench_main([*argv, "--methods", "chirl,hirl,maxent,random", "--out", str(tmp_path / "a")])
    err = capsys.readouterr().err
    assert rc == 2
    assert f"--tuned '{tmp_path / 'tune'}' has no chosen values for hirl, maxent (it holds chirl)" in err
    assert not (tmp_path / "a").exists()
    assert (
        bench_main([*argv, "--methods", "chirl,random", "--out", str(tmp_path / "b")]) == 0
    )  # null rows need none


def test_every_new_error_is_a_chirl_error():
    from chirl._learner import check_seed

    for cls in (CheckpointError, ConfigError, CHIRLTypeError, DemonstrationError):
        assert issubclass(cls, CHIRLError)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert check_seed(np.int64(5)) == 5


@pytest.mark.parametrize("bad", [-1, 2**64])
def test_task_and_evaluation_rngs_go_through_the_seed_check(bad):
    from chirl._errors import ConfigError
    from chirl.tasks._base import rng_of

    with pytest.raises(ConfigError, match=r"rng must be an int in \[0, 2\*\*64 - 1\]"):
        rng_of(bad)
    assert rng_of(7).integers(1 << 30) == np.random.default_rng(7).integers(1 << 30)
