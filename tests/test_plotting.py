"""hmdp.plotting: the numbers behind the pictures, and the PNGs themselves."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from hmdp import FactoredSpace, ModelError, ModelTypeError, TabularMDP

gym = pytest.importorskip("gymnasium")
pytest.importorskip("matplotlib")

from hmdp import plotting  # noqa: E402

LABELS = {(0, 0): "R", (0, 4): "G", (4, 0): "Y", (4, 3): "B"}


@pytest.fixture(scope="module")
def taxi() -> tuple[TabularMDP, np.ndarray, np.ndarray]:
    mdp = TabularMDP.from_gymnasium(gym.make("Taxi-v4"), gamma=0.95)
    S, A = mdp.n_states, mdp.n_actions
    V = np.zeros(S)
    for _ in range(5000):  # dense reference value iteration
        Q = mdp.rewards + mdp.gamma * (mdp.transitions @ V).reshape(S, A)
        V_new = np.where(mdp.terminal, 0.0, Q.max(axis=1))
        if np.abs(V_new - V).max() < 1e-12:
            break
        V = V_new
    return mdp, V, Q.argmax(axis=1)


def _png_size(path) -> tuple[int, int]:
    data = open(path, "rb").read()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def test_value_grid_slice_and_reductions(taxi) -> None:
    mdp, V, _ = taxi
    sp = mdp.space
    g = plotting.value_grid(mdp, V, fixed={"passenger": "R", "destination": "G"})
    ref = np.array([[V[sp.index((r, c, "R", "G"))] for c in range(5)] for r in range(5)])
    np.testing.assert_array_equal(g, ref)
    full = V.reshape(5, 5, 5, 4)
    np.testing.assert_allclose(plotting.value_grid(mdp, V), full.max(axis=(2, 3)))
    np.testing.assert_allclose(plotting.value_grid(mdp, V, reduce="mean"), full.mean(axis=(2, 3)))
    np.testing.assert_allclose(
        plotting.value_grid(mdp, V, fixed={"destination": "B"}, reduce="min"), full[:, :, :, 3].min(axis=2)
    )
    # NaN leaves states out; a cell without any state is NaN
    W = V.copy()
    W[[sp.index((0, 0, p, d)) for p in sp.variable("passenger").values for d in "RGYB"]] = np.nan
    g = plotting.value_grid(mdp, W)
    assert np.isnan(g[0, 0]) and np.isfinite(g[1:, :]).all()


def test_value_grid_errors(taxi) -> None:
    mdp, V, _ = taxi
    with pytest.raises(ModelError, match="values must have shape"):
        plotting.value_grid(mdp, V[:10])
    with pytest.raises(ModelError, match="reduce must be"):
        plotting.value_grid(mdp, V, reduce="median")
    with pytest.raises(ModelError, match=r"no variable 'x'.*row= and col="):
        plotting.value_grid(mdp, V, row="x")
    with pytest.raises(ModelError, match="unknown value 'Z'"):
        plotting.value_grid(mdp, V, fixed={"passenger": "Z"})
    with pytest.raises(ModelTypeError, match="TabularMDP or a FactoredSpace"):
        plotting.value_grid("taxi", V)  # type: ignore[arg-type]


def test_walls_match_gymnasium_map(taxi) -> None:
    mdp, _, _ = taxi
    desc = gym.make("Taxi-v4").unwrapped.desc.astype(str)
    ref = set()
    for r in range(5):
        for c in range(4):
            if desc[r + 1, 2 * c + 2] == "|":
                ref.add(((r, c), (r, c + 1)))
    assert plotting.grid_walls(mdp) == ref
    assert len(ref) == 6
    rainy = TabularMDP.from_gymnasium(gym.make("Taxi-v4", is_rainy=True), gamma=0.95)
    assert plotting.grid_walls(rainy, fixed={"passenger": "taxi", "destination": "R"}) == ref


def test_plot_values_png_and_image_data(taxi, tmp_path) -> None:
    mdp, V, _ = taxi
    path = tmp_path / "values.png"
    fig = plotting.plot_values(mdp, V, fixed={"passenger": "R", "destination": "G"}, labels=LABELS, path=path)
    w, h = _png_size(path)
    assert 300 <= w <= 1600 and 300 <= h <= 1600
    shown = fig.axes[0].images[0].get_array()
    np.testing.assert_array_equal(
        np.asarray(shown), plotting.value_grid(mdp, V, fixed={"passenger": "R", "destination": "G"})
    )
    texts = {t.get_text() for t in fig.axes[0].texts}
    assert {"R", "G", "Y", "B"} <= texts and f"{V[mdp.space.index((0, 0, 'R', 'G'))]:.3g}" in texts
    # six wall segments drawn as lines
    assert len(fig.axes[0].lines) == 6


def test_plot_policy_arrows_follow_policy(taxi, tmp_path) -> None:
    mdp, V, pi = taxi
    fixed = {"passenger": "taxi", "destination": "B"}
    fig = plotting.plot_policy(mdp, pi, fixed=fixed, values=V, labels=LABELS, path=tmp_path / "pi.png")
    _png_size(tmp_path / "pi.png")
    ax = fig.axes[0]
    q = ax.collections[-1]
    offsets, U, Vv = q.get_offsets(), q.U, q.V
    dirs = {"south": (1, 0), "north": (-1, 0), "east": (0, 1), "west": (0, -1)}
    n_moves = 0
    for (x, y), u, v in zip(offsets, U, Vv, strict=True):
        s = mdp.space.index((int(y), int(x), "taxi", "B"))
        assert dirs[mdp.actions[pi[s]]] == (int(v), int(u))
        n_moves += 1
    # the only non-move in this slice is the dropoff at B, drawn as text
    assert n_moves == 24
    assert "dropoff" in {t.get_text() for t in ax.texts}
    # probabilities and name arrays give the same picture
    probs = np.eye(mdp.n_actions)[pi]
    fig2 = plotting.plot_policy(mdp, probs, fixed=fixed)
    np.testing.assert_array_equal(fig2.axes[0].collections[-1].U, U)
    names = [mdp.actions[a] for a in pi]
    fig3 = plotting.plot_policy(mdp.space, names, fixed=fixed)
    np.testing.assert_array_equal(fig3.axes[0].collections[-1].V, Vv)


def test_plot_policy_errors(taxi) -> None:
    mdp, _, pi = taxi
    with pytest.raises(ModelError, match="needs fixed values for passenger, destination"):
        plotting.plot_policy(mdp, pi)
    with pytest.raises(ModelTypeError, match="needs action names"):
        plotting.plot_policy(mdp.space, pi, fixed={"passenger": "R", "destination": "G"})
    with pytest.raises(ModelError, match="policy must have shape"):
        plotting.plot_policy(mdp, pi[:3], fixed={"passenger": "R", "destination": "G"})


def test_abstract_space_policy_with_children_names(taxi, tmp_path) -> None:
    """A subtask's policy over its abstract (row, col) space, children given by name."""
    mdp, _, _ = taxi
    nav = FactoredSpace([("row", 5), ("col", 5)])
    children = ["north", "south", "east", "west"]
    policy = np.array([1 if r < 4 else 3 for r in range(5) for c in range(5)])  # south, then west
    policy[0] = -1  # the target cell: no choice
    fig = plotting.plot_policy(
        nav, policy, actions=children, walls=mdp, labels=LABELS, path=tmp_path / "nav.png"
    )
    q = fig.axes[0].collections[-1]
    assert len(q.U) == 24
    assert len(fig.axes[0].lines) == 6  # walls read off the flat model


def test_plot_task_graph_from_networkx(tmp_path) -> None:
    import networkx as nx

    G = nx.DiGraph()
    G.add_edges_from(
        [
            ("Root", "Get"),
            ("Root", "Put"),
            ("Get", "pickup"),
            ("Get", "Nav(R)"),
            ("Put", "Nav(R)"),
            ("Put", "dropoff"),
            ("Nav(R)", "north"),
            ("Nav(R)", "south"),
        ]
    )
    fig = plotting.plot_task_graph(G, path=tmp_path / "graph.png")
    _png_size(tmp_path / "graph.png")
    pos = {t.get_text(): t.get_position() for t in fig.axes[0].texts if t.get_text()}  # arrows are empty
    assert set(pos) == set(G.nodes)
    for u, v in G.edges:  # every parent strictly above its children
        assert pos[u][1] > pos[v][1]
    assert pos["north"][1] == pos["pickup"][1] == pos["dropoff"][1]  # primitives share the bottom row


def test_plotting_imports_without_matplotlib() -> None:
    code = (
        "import sys; sys.modules['matplotlib'] = None\n"
        "import numpy as np\n"
        "import hmdp.plotting as P\n"
        "from hmdp import FactoredSpace\n"
        "sp = FactoredSpace([('row', 2), ('col', 2)])\n"
        "print(P.value_grid(sp, np.arange(4.0)).tolist())\n"
        "try:\n"
        "    P.plot_values(sp, np.arange(4.0))\n"
        "except ImportError as e:\n"
        "    print('ImportError:', e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "[[0.0, 1.0], [2.0, 3.0]]" in out.stdout
    assert "ImportError: hmdp.plotting needs matplotlib" in out.stdout, out.stderr


# ---- hierarchical solutions and episodes ------------------------------------------------------------


@pytest.fixture(scope="module")
def solved():
    from hmdp.domains import taxi
    from hmdp.solvers import solve_hierarchy
    from tests._execution_helpers import taxi_graph

    d = taxi.make(size=5, terminals=4)
    g = taxi_graph(d.mdp, dict(d.landmarks))
    return d, g, solve_hierarchy(g)


def test_solution_panels_and_picture(solved, tmp_path) -> None:
    d, _, hs = solved
    panels = plotting.solution_panels(hs, ["Nav(R)", "Get"])
    space, vals = panels["Nav(R)"]
    assert space.names == ("row", "col") and vals.shape == (25,)
    sol = hs.solution("Nav(R)")
    np.testing.assert_array_equal(vals[sol.states], sol.values)
    assert np.isnan(vals[0]) and np.isfinite(np.delete(vals, 0)).all()  # Nav(R) is terminal at R = (0, 0)
    fig = plotting.plot_solution(
        hs,
        subtasks=["Nav(R)", "Get"],
        fixed={"Get": {"passenger": "Y"}},
        walls=d.mdp,
        labels=d.landmarks,
        path=tmp_path / "sol.png",
    )
    _png_size(tmp_path / "sol.png")
    shown = [np.asarray(ax.images[0].get_array()) for ax in fig.axes if ax.images]
    np.testing.assert_array_equal(shown[0], vals.reshape(5, 5))
    gs, gv = panels["Get"]
    np.testing.assert_array_equal(shown[1], plotting.value_grid(gs, gv, fixed={"passenger": "Y"}))
    # the same picture from a saved solution
    from hmdp.io import load_solution, save_solution

    save_solution(hs, tmp_path / "s.npz")
    back = plotting.solution_panels(load_solution(tmp_path / "s.npz"), ["Nav(R)"])
    np.testing.assert_array_equal(back["Nav(R)"][1], vals)
    with pytest.raises(ModelError, match="no subtask solution for 'Nav'"):
        plotting.solution_panels(hs, ["Nav"])


def test_subtask_policy_arrows(solved, tmp_path) -> None:
    d, _, hs = solved
    fig = plotting.plot_subtask_policy(
        hs, "Nav(B)", walls=d.mdp, labels=d.landmarks, path=tmp_path / "nav.png"
    )
    _png_size(tmp_path / "nav.png")
    sol = hs.solution("Nav(B)")
    q = fig.axes[0].collections[-1]
    dirs = {"south": (1, 0), "north": (-1, 0), "east": (0, 1), "west": (0, -1)}
    got = {(int(y), int(x)): (int(v), int(u)) for (x, y), u, v in zip(q.get_offsets(), q.U, q.V, strict=True)}
    space = sol.projection.space
    want = {}
    for i, a in zip(sol.states, sol.policy, strict=True):
        st = space.state(int(i))
        want[(st.row, st.col)] = dirs[sol.children[a]]
    assert got == want and len(got) == 24


def test_episode_path_and_call_stack(solved, tmp_path) -> None:
    from hmdp.execution import execute

    d, g, hs = solved
    ep = execute(g, hs.policy, start_state=(0, 0, "Y", "B"))
    fig = plotting.plot_episode(ep, mdp=d.mdp, labels=d.landmarks, path=tmp_path / "ep.png")
    _png_size(tmp_path / "ep.png")
    ax = fig.axes[0]
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert legend[:4] == ["Nav(Y)", "Get", "Nav(B)", "Put"] and legend[-2:] == ["start", "end"]
    moves = sum(1 for a in ep.actions if a in ("north", "south", "east", "west"))
    arrows = [t for t in ax.texts if not t.get_text() and getattr(t, "arrow_patch", None) is not None]
    assert len(arrows) == moves  # one arrow per move, a star per pickup / dropoff
    assert {t.get_text() for t in ax.texts} >= {"pickup", "dropoff"}
    fig = plotting.plot_call_stack(ep, path=tmp_path / "stack.png")
    _png_size(tmp_path / "stack.png")
    bars = fig.axes[0].collections
    boxes = [b.get_paths()[0].get_extents() for b in bars]
    spans = sorted((round((e.y0 + e.y1) / 2, 9), e.x0, e.x1 - e.x0) for e in boxes)
    want = sorted((float(c.depth), float(c.start), float(c.end - c.start)) for c in ep.calls)
    np.testing.assert_allclose(spans, want, atol=1e-9)


def test_task_graph_picture(solved, tmp_path) -> None:
    _, g, _ = solved
    fig = plotting.plot_task_graph(g, path=tmp_path / "g.png")
    _png_size(tmp_path / "g.png")
    names = {t.get_text() for t in fig.axes[0].texts if t.get_text()}
    assert names == set(g.names) | {"north", "south", "east", "west", "pickup", "dropoff"}
