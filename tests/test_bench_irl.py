"""benchmarks/irl.py: our MaxEnt IRL iteration equals imitation 1.0.1's MCE IRL, number for number.

Oracles: ``tests/data/imitation_mce_irl_grid3.json`` (imitation's own numbers on a 3 x 3 slippery
grid, written by ``benchmarks/irl.py --write-fixture`` from ``.venv-imitation``), a dense numpy
reference of imitation's algorithm (``benchmarks/gridworld.py``), and dense linear solves for the
discounted form. When ``.venv-imitation`` exists, imitation is also run live on a fresh grid.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))

import gridworld as gw  # noqa: E402
import irl  # noqa: E402

FIXTURE = Path(__file__).resolve().parent / "data" / "imitation_mce_irl_grid3.json"


def _fixture() -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    f = json.loads(FIXTURE.read_text())
    assert f["versions"]["imitation"] == "1.0.1"
    inputs = {k: np.asarray(v) for k, v in f["inputs"].items()}
    outputs = {k: np.asarray(v) for k, v in f["imitation"].items()}
    return inputs, outputs


def _grid(inputs: dict[str, np.ndarray]) -> gw.GridWorld:
    grid = gw.make_grid(int(inputs["n"]), slip=float(inputs["slip"]), horizon=int(inputs["horizon"]))
    np.testing.assert_array_equal(grid.reward, inputs["reward"])
    np.testing.assert_array_equal(grid.initial, inputs["initial"])
    return grid


def _first_iteration(grid: gw.GridWorld, data: dict[str, np.ndarray], *, discounted: bool) -> irl.OurLearner:
    learner = irl.OurLearner(grid, data, discounted=discounted)
    learner.step()
    return learner


# ---- the shared gridworld --------------------------------------------------------------------------
def test_gridworld_model() -> None:
    grid = gw.make_grid(4, slip=0.2)
    T = gw.dense_transitions(grid)
    np.testing.assert_allclose(T.sum(axis=2), 1.0)
    # from the top-left corner, north: blocked (stay) with 0.8, east with 0.1, west blocked (stay) 0.1
    np.testing.assert_allclose(T[0, 0, [0, 1]], [0.9, 0.1])
    # from the centre cell (1, 1) = 5, east: 6 with 0.8, north 1 and south 9 with 0.1 each
    np.testing.assert_allclose(T[5, 2, [6, 1, 9]], [0.8, 0.1, 0.1])
    assert grid.reward[-1] == 1.0 and grid.reward[0] == 0.0
    assert grid.horizon == 16
    s1, a1 = gw.sample_demonstrations(grid, 5, seed=3)
    s2, a2 = gw.sample_demonstrations(grid, 5, seed=3)
    np.testing.assert_array_equal(s1, s2)
    np.testing.assert_array_equal(a1, a2)
    assert s1.shape == (5, 17) and a1.shape == (5, 16)
    # every recorded transition has positive probability
    assert (T[s1[:, :-1], a1, s1[:, 1:]] > 0).all()
    # EVD of the true reward is 0; of a flipped reward it is positive
    assert gw.evd_finite(T, grid.reward, grid.reward, grid.horizon, grid.initial) == pytest.approx(
        0.0, abs=1e-12
    )
    assert gw.evd_finite(T, grid.reward, -grid.reward, grid.horizon, grid.initial) > 1.0
    assert gw.evd_discounted(T, grid.reward, grid.reward, 0.9, grid.initial) == pytest.approx(0.0, abs=1e-9)


def test_dense_reference_equals_imitation_fixture() -> None:
    inputs, im = _fixture()
    grid = _grid(inputs)
    T = gw.dense_transitions(grid)
    r = inputs["init_weight"] + inputs["init_bias"][0]
    V, _, pi = gw.soft_vi_fh(T, r, grid.horizon)
    D, Dcum = gw.occupancy_fh(T, pi, grid.initial)
    np.testing.assert_allclose(V, im["V"], atol=1e-12)
    np.testing.assert_allclose(pi, im["pi"], atol=1e-12)
    np.testing.assert_allclose(D, im["D"], atol=1e-12)
    np.testing.assert_allclose(Dcum, im["Dcum"], atol=1e-12)


# ---- ours, finite horizon, against imitation's numbers ------------------------------------------------
def test_ours_finite_horizon_equals_imitation_fixture() -> None:
    inputs, im = _fixture()
    grid = _grid(inputs)
    learner = _first_iteration(grid, inputs, discounted=False)
    last = learner.last
    np.testing.assert_allclose(last["V0"], im["V"][0], atol=1e-10)
    np.testing.assert_allclose(last["pi0"], im["pi"][0], atol=1e-10)
    np.testing.assert_allclose(last["Dcum"], im["Dcum"], atol=1e-10)
    np.testing.assert_allclose(last["demo_om"], im["demo_om"], atol=1e-12)
    np.testing.assert_allclose(last["grad_weight"], im["grad_weight"], atol=1e-10)
    np.testing.assert_allclose(last["grad_bias"], im["grad_bias"], atol=1e-10)
    # every time step of the backward pass, too
    from hmdp.solvers import soft_value_iteration

    soft = soft_value_iteration(learner.model, rewards=last["r0"], horizon=grid.horizon)
    np.testing.assert_allclose(soft.values, im["V"], atol=1e-10)
    np.testing.assert_allclose(soft.policy, im["pi"], atol=1e-10)
    # the same Adam trajectory: the learned reward after the fixture's iterations. The bias's gradient
    # is a sum of roundoff (sum_s Dcum - mu_D = 0 exactly in exact arithmetic), which Adam divides by
    # sqrt(v) + 1e-8: a difference of 1e-15 there moves every reward by about lr * 1e-15 / 1e-8.
    for _ in range(int(inputs["iterations"]) - 1):
        learner.step()
    np.testing.assert_allclose(learner.reward(), im["learned_reward"], atol=1e-6)


def test_ours_finite_horizon_equals_dense_reference_random_reward() -> None:
    grid = gw.make_grid(5, slip=0.3, horizon=9, seed=4)
    states, actions = gw.sample_demonstrations(grid, 6, seed=5)
    rng = np.random.default_rng(6)
    data = {
        "demo_states": states,
        "demo_actions": actions,
        "init_weight": rng.normal(0.0, 1.0, grid.n_states),
        "init_bias": np.array([0.3]),
        "lr": np.array(0.05),
    }
    last = _first_iteration(grid, data, discounted=False).last
    T = gw.dense_transitions(grid)
    r = data["init_weight"] + 0.3
    V, _, pi = gw.soft_vi_fh(T, r, grid.horizon)
    _, Dcum = gw.occupancy_fh(T, pi, grid.initial)
    mu_D = np.bincount(states.reshape(-1), minlength=grid.n_states) / states.shape[0]
    np.testing.assert_allclose(last["V0"], V[0], atol=1e-10)
    np.testing.assert_allclose(last["pi0"], pi[0], atol=1e-10)
    np.testing.assert_allclose(last["Dcum"], Dcum, atol=1e-10)
    np.testing.assert_allclose(last["grad_weight"], Dcum - mu_D, atol=1e-10)
    assert last["grad_bias"][0] == pytest.approx((Dcum - mu_D).sum(), abs=1e-10)


# ---- ours, discounted, against dense linear algebra ------------------------------------------------
def test_ours_discounted_equals_dense_reference() -> None:
    grid = gw.make_grid(4, slip=0.2, horizon=10, seed=2)
    states, actions = gw.sample_demonstrations(grid, 7, seed=8)
    rng = np.random.default_rng(9)
    data = {
        "demo_states": states,
        "demo_actions": actions,
        "init_weight": rng.normal(0.0, 0.5, grid.n_states),
        "init_bias": np.zeros(1),
        "lr": np.array(0.05),
    }
    last = _first_iteration(grid, data, discounted=True).last
    g = irl.GAMMA
    T = gw.dense_transitions(grid)
    S = grid.n_states
    r = data["init_weight"]
    V = np.zeros(S)
    for _ in range(20_000):  # the soft Bellman fixed point, by plain iteration (contraction g)
        Q = r[:, None] + g * (T @ V)
        m = Q.max(axis=1)
        V_new = m + np.log(np.exp(Q - m[:, None]).sum(axis=1))
        if np.max(np.abs(V_new - V)) < 1e-13:
            break
        V = V_new
    pi = np.exp(r[:, None] + g * (T @ V_new) - V_new[:, None])
    np.testing.assert_allclose(last["V0"], V_new, atol=1e-5)  # ours stops at tol 1e-6
    np.testing.assert_allclose(last["pi0"], pi, atol=1e-5)
    # mu_R = nu_D (I - P_pi)^-1 with nu_D(s) = sum_t [1{s_t = s} - W(s_t, a_t, s)] / N, W = g T
    N = states.shape[0]
    s_t, a_t = states[:, :-1].reshape(-1), actions.reshape(-1)
    mu_D = np.bincount(s_t, minlength=S) / N
    nu_D = mu_D - g * T[s_t, a_t].sum(axis=0) / N
    P_pi = g * np.einsum("sa,sap->sp", last["pi0"], T)
    mu_R = np.linalg.solve((np.eye(S) - P_pi).T, nu_D)
    np.testing.assert_allclose(last["Dcum"], mu_R, atol=1e-7)
    np.testing.assert_allclose(last["grad_weight"], mu_R - mu_D, atol=1e-7)


# ---- imitation itself, live, when its virtual environment is here ----------------------------------
# CI does not build .venv-imitation: imitation pins gymnasium 0.29 and needs a second torch install
# in its own environment, several minutes and about a GiB beside the suite's ten-minute budget. The
# recorded oracle above (tests/data/imitation_mce_irl_grid3.json, imitation's own numbers) is what CI
# checks; `python benchmarks/irl.py` creates the environment, and this test then runs imitation live.
@pytest.mark.slow
@pytest.mark.skipif(
    not (irl.IMITATION_VENV / "bin" / "python").exists(),
    reason="no .venv-imitation (CI checks the recorded oracle instead; benchmarks/irl.py creates it)",
)
def test_ours_equals_imitation_live(tmp_path: Path) -> None:
    data_path = tmp_path / "grid.npz"
    grid = irl.write_problem(data_path, 4, trajectories=5, iterations=2, lr=0.1, seed=11)
    out = tmp_path / "imitation.npz"
    cmd = [str(irl.IMITATION_VENV / "bin" / "python"), str(irl.IMITATION_SIDE)]
    cmd += ["--data", str(data_path), "--out", str(out), "--component-repeats", "1"]
    subprocess.run(cmd, check=True, env=irl.thread_env(1), capture_output=True)
    im = dict(np.load(out))
    _, data = irl.load_problem(data_path)
    learner = _first_iteration(grid, data, discounted=False)
    assert irl.cross_check(learner.last, im) < 1e-10
    learner.step()
    np.testing.assert_allclose(learner.reward(), im["learned_reward"], atol=1e-6)  # see the fixture test
