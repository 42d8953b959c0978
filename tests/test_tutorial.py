"""docs/tutorial.md: every python code block runs, in order, in one namespace."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

TUTORIAL = Path(__file__).resolve().parent.parent / "docs" / "tutorial.md"
FENCE = re.compile(r"^```python\n(.*?)^```", re.S | re.M)


def code_blocks() -> list[str]:
    return FENCE.findall(TUTORIAL.read_text())


def test_tutorial_has_code() -> None:
    blocks = code_blocks()
    assert len(blocks) >= 10
    assert "Taxi" not in "".join(blocks)  # a new task graph, not Taxi


def test_tutorial_code_blocks_run(tmp_path, monkeypatch, capsys) -> None:
    pytest.importorskip("gymnasium")
    pytest.importorskip("matplotlib")
    monkeypatch.chdir(tmp_path)  # the tutorial writes its files into the working directory
    namespace: dict[str, object] = {"__name__": "tutorial"}
    for i, block in enumerate(code_blocks()):
        try:
            exec(compile(block, f"{TUTORIAL.name}[block {i}]", "exec"), namespace)
        except Exception as exc:  # name the block that failed
            raise AssertionError(f"tutorial code block {i} failed: {exc!r}\n{block}") from exc
    out = capsys.readouterr().out
    assert "hierarchical" in out and "refused:" in out
    for name in (
        "keydoor_solution.npz",
        "keydoor_values.png",
        "keydoor_subtasks.png",
        "keydoor_nav_door.png",
        "keydoor_episode.png",
        "keydoor_stack.png",
        "keydoor_graph.png",
    ):
        assert (tmp_path / name).stat().st_size > 0, name
    # the tutorial's claims, checked on its own objects
    np = namespace["np"]
    hs, flat, mdp, ev = namespace["hs"], namespace["flat"], namespace["mdp"], namespace["ev"]
    live = ~mdp.terminal  # type: ignore[attr-defined]
    assert np.abs(hs.values - flat.values)[live].max() < 1e-8  # type: ignore[attr-defined]
    assert abs(ev.value - float(mdp.initial @ hs.values)) < 1e-10  # type: ignore[attr-defined]
    assert namespace["again"].actions == namespace["ep"].actions  # type: ignore[attr-defined]
