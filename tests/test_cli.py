"""The hmdp command line: solve output against a dense reference, errors, progress, lazy imports."""

from __future__ import annotations

import argparse
import io
import json
import subprocess
import sys
import time

import numpy as np
import pytest

from hmdp.cli import DOMAINS, _Progress, build_parser, main
from hmdp.domains import goalnav, taxi


def dense_values(mdp, sweeps: int = 5000) -> np.ndarray:
    """Plain value iteration with scipy (independent of hmdp.solvers), to 1e-12."""
    S, A = mdp.n_states, mdp.n_actions
    T = mdp.transitions
    v = np.zeros(S)
    for _ in range(sweeps):
        new = np.where(mdp.terminal, 0.0, (mdp.rewards + mdp.gamma * (T @ v).reshape(S, A)).max(axis=1))
        done = np.abs(new - v).max() < 1e-12
        v = new
        if done:
            break
    return v


def run_json(capsys, *argv: str) -> dict:
    assert main(["solve", *argv, "--json", "--no-progress"]) == 0
    out, err = capsys.readouterr()
    assert err == ""
    assert out.count("\n") == 1  # one JSON object, one line
    return json.loads(out)


@pytest.mark.parametrize(
    ("argv", "build"),
    [
        (["taxi", "--size", "5", "--terminals", "4", "--flat"], lambda: taxi.make()),
        (
            ["taxi", "--size", "6", "--terminals", "3", "--slip", "0.2", "--gamma", "0.9", "--flat"],
            lambda: taxi.make(6, 3, 0.2, gamma=0.9),
        ),
        (["taxi", "--fickle", "--slip", "0.2", "--flat"], lambda: taxi.make(slip=0.2, fickle=True)),
        (["goalnav"], lambda: goalnav.make()),
    ],
)
def test_solve_json_matches_dense_reference(capsys, argv, build):
    r = run_json(capsys, *argv)
    mdp = build().mdp
    v = dense_values(mdp)
    assert r["states"] == mdp.n_states and r["actions"] == mdp.n_actions and r["nnz"] == mdp.transitions.nnz
    assert r["converged"] is True and r["iterations"] > 0 and r["error_bound"] <= 1e-8
    assert r["mean_initial_value"] == pytest.approx(float(mdp.initial @ v), abs=1e-7)
    assert len(r["samples"]) == 5
    for s in r["samples"]:
        assert mdp.initial[s["index"]] > 0
        assert s["value"] == pytest.approx(v[s["index"]], abs=1e-7)
        assert s["state"] == mdp.space.state(s["index"]).as_dict()
        assert s["action"] in mdp.actions
    assert r["build_seconds"] >= 0 and r["solve_seconds"] >= 0
    assert r["solver"] == "value_iteration" and r["method"] == "jacobi"


def test_solve_table(capsys):
    assert main(["solve", "taxi", "--size", "5", "--terminals", "4", "--samples", "2", "--no-progress"]) == 0
    out = capsys.readouterr().out
    for key in (
        "states",
        "actions",
        "nnz",
        "build time",
        "solve time",
        "iterations",
        "converged",
        "mean value over initial",
        "sample start states",
    ):
        assert key in out
    assert "500" in out and "True" in out
    v = dense_values(taxi.make().mdp)
    assert f"{float(taxi.make().mdp.initial @ v):.6f}" in out


def test_options_reach_the_solver(capsys):
    r = run_json(capsys, "taxi", "--flat", "--tol", "1e-3", "--method", "gauss-seidel", "--samples", "0")
    assert r["method"] == "gauss-seidel" and r["tol"] == 1e-3 and r["samples"] == []
    assert r["error_bound"] <= 1e-3
    loose = r["iterations"]
    r = run_json(capsys, "taxi", "--flat", "--tol", "1e-10", "--method", "gauss-seidel")
    assert r["iterations"] >= loose
    with pytest.warns(Warning):
        r = run_json(capsys, "taxi", "--flat", "--size", "10", "--slip", "0.2", "--max-iter", "3")
    assert r["converged"] is False and r["iterations"] == 3


def test_demo_commands(capsys):
    """The two commands `make demo` runs."""
    assert main(["solve", "taxi", "--size", "5", "--terminals", "4"]) == 0
    assert main(["solve", "taxi", "--size", "10", "--terminals", "4", "--slip", "0.2"]) == 0
    out = capsys.readouterr().out
    assert out.count("converged                True") == 2


def test_model_errors_exit_1(capsys):
    assert main(["solve", "taxi", "--size", "3"]) == 1
    assert "hmdp: error: size must be >= 5; got 3" in capsys.readouterr().err
    assert main(["solve", "taxi", "--slip", "1.5"]) == 1
    assert "slip must be a probability in [0, 1]; got 1.5" in capsys.readouterr().err
    assert main(["solve", "goalnav", "--gamma", "1.2"]) == 1
    assert "gamma must lie in [0, 1)" in capsys.readouterr().err


def test_usage_errors_exit_2(capsys):
    for argv in (["solve"], ["solve", "chess"], ["solve", "taxi", "--size", "x"], []):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    assert "solve" in capsys.readouterr().out


def test_parser_structure_is_extensible():
    parser = build_parser()
    a = parser.parse_args(["solve", "taxi", "--size", "7", "--fickle"])
    assert (a.command, a.domain, a.size, a.fickle, a.terminals, a.slip) == ("solve", "taxi", 7, True, 4, 0.0)
    assert set(DOMAINS) >= {"taxi", "goalnav"}
    assert DOMAINS["taxi"].build(a).mdp.n_states == 7 * 7 * 5 * 4 * 2


def test_progress_line_on_a_log_stream(monkeypatch):
    buf = io.StringIO()
    monkeypatch.setattr(sys, "stderr", buf)
    with _Progress("working", enabled=True, delay=0.0, log_every=0.05):
        time.sleep(0.3)
    lines = buf.getvalue().splitlines()
    assert len(lines) >= 2 and all(line.startswith("hmdp: working: ") for line in lines)
    buf.truncate(0)
    with _Progress("quick", enabled=True, delay=5.0):
        pass  # shorter than the delay: nothing shown
    with _Progress("off", enabled=False, delay=0.0):
        time.sleep(0.05)
    assert buf.getvalue().strip("\x00") == ""


def test_progress_line_on_a_terminal(monkeypatch):
    pty = pytest.importorskip("pty")
    fcntl = pytest.importorskip("fcntl")
    import os

    master, slave = pty.openpty()
    fcntl.fcntl(master, fcntl.F_SETFL, os.O_NONBLOCK)
    chunks: list[bytes] = []

    def drain() -> None:
        while True:
            try:
                chunk = os.read(master, 65536)
            except BlockingIOError:  # nothing more for now
                return
            except OSError:  # EIO: the terminal's other end is closed and everything was read
                return
            if not chunk:
                return
            chunks.append(chunk)

    with os.fdopen(slave, "w", buffering=1) as tty:
        monkeypatch.setattr(sys, "stderr", tty)
        with _Progress("solving", enabled=True, delay=0.0, every=0.05):
            # wait for three rewrites rather than a fixed time: on a loaded machine the progress
            # thread may get its first time slice late (generous deadline, normally ~0.15 s)
            deadline = time.monotonic() + 30.0
            while b"".join(chunks).count(b"solving: ") < 3 and time.monotonic() < deadline:
                time.sleep(0.02)
                drain()
        monkeypatch.undo()
    drain()
    data = b"".join(chunks).decode()
    os.close(master)
    frames = data.split("\r")
    assert sum(f.startswith("solving: ") for f in frames) >= 3  # rewritten in place
    assert data.endswith("\r") and frames[-2].strip() == ""  # and erased at the end
    assert "\n" not in data


def test_progress_goes_to_stderr_not_stdout():
    code = (
        "import hmdp.cli as c, time\n"
        "orig = c._Progress.__init__\n"
        "def init(self, what, *, enabled, delay=1.0, every=0.5, log_every=10.0):\n"
        "    orig(self, what, enabled=enabled, delay=0.0, every=every, log_every=0.01)\n"
        "c._Progress.__init__ = init\n"
        "raise SystemExit(c.main(['solve', 'taxi', '--json']))\n"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    json.loads(p.stdout)  # stdout is the JSON object alone
    assert "hmdp: value iteration on 500 states" in p.stderr or "hmdp: building taxi" in p.stderr


def test_solve_path_imports_no_gymnasium_matplotlib_torch():
    code = (
        "import sys\n"
        "from hmdp.cli import main\n"
        "assert main(['solve', 'taxi', '--json', '--no-progress']) == 0\n"
        "bad = [m for m in ('gymnasium', 'matplotlib', 'torch', 'chirl') if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr


def test_python_dash_m_and_console_script():
    p = subprocess.run(
        [sys.executable, "-m", "hmdp", "solve", "goalnav", "--json", "--no-progress"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["domain"] == "goalnav"


@pytest.mark.parametrize("extra", [[], ["--flat"]])
def test_solve_taxi_rules_dietterich_json(capsys, extra):
    r = run_json(capsys, "taxi", "--rules", "dietterich", "--slip", "0.2", *extra)
    assert r["params"]["rules"] == "dietterich" and r["params"]["slip"] == 0.2
    assert r["solver"] == ("value_iteration" if extra else "solve_hierarchy") and r["converged"] is True
    mdp = taxi.make(slip=0.2, rules="dietterich").mdp
    v = dense_values(mdp)
    assert r["mean_initial_value"] == pytest.approx(float(mdp.initial @ v), abs=1e-7)
    for s in r["samples"]:
        assert s["value"] == pytest.approx(v[s["index"]], abs=1e-7)
    assert run_json(capsys, "taxi", "--samples", "0")["params"]["rules"] == "gymnasium"


def test_rules_option_reaches_the_model(capsys):
    parser = build_parser()
    usage = argparse.ArgumentParser()
    DOMAINS["taxi"].add_arguments(usage)
    assert f"--rules {{{','.join(taxi.RULES)}}}" in usage.format_usage()  # the choices are taxi.RULES
    for rules in taxi.RULES:
        a = parser.parse_args(["solve", "taxi", "--size", "6", "--rules", rules])
        got = DOMAINS["taxi"].build(a)
        want = taxi.make(size=6, rules=rules)
        assert got.params == want.params
        np.testing.assert_array_equal(got.mdp.rewards, want.mdp.rewards)
        assert (got.mdp.transitions != want.mdp.transitions).nnz == 0
    assert parser.parse_args(["solve", "taxi"]).rules == "gymnasium"
    assert not np.array_equal(
        taxi.make(size=6).mdp.rewards, taxi.make(size=6, rules="dietterich").mdp.rewards
    )
    assert main(["solve", "taxi", "--rules", "dietterich", "--samples", "1", "--no-progress"]) == 0
    assert "rules=dietterich" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exc:
        main(["solve", "taxi", "--rules", "maxq"])
    assert exc.value.code == 2
    assert "invalid choice: 'maxq'" in capsys.readouterr().err


def test_verbose_is_accepted_after_the_subcommand():
    parser = build_parser()
    for argv in (["-v", "solve", "taxi"], ["solve", "-v", "taxi"], ["solve", "taxi", "--size", "6", "-v"]):
        assert parser.parse_args(argv).verbose is True, argv
    assert parser.parse_args(["graph", "taxi", "--verbose"]).verbose is True
    assert parser.parse_args(["solve", "taxi"]).verbose is False


def test_method_is_refused_for_hierarchical_solves(capsys):
    assert main(["solve", "taxi", "--method", "jacobi", "--json", "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "hmdp: error: --method jacobi applies to flat value iteration only; solve_hierarchy sweeps " in err
    assert "gauss-seidel" in err
    # what the JSON reports is what ran: gauss-seidel, given or not
    assert run_json(capsys, "taxi", "--samples", "0")["method"] == "gauss-seidel"
    assert run_json(capsys, "taxi", "--method", "gauss-seidel", "--samples", "0")["method"] == "gauss-seidel"
    assert run_json(capsys, "goalnav", "--samples", "0")["method"] == "jacobi"  # flat default unchanged


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["taxi", "--samples", "-1"], "--samples must be 0 or more (0 shows none); got -1"),
        (["taxi", "--flat", "--no-abstraction"], "--no-abstraction applies to hierarchical solves only"),
        (["goalnav", "--no-abstraction"], "--no-abstraction applies to hierarchical solves only"),
        (["taxi", "--max-iter", "0"], "--max-iter must be at least 1; got 0"),
        (["goalnav", "--max-iter", "-3"], "--max-iter must be at least 1; got -3"),
    ],
)
def test_options_the_solve_would_ignore_are_refused_before_the_build(capsys, argv, message):
    assert main(["solve", *argv, "--no-progress"]) == 1
    captured = capsys.readouterr()
    assert f"hmdp: error: {message}" in captured.err and "building" not in captured.err
    assert captured.out == ""


def test_closed_stdout_ends_without_a_traceback():
    """`hmdp ... | head`: the reader is gone before we write."""
    p = subprocess.Popen(
        [sys.executable, "-m", "hmdp", "solve", "goalnav", "--json", "--no-progress"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    assert p.stdout is not None and p.stderr is not None
    p.stdout.close()
    err = p.stderr.read().decode()
    assert p.wait(timeout=120) == 141
    assert "Traceback" not in err and "BrokenPipeError" not in err, err
