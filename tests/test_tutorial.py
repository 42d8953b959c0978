"""docs/tutorial.md and docs/pictures.md: every python code block runs, in order, in one namespace."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parent.parent / "docs"
TUTORIAL = DOCS / "tutorial.md"
FENCE = re.compile(r"^```python\n(.*?)^```", re.S | re.M)


def code_blocks(page: Path = TUTORIAL) -> list[str]:
    return FENCE.findall(page.read_text())


def run_blocks(page: Path) -> dict[str, object]:
    namespace: dict[str, object] = {"__name__": page.stem}
    for i, block in enumerate(code_blocks(page)):
        try:
            exec(compile(block, f"{page.name}[block {i}]", "exec"), namespace)
        except Exception as exc:  # name the block that failed
            raise AssertionError(f"{page.name}: code block {i} failed: {exc!r}\n{block}") from exc
    return namespace


def test_tutorial_has_code() -> None:
    blocks = code_blocks()
    assert len(blocks) >= 10
    assert "Taxi" not in "".join(blocks)  # a new task graph, not Taxi


def test_tutorial_code_blocks_run(tmp_path, monkeypatch, capsys) -> None:
    pytest.importorskip("gymnasium")
    pytest.importorskip("matplotlib")
    monkeypatch.chdir(tmp_path)  # the tutorial writes its files into the working directory
    namespace = run_blocks(TUTORIAL)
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


@pytest.mark.slow
def test_pictures_page_code_blocks_run(tmp_path, monkeypatch) -> None:
    pytest.importorskip("matplotlib")
    monkeypatch.chdir(tmp_path)
    run_blocks(DOCS / "pictures.md")
    for name in (
        "taxi_values.png",
        "taxi_policy.png",
        "taxi_subtasks.png",
        "taxi_nav_b.png",
        "taxi_episode.png",
        "taxi_stack.png",
        "taxi_graph.png",
    ):
        assert (tmp_path / name).stat().st_size > 0, name
