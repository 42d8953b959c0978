"""chirl.roads: the QA report's items (/tmp/qa2/REPORT.md) on soft VI, seeds, the data layout, the CLI.

- soft VI and occupancy report values beyond float64 as not converged on every backend (the numba
  kernel's residual read 0 there), and ``maxent_gradient`` names the rewards;
- ``path_nll`` and ``sample_paths`` refuse the log-policies ``occupancy`` refuses;
- seeds are checked up front (:func:`chirl._checks.check_seed`) by train, fit, scoring and sampling;
- a 16-bit grey PNG is scaled to 8 bits, a ``scenes.csv`` with a byte-order mark is read;
- ``chirl roads train --threads`` below 1 is an argparse error.
"""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from chirl._errors import CHIRLTypeError, ConfigError, RoadsDataError
from chirl.roads import _learn, maxent_gradient, occupancy, path_nll, sample_paths, soft_value_iteration
from chirl.roads._dataset import EGO_CELL, IMAGE_SIZE, RoadsDataset, SceneRecord, write_dataset

BACKENDS = ("numba", "torch")
PATH = np.array([[1, 1], [0, 1], [-1, 1]], dtype=np.int64)  # on a 4 x 4 (or 3 x 3) grid, out at the top
UNIFORM = np.full((1, 8, 4, 4), -np.log(8.0))


# ---- 1. overflow is not convergence --------------------------------------------------------------
@pytest.mark.parametrize("backend", BACKENDS)
def test_overflowed_soft_vi_is_not_converged(backend: str, caplog: pytest.LogCaptureFixture) -> None:
    r = np.full((2, 3, 3), 1e307)  # finite rewards whose soft values leave float64
    r[1] = 1.0  # a sound grid beside it still converges
    with caplog.at_level(logging.WARNING, logger="chirl.roads._softvi"):
        sol = soft_value_iteration(r, 0.95, backend=backend)
    assert sol.converged.tolist() == [False, True]
    assert np.isnan(sol.residual[0]) and sol.residual[1] < 1e-8
    assert np.isfinite(np.asarray(sol.values)[1]).all()
    assert sol.iterations < 10_000  # stops (torch spun through every sweep before)
    assert "overflowed float64" in caplog.text and "rewards are too large" in caplog.text


@pytest.mark.parametrize("backend", BACKENDS)
def test_maxent_gradient_names_the_rewards_on_overflow(backend: str) -> None:
    with pytest.raises(ConfigError, match=r"rewards.*overflowed float64.*1e\+307"):
        maxent_gradient(np.full((1, 3, 3), 1e307), [PATH], 0.95, backend=backend)


@pytest.mark.parametrize("backend", BACKENDS)
def test_diverging_occupancy_warns(backend: str, caplog: pytest.LogCaptureFixture) -> None:
    lp = np.zeros((1, 8, 4, 4))  # pi(a | s) = 1 for every move: sums to 8, D diverges
    with caplog.at_level(logging.WARNING, logger="chirl.roads._softvi"):
        d = np.asarray(occupancy(lp, np.ones((1, 4, 4)), 0.95, backend=backend, max_iter=2000))
    assert not np.isfinite(d).all()
    assert "occupancy" in caplog.text and "diverged" in caplog.text


# ---- 3. path_nll and sample_paths check the log-policy as occupancy does -------------------------
@pytest.mark.parametrize("fill", [np.nan, np.inf])
def test_nan_log_policy_refused(fill: float) -> None:
    lp = UNIFORM.copy()
    lp[0, 3, 2, 2] = fill
    with pytest.raises(ConfigError, match="log_policy has 1 non-finite"):
        occupancy(lp, np.ones((1, 4, 4)))  # the reference behaviour
    with pytest.raises(ConfigError, match="log_policy has 1 non-finite"):
        path_nll(lp, [PATH])
    with pytest.raises(ConfigError, match="log_policy has 1 non-finite"):
        sample_paths(lp, np.array([[1, 1]]), 2, seed=0)


def test_cell_without_a_possible_move_refused() -> None:
    det = np.full((1, 8, 4, 4), -np.inf)
    det[:, 0] = 0.0  # always N: a valid deterministic policy, its -inf moves allowed
    assert path_nll(det, [PATH])[0] == 0.0
    assert sample_paths(det, np.array([[1, 1]]), 1, seed=0)[0][0].tolist() == PATH.tolist()
    lp = UNIFORM.copy()
    lp[0, :, 1, 1] = -np.inf
    with pytest.raises(ConfigError, match=r"log_policy.*every move.*-inf.*grid 0 cell \(1, 1\)"):
        path_nll(lp, [PATH])
    with pytest.raises(ConfigError, match=r"log_policy.*every move.*-inf.*grid 0 cell \(1, 1\)"):
        sample_paths(lp, np.array([[1, 1]]), 2, seed=0)


# ---- 2. seeds checked up front -------------------------------------------------------------------
def test_sample_paths_seed_checked() -> None:
    a = sample_paths(UNIFORM, np.array([[1, 1]]), 3, seed=np.random.default_rng(5))
    b = sample_paths(UNIFORM, np.array([[1, 1]]), 3, seed=5)
    assert [p.tolist() for p in a[0]] == [p.tolist() for p in b[0]]  # generators and ints as before
    sample_paths(UNIFORM, np.array([[1, 1]]), 1, seed=None)
    for seed in (-1, 2**64):
        with pytest.raises(ConfigError, match=r"seed must be an int in \[0, 2\*\*64 - 1\]"):
            sample_paths(UNIFORM, np.array([[1, 1]]), 1, seed=seed)


def _no_load(dataset: object) -> object:
    raise AssertionError("the data set was loaded before the seed was checked")


@pytest.mark.parametrize(("seed", "error"), [(-1, ConfigError), (2**64, ConfigError), (1.5, CHIRLTypeError)])
def test_train_and_fit_check_the_seed_first(
    seed: object, error: type, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(_learn, "_load", _no_load)
    with pytest.raises(error, match="seed must be an int"):
        _learn.train("DATA", "chirl", epochs=1, seed=seed, progress=False)  # type: ignore[arg-type]
    with pytest.raises(error, match="seed must be an int"):
        _learn.fit("DATA", "chirl", epochs=1, seed=seed, progress=False)  # type: ignore[arg-type]
    with pytest.raises(error, match="seed must be an int"):
        _learn.score_scenes("random", "DATA", [0], seed=seed)  # type: ignore[arg-type]


def test_cli_train_negative_seed(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    from chirl.cli import main

    monkeypatch.setattr(_learn, "_load", _no_load)
    assert main(["roads", "train", "DATA", "--seed", "-1", "--no-progress"]) == 2
    assert "seed must be an int in [0, 2**64 - 1]" in capsys.readouterr().err


# ---- 6. --threads ---------------------------------------------------------------------------------
@pytest.mark.parametrize("value", ["0", "-1"])
def test_cli_threads_below_one_refused(
    value: str, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from chirl.cli import main

    monkeypatch.setattr(_learn, "_load", _no_load)
    with pytest.raises(SystemExit) as exc:
        main(["roads", "train", "DATA", "--threads", value])
    assert exc.value.code == 2
    assert "--threads" in capsys.readouterr().err


# ---- 4, 5. the data layout ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Four straight-ahead scenes written through write_dataset (no simulator)."""
    r0, c0 = EGO_CELL
    path = np.array([(r, c0) for r in range(r0, -2, -1)], dtype=np.int64)
    img = np.full((IMAGE_SIZE, IMAGE_SIZE, 3), 90, dtype=np.uint8)
    records = [
        SceneRecord(image=img, path=path, rule=rule, manoeuvre="ST", split=split)
        for rule, split in (("RHT", "train"), ("LHT", "train"), ("RHT", "test"), ("LHT", "test"))
    ]
    out = tmp_path_factory.mktemp("roads_qa") / "ds"
    write_dataset(out, records, {"source": "test", "seed": 0})
    return out


@pytest.fixture
def copy(data: Path, tmp_path: Path) -> Path:
    out = tmp_path / "copy"
    shutil.copytree(data, out, ignore=shutil.ignore_patterns("cache"))
    return out


def test_png16_grey_is_scaled_not_saturated(copy: Path) -> None:
    ramp = np.tile(np.linspace(0, 65535, IMAGE_SIZE).astype(np.uint16), (IMAGE_SIZE, 1))
    Image.fromarray(ramp).save(copy / "images/000002.png")
    assert Image.open(copy / "images/000002.png").mode.startswith("I")
    grey = np.tile(np.arange(IMAGE_SIZE, dtype=np.uint8), (IMAGE_SIZE, 1))
    Image.fromarray(grey).save(copy / "images/000001.png")  # 8-bit grey: as before
    img1, img2 = RoadsDataset.load(copy).images([1, 2])
    want = (ramp >> 8).astype(np.uint8)
    for ch in range(3):
        np.testing.assert_array_equal(img2[:, :, ch], want)
        np.testing.assert_array_equal(img1[:, :, ch], grey)


def test_scenes_csv_with_bom_is_read(data: Path, copy: Path) -> None:
    csv_file = copy / "scenes.csv"
    csv_file.write_bytes(b"\xef\xbb\xbf" + csv_file.read_bytes())
    ds = RoadsDataset.load(copy)
    ref = RoadsDataset.load(data)
    assert ds.scenes == ref.scenes
    text = csv_file.read_text(encoding="utf-8-sig")
    csv_file.write_text("\ufeff" + text.replace("scene,", "scen,", 1), encoding="utf-8")
    with pytest.raises(RoadsDataError, match=r"scenes\.csv: missing column\(s\) \['scene'\]"):
        RoadsDataset.load(copy)
