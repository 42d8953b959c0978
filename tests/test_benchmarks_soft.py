"""benchmarks/soft_newton.py: its checks, its probe and its output (timings are not tested).

Oracles: a dense numpy soft Bellman fixed point for the values the benchmark compares, scipy's
SuperLU fill computed here from dense ``T`` and ``pi``, and child processes with a known fate
(returns, raises, spins, allocates past the limit) for the probe.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from hmdp.domains import goalnav

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))

import soft_newton as sn  # noqa: E402


def _dense_soft_values(mdp: Any, r: np.ndarray) -> np.ndarray:
    """Soft values of the state reward ``r`` by dense fixed-point iteration (to 1e-13)."""
    S, A = mdp.n_states, mdp.n_actions
    T = mdp.transitions.toarray().reshape(S, A, S)
    v = np.where(mdp.terminal, r, 0.0)
    for _ in range(5000):
        q = r[:, None] + mdp.gamma * T @ v
        q = np.where(mdp.available, q, -np.inf)
        new = np.where(mdp.terminal, r, np.logaddexp.reduce(q, axis=1))
        if np.abs(new - v).max() < 1e-13:
            return new
        v = new
    raise AssertionError("reference did not converge")


def test_solve_matches_dense_reference_on_both_paths() -> None:
    # 100 states: dense LU inside policy iteration; 324 states: sparse SuperLU
    for size in (5, 9):
        m = goalnav.make_mdp(size=size)
        r = np.random.default_rng(size).normal(size=m.n_states) * 0.3
        ref = _dense_soft_values(m, r)
        for method in sn.METHODS:
            np.testing.assert_allclose(sn.solve(m, r, method).values, ref, rtol=0, atol=sn.TOL)


def test_lu_fill_is_superlu_fill_of_the_policy_system() -> None:
    m = goalnav.make_mdp(size=9)
    S, A = m.n_states, m.n_actions
    pi = sn.solve(m, np.zeros(S), "policy-iteration").policy
    T = m.transitions.toarray().reshape(S, A, S)
    P = np.where(m.terminal[:, None], 0.0, np.einsum("sa,sat->st", pi, m.gamma * T))
    M = sp.csc_matrix(np.eye(S) - P)
    lu = spla.splu(sp.csc_matrix(M.T), permc_spec="MMD_AT_PLUS_A")
    fill = sn.lu_fill(m, pi)
    assert fill is not None and fill == pytest.approx((lu.L.nnz + lu.U.nnz - S) / M.nnz, rel=1e-12)
    assert fill >= 1.0
    assert sn.lu_fill(goalnav.make_mdp(size=5), np.full((100, 4), 0.25)) is None  # dense LU there


def _spin() -> None:
    x = 0
    while True:
        x += 1


def _raise() -> None:
    raise ValueError("bad input 42")


def test_probe_reports_what_stopped_the_child() -> None:
    assert sn.probe(lambda: None, 5.0, 1.0) is None
    assert sn.probe(_spin, 0.3, 1.0) == "> 0.3 s CPU (killed)"
    err = sn.probe(_raise, 5.0, 1.0)
    assert err is not None and err.startswith("ValueError: bad input 42")
    big = sn.probe(lambda: np.ones(2**28), 5.0, 0.25)  # 2 GiB under a 0.25 GiB limit
    assert big is not None and big.startswith("MemoryError")


def test_run_case_row_and_markdown() -> None:
    m = goalnav.make_mdp(size=9)
    row = sn.run_case(sn.Case("goalnav-9", m, m.n_states), 1, 30.0, 2.0, probe_above=100)
    vi, pi = row["value-iteration"], row["policy-iteration"]
    assert row["states"] == 324 and row["nnz"] == m.transitions.nnz
    assert row["max_abs_dv"] <= 2 * sn.TOL
    assert pi["cold_iterations"] < vi["cold_iterations"] and pi["warm_iterations"] < vi["warm_iterations"]
    assert row["ratio_cold"] == vi["cold_cpu_s"] / pi["cold_cpu_s"]
    line = sn.markdown_row(row)
    assert line.startswith("| goalnav-9 | 324 |") and line.count("|") == sn.HEADER.split("\n")[0].count("|")


def test_disagreement_fails_loudly(monkeypatch: pytest.MonkeyPatch) -> None:
    solve = sn.solve

    def off(model: Any, r: np.ndarray, method: str, values0: np.ndarray | None = None) -> Any:
        res = solve(model, r, method, values0)
        if method == "policy-iteration":
            object.__setattr__(res, "values", res.values + 3 * sn.TOL)
        return res

    monkeypatch.setattr(sn, "solve", off)
    m = goalnav.make_mdp(size=5)
    with pytest.raises(RuntimeError, match="disagree"):
        sn.run_case(sn.Case("goalnav-5", m, m.n_states), 1, 30.0, 2.0, probe_above=10**9)


def test_skipped_policy_iteration_row(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(sn, "probe", lambda fn, budget, mem: "> 1 s CPU (killed)")
    m = goalnav.make_mdp(size=5)
    row = sn.run_case(sn.Case("goalnav-5", m, m.n_states), 1, 1.0, 1.0, probe_above=10)
    assert "policy-iteration" not in row and "occupancy_cpu_s" not in row
    assert row["occupancy_skipped"] == "> 1 s CPU (killed)"
    assert row["policy_iteration_skipped"].startswith("the single LU of occupancy did not fit")
    line = sn.markdown_row(row)
    assert "not run: > 1 s CPU (killed)" in line and line.count("|") == sn.HEADER.split("\n")[0].count("|")


def test_main_writes_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "soft.json"
    assert sn.main(["--models", "random-1e3", "--repeats", "1", "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    assert [r["model"] for r in data["rows"]] == ["random-1e3"]
    assert data["rows"][0]["states"] == 1000 and data["rows"][0]["max_abs_dv"] <= 2 * sn.TOL
    assert len(data["load_start"]) == 3 and data["versions"]["numpy"] == np.__version__
    printed = capsys.readouterr().out
    assert sn.HEADER in printed and "| random-1e3 | 1000 |" in printed


def test_irl_epochs_strategies_train_alike() -> None:
    # benchmarks/irl_epochs.py: the four solver strategies give the same training run to the
    # solver tolerance (value iteration is the independent reference), and its table has a row each
    import irl_epochs as ie

    row = ie.run("taxi5", "chirl", threads=1, epochs=2, warmup=1, trajectories=4, seed=0)
    assert row["ratio_mean_to_auto"]["auto"] == 1.0
    nll = row["final_nll"]
    assert set(nll) == set(ie.STRATEGIES)
    assert max(nll.values()) - min(nll.values()) <= 1e-6 * (1 + abs(nll["vi"]))
    lines = ie.table([row]).splitlines()
    assert len(lines) == 3 and lines[2].startswith("| taxi5 | chirl | 1 |")
    with pytest.raises(SystemExit):
        ie.main(["--cases", "nope"])
