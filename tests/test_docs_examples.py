"""README.md and docs/guide.md: every python code block runs, in order, in one namespace."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
FENCE = re.compile(r"^```python\n(.*?)^```", re.S | re.M)


def run_page(page: Path) -> dict[str, object]:
    namespace: dict[str, object] = {"__name__": page.stem}
    blocks = FENCE.findall(page.read_text())
    assert blocks, f"{page} has no python code block"
    for i, block in enumerate(blocks):
        try:
            exec(compile(block, f"{page.name}[block {i}]", "exec"), namespace)
        except Exception as exc:  # name the block that failed
            raise AssertionError(f"{page.name}: code block {i} failed: {exc!r}\n{block}") from exc
    return namespace


def test_guide_code_blocks_run(capsys) -> None:
    ns = run_page(ROOT / "docs" / "guide.md")
    # the guide's claims, checked on its own objects
    sol, v, graph = ns["sol"], ns["v"], ns["graph"]
    assert sol.converged and np.allclose(v, sol.values, atol=1e-6)  # type: ignore[attr-defined]
    assert graph.check_abstractions() == []  # type: ignore[attr-defined]
    mu = ns["mu"]
    assert mu.sum() == pytest.approx(1.0 / (1.0 - 0.9))  # type: ignore[attr-defined]
    assert capsys.readouterr().out


@pytest.mark.slow
def test_readme_example_runs(capsys) -> None:
    ns = run_page(ROOT / "README.md")
    flat, hs, d, s = ns["flat"], ns["hs"], ns["d"], ns["s"]
    assert abs(flat.values[d.mdp.space.index(s)] - hs.value(s)) < 1e-6  # type: ignore[attr-defined]
    r = ns["r"]
    assert r["success_rate"] >= 0.99 and r["evd_fraction"] <= 0.05  # type: ignore[index]
    # the page's comment states the EVD fraction (2.4e-05): the seeded run gives it to 2 digits
    assert r["evd_fraction"] == pytest.approx(2.4e-05, rel=0.05)  # type: ignore[index]


@pytest.mark.slow
def test_unlabelled_page_code_runs() -> None:
    """docs/unlabelled.md's example: EM on Taxi from hidden labels finds the true stacks."""
    ns = run_page(ROOT / "docs" / "unlabelled.md")
    res = ns["res"]
    assert res.history[-1].label_accuracy == pytest.approx(1.0)  # type: ignore[attr-defined]
    assert all(b >= a - 1e-6 for a, b in zip(res.objectives[1:], res.objectives[2:], strict=False))  # type: ignore[attr-defined]


@pytest.mark.slow
def test_driving_page_code_runs() -> None:
    """docs/driving.md's example: generate a small set, train CHIRL two epochs, plan a batch."""
    ns = run_page(ROOT / "docs" / "driving.md")
    ds, res, sol = ns["ds"], ns["res"], ns["sol"]
    assert ds.n_scenes == 16 and ds.images([0]).shape == (1, 256, 256, 3)  # type: ignore[attr-defined]
    assert res.train_nll[1] < res.train_nll[0]  # type: ignore[attr-defined]
    assert sol.values.shape == (1, 64, 64) and sol.converged.all()  # type: ignore[attr-defined]
